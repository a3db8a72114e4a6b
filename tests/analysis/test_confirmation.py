"""Direct-simulation confirmation of critical values, on cases where p* is analytic.

* Uncoupled pair (desync preset with c = 0), u = −k ẋ0: oscillator 0's linear damping is
  (α − k)/2, so it oscillates for k < α and is quenched for k > α = 0.1.
* Uncontrolled sync preset: Adler's equation ψ̇ = Δω − c sin ψ locks for c > Δω = 0.04;
  below, the pair beats at sqrt(Δω² − c²).

Simulations use the reference evaluator on shortened windows (a few seconds each).
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from analysis import apply_overrides
from analysis.confirmation import (
    ConfirmationSettings,
    CriticalValue,
    Observable,
    Verdict,
    confirm_critical_value,
    confirm_critical_values,
    verdict,
)
from crystalbox import Evaluation, FrequencyMeasure, evaluate
from crystalbox.evaluation import UNCONTROLLED

from .conftest import law


def _short(problem, t_end):
    """The problem on a window of ``t_end`` with the robust measure past 30 % of it."""
    return replace(
        problem,
        simulation=replace(problem.simulation, t_end=t_end, n_samples=int(4 * t_end), rtol=1e-8, atol=1e-10),
        measure=replace(problem.measure, kind=FrequencyMeasure.ROBUST, transient_fraction=0.3),
    )


class ReferenceEvaluator:
    """An Evaluator on the reference simulation, remembering results (problems are hashable)."""

    def __init__(self, *, flag_quenching: bool = True) -> None:
        self.flag_quenching = flag_quenching
        self.results: dict = {}
        self.batches: list[int] = []

    def evaluate(self, problem, laws, *, timeout=None):
        self.batches.append(len(laws))
        for law in laws:
            if (problem, law) not in self.results:
                self.results[problem, law] = evaluate(problem, law, flag_quenching=self.flag_quenching)
        return [self.results[problem, law] for law in laws]


@pytest.fixture(scope="module")
def quench_case(desync_problem):
    problem = _short(apply_overrides(desync_problem, {"c": 0.0}), 1000.0)
    base = law(problem, "-k*xdot0", k=0.1)
    return (lambda k: (problem, base.with_constants({"k": k}))), ReferenceEvaluator()


def test_quenching_at_k_equal_alpha_is_confirmed(quench_case):
    apply, evaluator = quench_case
    alpha = 0.1
    critical = CriticalValue(
        parameter="k", value=alpha, observable=Observable.QUENCHED, holds_below=False,
        meaning="oscillator 0 is quenched",
    )
    result = confirm_critical_value(critical, apply, evaluator)
    assert evaluator.batches == [2]  # both sides in one batch: k is the law's constant, one problem
    assert (result.below.parameter_value, result.above.parameter_value) == pytest.approx((0.09, 0.11))
    assert result.below.verdict is not Verdict.QUENCHED and result.below.holds is False
    assert "quenched:0" in result.above.flags and result.above.verdict is Verdict.QUENCHED
    assert result.confirmed
    assert "confirmed" in result.sentence and "k* = 0.1" in result.sentence
    assert result.to_json()["above"]["verdict"] == "quenched"


def test_a_prediction_in_the_wrong_direction_is_not_confirmed(quench_case):
    apply, evaluator = quench_case
    wrong = CriticalValue(parameter="k", value=0.1, observable=Observable.QUENCHED, holds_below=True)
    result = confirm_critical_value(wrong, apply, evaluator)
    assert not result.confirmed and "NOT confirmed" in result.sentence


def test_a_wrong_critical_value_is_not_confirmed(quench_case):
    # Both sides of k = 0.05 < α oscillate: nothing flips there.
    apply, evaluator = quench_case
    wrong = CriticalValue(parameter="k", value=0.05, observable=Observable.QUENCHED, holds_below=False)
    result = confirm_critical_value(wrong, apply, evaluator, ConfirmationSettings(absolute_offset=0.02))
    assert (result.below.parameter_value, result.above.parameter_value) == pytest.approx((0.03, 0.07))
    assert result.below.holds is False and result.above.holds is False
    assert not result.confirmed


def test_adler_locking_threshold_of_the_uncontrolled_sync_preset_is_confirmed(sync_problem):
    problem = _short(sync_problem, 1500.0)
    detuning = problem.network.omega[1] - problem.network.omega[0]
    critical = CriticalValue(
        parameter="c", value=detuning, observable=Observable.SYNCHRONISED, holds_below=False,
        meaning="the uncontrolled pair locks",
    )
    # The uncontrolled law cannot quench anything: skip the reference amplitude runs.
    evaluator = ReferenceEvaluator(flag_quenching=False)
    (result,) = confirm_critical_values(
        [critical], lambda c: (apply_overrides(problem, {"c": c}), UNCONTROLLED), evaluator
    )
    assert result.confirmed, result.sentence
    assert result.below.verdict is Verdict.UNLOCKED and result.above.verdict is Verdict.SYNCHRONISED
    # Below the threshold the pair beats at Adler's frequency (first-order averaging: a few %).
    c_below = result.below.parameter_value
    assert result.below.frequency_spread == pytest.approx(math.sqrt(detuning**2 - c_below**2), rel=0.05)
    assert result.above.frequency_spread < 1e-4


def _evaluation(omega, flags=(), penalty=None):
    return Evaluation(
        law=UNCONTROLLED, omega=omega, amplitude=(1.0,) * len(omega), costs=(0.0,), flags=flags,
        penalty=penalty, penalty_message=None, steps=0, rhs_calls=0,
    )


def test_verdicts_of_single_evaluations():
    assert verdict(_evaluation((1.4, 1.4001)), 1e-3) is Verdict.SYNCHRONISED
    assert verdict(_evaluation((1.4, 1.42)), 1e-3) is Verdict.UNLOCKED
    # A quenched oscillator's small |ΔΩ| does not count as synchronised.
    assert verdict(_evaluation((1.4, 1.4), flags=("quenched:0",)), 1e-3) is Verdict.QUENCHED
    assert verdict(_evaluation((math.nan, math.nan), penalty="state_bound"), 1e-3) is Verdict.FAILED
    # robust measure: an oscillator quenched below the amplitude threshold has no frequency
    nofreq = _evaluation((math.nan, 1.4), flags=("quenched:0", "no_frequency:0"), penalty="no_frequency")
    assert verdict(nofreq, 1e-3) is Verdict.QUENCHED


class Returning:
    """An Evaluator that returns fixed evaluations, whatever it is asked."""

    def __init__(self, evaluations):
        self.evaluations = evaluations

    def evaluate(self, problem, laws, *, timeout=None):
        return self.evaluations(len(laws))


def test_failed_simulation_is_reported_not_confirmed():
    critical = CriticalValue(parameter="k", value=1.0, observable=Observable.SYNCHRONISED, holds_below=True)
    failed = _evaluation((math.nan, math.nan), penalty="state_bound")
    result = confirm_critical_value(critical, lambda k: (None, None), Returning(lambda n: [failed] * n))
    assert result.below.holds is None and not result.confirmed
    assert "could not be checked" in result.sentence


def test_settings_and_evaluator_errors_name_the_problem():
    with pytest.raises(ValueError, match="absolute_offset"):
        ConfirmationSettings().bracket(0.0)
    with pytest.raises(ValueError, match="relative_offset"):
        ConfirmationSettings(relative_offset=1.5)
    critical = CriticalValue(parameter="k", value=1.0, observable=Observable.SYNCHRONISED, holds_below=True)
    with pytest.raises(ValueError, match="returned 1 results for 2"):
        confirm_critical_value(critical, lambda k: (None, None), Returning(lambda n: [_evaluation((1.0, 1.0))]))
