"""NSGA-II on a population problem with three objectives (⟨r⟩, ⟨u²⟩, length)."""

from __future__ import annotations

import dataclasses

from coordinator import evolve, front_table
from coordinator.settings import load_search_config
from workers import fast_evaluator

from ..conftest import EXAMPLES


def test_three_objective_search_on_a_small_population():
    config = load_search_config(EXAMPLES / "network-global-100.toml")
    problem = config.problem
    # the preset's first 10 oscillators on a short window: the same kind of problem, fast
    n = 10
    network = dataclasses.replace(
        problem.network, omega=problem.network.omega[:n], alpha=problem.network.alpha[:n],
        beta=problem.network.beta[:n], x_initial=problem.network.x_initial[:n],
        xdot_initial=problem.network.xdot_initial[:n], actuator=(1.0,) * n,
        epsilon=tuple(tuple(1 / n - (i == j) for j in range(n)) for i in range(n)),
        kappa=((0.0,) * n,) * n,
    )
    small = dataclasses.replace(
        config, problem=dataclasses.replace(problem, network=network, simulation=dataclasses.replace(
            problem.simulation, t_end=100.0, n_samples=1001)),
        gp=dataclasses.replace(config.gp, population=12, generations=2, constant_budget=3),
    )
    search = small.search_problem
    evolution = evolve(search, small.gp, fast_evaluator(search))
    front = evolution.front()
    assert front and all(len(member.costs) == 3 for member in front)
    for a in front:  # non-dominated in all three costs
        for b in front:
            assert not (all(x <= y for x, y in zip(a.costs, b.costs)) and a.costs != b.costs)
    assert all(0.0 <= m.costs[0] <= 1.0 and m.costs[1] >= 0.0 and m.costs[2] == m.law.length for m in front)
    table = front_table(front, [kind.value for kind in search.objectives.costs])
    assert table.splitlines()[0].split()[:3] == ["mean_r", "effort", "length"]
