"""Network problems: generated couplings and draws, population sensors and actuators, the
trajectory costs, and the paper presets' hashes left as they were."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from crystalbox import ConfigError, CostKind, OscillatorNetwork, Primitives, load_config, parse_config, parse_infix
from crystalbox.config import search_problem
from crystalbox.evaluation import population_measures
from crystalbox.expression import latex_name, law_function, law_series, make_law
from crystalbox.model import sensor_readout, sensor_weights, vector_field, vector_field_coefficients
from crystalbox.io.protocol import problem_from_wire, problem_hash, problem_to_wire

from ..conftest import EXAMPLES

# The hashes of the paper presets before networks were added (computed from the commit
# before this work, `git archive HEAD`): adding fields must not change them.
PAPER_HASHES = {
    "sync": ("118856baa31ecfea3a47c8cdb27243d7fd45c3b67e34a237d731018f6b120550",
             "9a8a2af2ed18842532637343388b6a7e55649d465984b75cbc607af9e69b9b9f"),
    "desync": ("3f56ccc91b35f34bc8b4548f99e08f8d206a56e1e410635e5aa2700c4fd2a1f1",
               "c0cd932519aabe2a4bcf27efb9ea0a58d4cc7270cd4dc04a3bb3eb3246f2ed4a"),
}


def _config(size: int = 6, **sections) -> dict:
    data = {
        "oscillators": {"omega": [1.0 + 0.01 * i for i in range(size)], "alpha": 0.1, "beta": 1.0,
                        "x_initial": 1.0, "xdot_initial": 0.0},
        "simulation": {"t_end": 10.0, "n_samples": 101},
        "gp": {"seed": 1},
    }
    for name, table in sections.items():
        data.setdefault(name, {}).update(table)
    return data


@pytest.mark.parametrize("name", ["sync", "desync"])
def test_paper_presets_keep_their_problem_hash(name):
    config = load_config(EXAMPLES / f"{name}.toml")
    assert (problem_hash(config.problem), problem_hash(search_problem(config))) == PAPER_HASHES[name]
    assert "f.clusters" not in problem_to_wire(config.problem)["f.network"]


def test_generated_couplings_are_the_matrices_written_out():
    n = 6
    explicit = lambda topology, **options: parse_config(_config(n, coupling={"c2": 0.1, "epsilon": {
        "topology": topology, **options}})).problem.network.epsilon
    globe = np.array(explicit("global", normalise="size"))
    # diffusive mean field: row i of ε applied to ẋ is mean(ẋ) − ẋ_i
    v = np.arange(1.0, n + 1)
    np.testing.assert_allclose(globe @ v, v.mean() - v, rtol=1e-14)
    ring = np.array(explicit("ring", form="adjacency"))
    assert ring[0].tolist() == [0, 1, 0, 0, 0, 1] and (ring == ring.T).all()
    ring2 = np.array(explicit("ring", neighbours=2))
    assert ring2[0].tolist() == [-4, 1, 1, 0, 1, 1]
    first = np.array(explicit("random", probability=0.5, seed=3, form="adjacency"))
    assert (first == np.array(explicit("random", probability=0.5, seed=3, form="adjacency"))).all()
    assert (first == first.T).all() and np.trace(first) == 0 and set(np.unique(first)) <= {0.0, 1.0}
    assert not (first == np.array(explicit("random", probability=0.5, seed=4, form="adjacency"))).all()
    assert np.array(explicit("random", probability=1.0, seed=0)).sum(axis=1) == pytest.approx(0.0)


def test_erdos_renyi_link_density_is_p():
    config = _config(200, coupling={"c1": 1.0, "kappa": {"topology": "random", "probability": 0.1, "seed": 5,
                                                          "form": "adjacency"}})
    a = np.array(parse_config(config).problem.network.kappa)
    links = a[np.triu_indices(200, 1)]
    # 19 900 Bernoulli(0.1) pairs: the density is within 4 standard deviations of p
    assert abs(links.mean() - 0.1) < 4 * math.sqrt(0.1 * 0.9 / links.size)


def test_hierarchical_coupling_clusters_sensors_and_actuator():
    config = _config(6, oscillators={"clusters": [2, 4]},
                     coupling={"c2": 1.0, "epsilon": {"topology": "hierarchical", "inside": 1.0, "between": 0.1,
                                                       "form": "adjacency"}},
                     control={"sensors": ["Xdot_c1", "X", "xdot0"], "actuator": {"cluster": 1, "gain": 2.0}})
    net = parse_config(config).problem.network
    eps = np.array(net.epsilon)
    assert eps[0, 1] == 1.0 and eps[0, 2] == 0.1 and eps[3, 5] == 1.0 and eps[1, 4] == 0.1 and eps[2, 2] == 0.0
    assert net.clusters == (2, 4) and net.actuator == (0.0, 0.0, 2.0, 2.0, 2.0, 2.0)
    assert sensor_weights("Xdot_c1", net) == tuple((6 + i, 0.25) for i in range(2, 6))
    state = np.arange(12.0)
    readout = sensor_readout(("Xdot_c1", "X", "xdot0"), net)
    np.testing.assert_allclose(readout.readings(state), [state[8:].mean(), state[:6].mean()])
    assert readout.positions == {"Xdot_c1": 12, "X": 13, "xdot0": 6}
    with pytest.raises(ValueError, match="cluster 2 does not exist"):
        sensor_weights("X_c2", net)


def test_drawn_values_are_seeded_and_checked():
    spec = {"count": 50, "omega": {"distribution": "normal", "mean": 1.0, "std": 0.05, "seed": 7},
            "x_initial": {"distribution": "uniform", "low": -2.0, "high": 2.0, "seed": 8}}
    first = parse_config(_config(oscillators=spec)).problem.network
    assert first.size == 50 and first == parse_config(_config(oscillators=spec)).problem.network
    assert abs(np.mean(first.omega) - 1.0) < 4 * 0.05 / math.sqrt(50)
    assert all(-2.0 <= x < 2.0 for x in first.x_initial)
    negative = dict(spec, omega={"distribution": "normal", "mean": 0.0, "std": 1.0, "seed": 7})
    with pytest.raises(ConfigError, match=r"oscillators\.omega drew .* must be > 0"):
        parse_config(_config(oscillators=negative))


@pytest.mark.parametrize(("change", "message"), [
    ({"oscillators": {"omega": {"distribution": "normal", "mean": 1.0, "std": 0.1, "seed": 1}}},
     "needs oscillators.count"),
    ({"oscillators": {"clusters": [2, 3]}}, "clusters must add up to the 6"),
    ({"coupling": {"epsilon": {"topology": "hierarchical", "inside": 1.0, "between": 0.0}}},
     "needs oscillators.clusters"),
    ({"coupling": {"epsilon": {"topology": "star"}}}, "coupling.epsilon.topology must be one of"),
    ({"coupling": {"kappa": {"topology": "random", "probability": 0.5}}}, "coupling.kappa.seed is required"),
    ({"coupling": {"kappa": {"topology": "ring", "neighbours": 3}}}, "ring of 6"),
    ({"control": {"sensors": ["Xdot_c0"]}}, r"control\.sensors\[0\].*cluster 0 does not exist"),
    ({"control": {"sensors": ["Y"]}}, r"control\.sensors\[0\]"),
    ({"control": {"actuator": "some"}}, "control.actuator must be"),
    ({"control": {"actuator": {"cluster": 0}}}, "control.actuator.cluster must name one of the 0"),
])
def test_bad_network_input_names_its_key(change, message):
    with pytest.raises(ConfigError, match=message):
        parse_config(_config(6, **change))


def test_clustered_problem_survives_the_wire():
    config = parse_config(_config(6, oscillators={"clusters": [3, 3]}, control={"sensors": ["Xdot_c0", "Xdot"]},
                                  objectives={"costs": ["mean_r", "effort", "length"]}))
    problem = config.problem
    wire = problem_to_wire(problem)
    assert wire["f.network"]["f.clusters"] == [3, 3]
    assert problem_from_wire(wire) == problem
    assert problem.objectives.costs == (CostKind.MEAN_R, CostKind.EFFORT, CostKind.LENGTH)


def test_mean_field_sensors_in_laws_and_printing():
    primitives = Primitives(sensors=("X", "Xdot", "Xdot_c3", "xdot0"))
    law = parse_infix("-k*Xdot + sin(X)*Xdot_c3", primitives, {"k": 2.0})
    assert str(parse_infix(str(law), primitives, {"k": 2.0})) == str(law)
    assert latex_name("Xdot") == r"\dot{\bar{x}}" and latex_name("X_c2") == r"\bar{x}_{c2}"
    for bad in ("Xdot_c", "X_c01", "xdot_c0", "Xdot0"):
        with pytest.raises(ConfigError):
            Primitives(sensors=(bad,))
    with pytest.raises(ConfigError, match="clashes"):
        Primitives(sensors=("xdot0",), constants=("Xdot",))


def test_law_series_is_the_law_at_every_sample(rng):
    primitives = Primitives(functions=("add", "sub", "mul", "neg", "sin", "cos", "exp"), sensors=("X", "Xdot"))
    law = parse_infix("exp(-X*k) - cos(Xdot)*sin(X + 0.5)", primitives, {"k": 0.7})
    columns = rng.normal(size=(2, 40))
    series = law_series(law, {"X": columns[0], "Xdot": columns[1]}, 40)
    scalar = law_function(law, {"X": 0, "Xdot": 1})
    np.testing.assert_allclose(series, [scalar(columns[:, i]) for i in range(40)], rtol=1e-14)
    assert law_series(make_law([2.5], primitives=primitives), {}, 5).tolist() == [2.5] * 5


def test_population_measures_against_closed_forms():
    """Splay phases give r ≈ 0, equal phases r = 1; a constant law c has effort c²."""
    n, samples = 8, 2001
    t = np.linspace(0, 200, samples)
    net = OscillatorNetwork(omega=(1.0,) * n, alpha=(0.0,) * n, beta=(1.0,) * n, c1=0.0, c2=0.0,
                            kappa=((0.0,) * n,) * n, epsilon=((0.0,) * n,) * n, actuator=(1.0,) * n,
                            x_initial=(0.0,) * n, xdot_initial=(0.0,) * n)
    config = parse_config(_config(n, control={"sensors": ["Xdot"]}, objectives={"costs": ["mean_r", "effort"]}))
    problem = dataclasses.replace(config.problem, network=net)
    law = make_law([-1.5], primitives=problem.primitives)
    phases = t[:, None] + 2 * np.pi * np.arange(n) / n
    splay = np.hstack([np.cos(phases), -np.sin(phases)])
    measured = population_measures(problem, law, splay)
    assert measured.mean_r < 0.02 and measured.effort == pytest.approx(2.25, rel=1e-15)
    together = np.hstack([np.cos(t[:, None]) * np.ones(n), -np.sin(t[:, None]) * np.ones(n)])
    assert population_measures(problem, law, together).mean_r == pytest.approx(1.0, abs=1e-12)
    # u = k Xdot on the equal-phase state: ⟨u²⟩ = k² ⟨sin²⟩ = k²/2 over whole periods
    window = t[int(0.1 * samples):]
    mean_field = parse_infix("k*Xdot", problem.primitives, {"k": 2.0})
    expected = 4.0 * np.mean(np.sin(window) ** 2)
    assert population_measures(problem, mean_field, together).effort == pytest.approx(expected, rel=1e-12)


def test_vector_field_of_a_generated_global_network(rng):
    config = parse_config(_config(5, coupling={"c2": 0.3, "epsilon": {"topology": "global", "normalise": "size"}}))
    net = config.problem.network
    state = rng.normal(size=10)
    x, v = state[:5], state[5:]
    expected = -np.array(net.omega) ** 2 * x + 0.1 * v * (1 - x**2) + 0.3 * (v.mean() - v) + 0.2
    np.testing.assert_allclose(vector_field(state, 0.2, vector_field_coefficients(net))[5:], expected, rtol=1e-12)
