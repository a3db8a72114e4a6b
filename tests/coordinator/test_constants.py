"""Constant fitting in the worker (workers.constants), and its settings travelling with the problem."""

from __future__ import annotations

import dataclasses

import pytest

from crystalbox import parse_config, parse_infix
from coordinator.settings import search_config
from crystalbox.config import search_problem
from crystalbox.problem import ConstantFit, ConstantOptimizer
from crystalbox.io.protocol import ProblemAnnouncement, problem_hash
from workers.constants import fit_constants, fit_many
from workers.fast import FastEvaluator


class Counting(FastEvaluator):
    """A FastEvaluator that counts simulations."""

    simulations = 0

    def evaluate_many(self, laws):
        self.simulations += len(laws)
        return super().evaluate_many(laws)


@pytest.fixture(scope="module")
def sync_evaluator(short_sync):
    return Counting(short_sync.problem)


@pytest.fixture(scope="module")
def desync_evaluator(short_desync):
    return Counting(short_desync.problem)


def _law(evaluator, text, k=1.0):
    return parse_infix(text, evaluator.problem.primitives, constants={"k": k})


def test_leastsq_stays_at_the_start_on_a_piecewise_constant_cost(sync_evaluator):
    """Γ1 from zero crossings is flat under LM's finite-difference step: LM stops at k = 1."""
    law = _law(sync_evaluator, "-k*xdot0")
    start = sync_evaluator.evaluate(law)
    before = sync_evaluator.simulations
    fitted = fit_constants(sync_evaluator, law, ConstantFit(optimizer=ConstantOptimizer.LEASTSQ, budget=20))
    assert fitted.law.constant_values == {"k": 1.0}
    assert fitted.costs == start.costs and fitted.costs[0] > 0  # not synchronised, and LM cannot tell
    assert sync_evaluator.simulations - before <= 20


def test_bounded_finds_a_better_constant_than_k_one(desync_evaluator):
    """On the desync preset -k·ẋ0 at k = 1 keeps the oscillators locked; a larger |k| pulls them apart."""
    law = _law(desync_evaluator, "-k*xdot0")
    start = desync_evaluator.evaluate(law)
    fit = ConstantFit(optimizer=ConstantOptimizer.BOUNDED, budget=20)
    before = desync_evaluator.simulations
    fitted = fit_constants(desync_evaluator, law, fit)
    assert desync_evaluator.simulations - before <= fit.budget
    assert fitted.costs[0] < start.costs[0] - 0.1
    assert fitted.law.constant_values["k"] != 1.0 and fit.lower <= fitted.law.constant_values["k"] <= fit.upper
    assert fitted == fit_constants(desync_evaluator, law, fit), "deterministic"
    again = desync_evaluator.evaluate(fitted.law)  # the returned constants reproduce the returned costs
    assert again.costs == fitted.costs


@pytest.mark.parametrize("budget", [1, 2, 5])
def test_budget_is_a_hard_bound(desync_evaluator, budget):
    law = _law(desync_evaluator, "sin(k*xdot1)")
    for optimizer in (ConstantOptimizer.LEASTSQ, ConstantOptimizer.BOUNDED):
        before = desync_evaluator.simulations
        fit_constants(desync_evaluator, law, ConstantFit(optimizer=optimizer, budget=budget))
        assert 1 <= desync_evaluator.simulations - before <= budget


def test_fit_many_keeps_order_and_starts_from_the_initial_value(short_desync):
    problem = dataclasses.replace(short_desync.problem,
                                  constant_fit=ConstantFit(optimizer=ConstantOptimizer.BOUNDED, initial=1.0))
    evaluator = FastEvaluator(problem)
    laws = [_law(evaluator, "-xdot0"), _law(evaluator, "-k*xdot0", k=7.0), _law(evaluator, "xdot1")]
    results = fit_many(evaluator, laws)
    assert [r.law.tokens for r in results] == [law.tokens for law in laws]
    assert results[1] == fit_constants(evaluator, _law(evaluator, "-k*xdot0", k=1.0), problem.constant_fit)
    assert results[0] == evaluator.evaluate(laws[0])


def test_none_keeps_the_constants_as_sent(short_sync):
    evaluator = FastEvaluator(short_sync.problem)
    assert short_sync.problem.constant_fit.optimizer is ConstantOptimizer.NONE
    law = _law(evaluator, "-k*xdot0", k=0.3)
    assert fit_many(evaluator, [law])[0].law.constant_values == {"k": 0.3}


def test_fit_settings_travel_with_the_problem_and_change_its_hash(sync_config):
    problem = search_problem(sync_config)
    assert problem.constant_fit == ConstantFit(optimizer=ConstantOptimizer.LEASTSQ, initial=1.0, budget=20)
    hashes = {problem_hash(problem)}
    for change in ({"optimizer": ConstantOptimizer.BOUNDED}, {"budget": 21}, {"initial": 0.5}, {"upper": 9.0}):
        hashes.add(problem_hash(dataclasses.replace(problem, constant_fit=dataclasses.replace(
            problem.constant_fit, **change))))
    assert len(hashes) == 5
    announcement = ProblemAnnouncement.of(problem)
    assert ProblemAnnouncement.from_bytes(announcement.to_bytes()).problem == problem


def test_config_keys():
    import tomllib
    from pathlib import Path

    from crystalbox.errors import ConfigError

    data = tomllib.loads((Path(__file__).resolve().parents[2] / "examples" / "sync.toml").read_text())
    data["gp"].update(constant_optimizer="bounded", constant_budget=7, constant_lower=-2.0, constant_upper=3.0)
    config = parse_config(data)
    fit = config.constant_fit
    assert (fit.optimizer, fit.budget, fit.lower, fit.upper) == (ConstantOptimizer.BOUNDED, 7, -2.0, 3.0)
    # The coordinator's GPSettings take them from the core's reading, and give the same fit back.
    gp = search_config(config).gp
    assert (gp.constant_optimizer, gp.constant_budget, gp.constant_lower, gp.constant_upper) == \
        (ConstantOptimizer.BOUNDED, 7, -2.0, 3.0)
    assert gp.constant_fit == fit == search_problem(config).constant_fit
    with pytest.raises(ConfigError, match="gp.constant_budget must be >= 1"):
        parse_config({**data, "gp": {**data["gp"], "constant_budget": 0}})
    with pytest.raises(ConfigError, match="gp.constant_upper must be >"):
        parse_config({**data, "gp": {**data["gp"], "constant_upper": -3.0}})
    with pytest.raises(ValueError, match="budget"):
        ConstantFit(budget=0)
