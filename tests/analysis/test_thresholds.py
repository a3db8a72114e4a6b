"""The full system's own thresholds, located by k-section on direct simulations.

Independent numbers:

* Uncontrolled sync preset, parameter c: a brute-force scan of direct simulations on a
  fine grid around Adler's c = Δω = 0.04 (first c where the pair is locked), and Adler's
  value itself to within the averaging error; below the edge the pair beats at Adler's
  sqrt(Δω² − c²).
* Desync preset, u = −k·ẋ0, next to the averaged fold at k = 0.01632: a brute-force scan
  on a fine grid; the same edge found from the mirrored law k·ẋ0 at −k; a longer window
  moves the edge towards the saddle-node (the documented 1/T² bias).
* Uncoupled desync pair, u = −(α + e)·ẋ0 at p* = e = 0: the quench edge against the
  closed-form first-order amplitude R(t) of oscillator 0 (a Bernoulli equation).

Simulations use the compiled kernel (``workers``) on the presets' own windows.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import brentq

from analysis import apply_overrides
from analysis.parameters import apply_parameter
from analysis.thresholds import (
    FullRegime,
    ThresholdSearch,
    ThresholdSettings,
    ThresholdStatus,
    analysed_window,
    full_regime,
    lengthened,
    locate_threshold,
    locate_thresholds,
    phase_slips,
)
from crystalbox import Evaluation, FrequencyMeasure
from crystalbox.evaluation import NO_FREQUENCY, UNCONTROLLED
from crystalbox.evaluator import evaluate_pairs
from workers import LocalEvaluator
from workers.fast import FastEvaluator

from .conftest import law

FOLD = 0.01632158568  # the averaged desync system's fold (docs/continuation.md)
HOPF = 0.0311938767
LOCKED, DRIFTING, QUENCHED, FAILED = FullRegime.LOCKED, FullRegime.DRIFTING, FullRegime.QUENCHED, FullRegime.FAILED


class Counting:
    """The in-process kernel evaluator, recording the size of every batch it is given."""

    def __init__(self, evaluator) -> None:
        self.evaluator = evaluator
        self.batches: list[int] = []

    def evaluate(self, problem, laws, *, timeout=None):
        self.batches.append(len(laws))
        return self.evaluator.evaluate(problem, laws, timeout=timeout)


class UnflaggedKernel:
    """The compiled kernel without the uncontrolled reference run: an uncontrolled pair cannot be quenched."""

    def evaluate(self, problem, laws, *, timeout=None):
        return FastEvaluator(problem, flag_quenching=False).evaluate_many(laws)


@pytest.fixture(scope="module")
def kernel():
    return LocalEvaluator()


@pytest.fixture(scope="module")
def desync_k(desync_problem):
    base = law(desync_problem, "-k*xdot0", k=FOLD)
    return lambda k: apply_parameter(desync_problem, base, "k", k)


def _locked(evaluation: Evaluation, window: float) -> bool:
    """The scan's own criterion: at most one zero crossing more on one oscillator (no slip)."""
    crossings = abs(evaluation.omega[1] - evaluation.omega[0]) * window / math.pi
    return crossings < 1.5


def _scan(apply, evaluator, grid, window):
    return [_locked(e, window) for e in evaluate_pairs(evaluator, [apply(v) for v in grid])]


@pytest.fixture(scope="module")
def lower_edge(desync_k, kernel):
    return locate_threshold(desync_k, kernel, FOLD, lower_regime=LOCKED, upper_regime=DRIFTING)


@pytest.mark.slow
def test_adler_locking_threshold_agrees_with_a_brute_force_scan(sync_problem):
    detuning = sync_problem.network.omega[1] - sync_problem.network.omega[0]
    window = analysed_window(sync_problem)
    evaluator = UnflaggedKernel()

    def apply(c):
        return apply_parameter(sync_problem, UNCONTROLLED, "c", c)

    found = locate_threshold(apply, evaluator, detuning)
    assert found.status is ThresholdStatus.LOCATED
    assert (found.below, found.above) == (DRIFTING, LOCKED)
    low, high = found.bracket
    assert high - low <= 1e-3 * found.full_system
    assert found.simulations < 30

    step = 2e-5
    grid = np.round(detuning + step * np.arange(-10, 11), 12)
    locked = _scan(apply, evaluator, grid, window)
    assert not locked[0] and locked[-1]
    first = locked.index(True)
    assert all(locked[first:]) and not any(locked[:first])  # one edge on the grid
    # Both brackets hold the same edge: they overlap.
    assert low < grid[first] and high > grid[first - 1]

    # Adler's first-order c* = Δω, to within the averaging error.
    assert found.full_system == pytest.approx(detuning, rel=0.03)
    assert found.averaging_error == pytest.approx(found.full_system - detuning)
    # Below the edge the pair beats at Adler's frequency; the slip count is |ΔΩ|·T/2π.
    beating = [r for r in found.records if r.value <= 0.98 * detuning]
    assert beating
    for record in beating:
        assert record.frequency_spread == pytest.approx(math.sqrt(detuning**2 - record.value**2), rel=0.05)
        assert abs(record.slips - record.frequency_spread * window / (2 * math.pi)) <= 0.5 + 1e-9
        assert record.regime is DRIFTING


def test_desync_lower_edge_of_the_drifting_window_is_located(lower_edge, desync_k, desync_problem):
    found = lower_edge
    assert found.status is ThresholdStatus.LOCATED
    assert (found.below, found.above) == (LOCKED, DRIFTING)
    low, high = found.bracket
    assert high - low <= 1e-3 * found.full_system
    assert found.records[0].value < low < high < found.records[-1].value
    # The window's finite length puts the edge on the drifting side of the fold, by a few %.
    assert 0 < found.relative_averaging_error < 0.06
    assert "bisection on direct simulations" in found.method and "9064.72" in found.method

    # Brute force: a fine grid 2–5 % above the averaged fold.
    step = 2.5e-5
    grid = np.round(1.02 * FOLD + step * np.arange(21), 12)
    locked = _scan(desync_k, LocalEvaluator(), grid, analysed_window(desync_problem))
    first_drifting = locked.index(False)
    assert all(locked[:first_drifting]) and not any(locked[first_drifting:])
    assert low < grid[first_drifting] and high > grid[first_drifting - 1]


def test_the_mirrored_law_at_negative_values_finds_the_same_edge(lower_edge, desync_problem, kernel):
    base = law(desync_problem, "k*xdot0", k=-FOLD)  # k·ẋ0 at −k is −k·ẋ0 at k
    found = locate_threshold(lambda k: apply_parameter(desync_problem, base, "k", k), kernel, -FOLD,
                             lower_regime=DRIFTING, upper_regime=LOCKED)
    assert found.status is ThresholdStatus.LOCATED
    assert (found.below, found.above) == (DRIFTING, LOCKED)
    assert found.bracket[0] < found.bracket[1] < 0
    width = max(found.bracket[1] - found.bracket[0], lower_edge.bracket[1] - lower_edge.bracket[0])
    assert found.full_system == pytest.approx(-lower_edge.full_system, abs=width)
    # Relative to |p*|: the mirrored edge lies below p* < 0 as the original lies above p* > 0.
    assert found.relative_averaging_error == pytest.approx(-lower_edge.relative_averaging_error, abs=2e-3)


@pytest.mark.slow
def test_a_longer_window_moves_the_edge_towards_the_saddle_node(lower_edge, desync_k, kernel):
    longer = locate_threshold(desync_k, kernel, FOLD, lower_regime=LOCKED, upper_regime=DRIFTING,
                              settings=ThresholdSettings(window_factor=2.0))
    assert longer.status is ThresholdStatus.LOCATED
    # Slow slips (period ~1/√(k − k_sn)) that a window T misses are seen in 2T.
    assert longer.bracket[1] < lower_edge.bracket[0]
    assert FOLD < longer.full_system
    assert longer.records[0].window == pytest.approx(2 * lower_edge.records[0].window)
    assert "18129.4" in longer.method


@pytest.mark.slow
def test_merged_searches_share_one_batch_per_round(lower_edge, desync_k, kernel):
    counting = Counting(kernel)
    searches = (ThresholdSearch(predicted=FOLD, lower_regime=LOCKED, upper_regime=DRIFTING),
                # The Hopf point is not the window's edge: the full system's upper edge lies
                # below it, where the averaged libration cycle ends (near k ≈ 0.028).
                ThresholdSearch(predicted=HOPF, lower_regime=DRIFTING, upper_regime=LOCKED))
    lower, upper = locate_thresholds(searches, desync_k, counting)
    assert len(counting.batches) == max(lower.rounds, upper.rounds)
    assert sum(counting.batches) <= lower.simulations + upper.simulations
    assert counting.batches[0] == 6  # p* and p*·(1 ± 2 %) of both searches in one batch
    assert max(counting.batches) > ThresholdSettings().batch  # a refinement round shares its batch
    assert lower == lower_edge  # merging changes nothing in a search
    assert upper.status is ThresholdStatus.LOCATED and (upper.below, upper.above) == (DRIFTING, LOCKED)
    assert 0.027 < upper.full_system < 0.029  # drifting at 0.027, locked a little above
    assert upper.relative_averaging_error < -0.05


def test_an_edge_at_zero_is_located_with_an_absolute_scale(desync_problem, kernel):
    # Uncoupled pair, u = −(α + e)·ẋ0: oscillator 0 has net linear growth −e and is
    # flagged quenched once its amplitude falls below 0.05 of 2/√β within the window.
    problem = apply_overrides(desync_problem, {"c": 0.0})
    alpha = problem.network.alpha[0]
    base = law(problem, "-k*xdot0", k=alpha)
    found = locate_threshold(lambda e: (problem, base.with_constants({"k": alpha + e})), kernel, 0.0,
                             lower_regime=DRIFTING, upper_regime=QUENCHED,
                             settings=ThresholdSettings(absolute_scale=1e-3))
    assert found.status is ThresholdStatus.LOCATED and (found.below, found.above) == (DRIFTING, QUENCHED)
    assert found.bracket[1] - found.bracket[0] <= 1e-6
    assert math.isnan(found.relative_averaging_error) and found.averaging_error == found.full_system

    # First-order averaging: y = R² obeys ẏ = −e·y − (αβ/4)·y², R(0) = 1; the amplitude is
    # read over the last 10 % of the window, from 0.9·T on, where R is largest.
    rate = alpha * problem.network.beta[0] / 4
    t = (1 - problem.measure.amplitude_window_fraction) * problem.simulation.t_end

    def amplitude(e):
        grows = math.expm1(-e * t)
        return math.sqrt(-e * (grows + 1) / (-e + rate * grows)) if e else math.sqrt(1 / (1 + rate * t))

    edge = brentq(lambda e: amplitude(e) - problem.measure.quench_fraction * 2.0, -1e-2, 1e-2)
    assert edge < 0  # at e = 0 the cubic damping alone decays the amplitude below 0.1 within T
    assert found.full_system == pytest.approx(edge, rel=0.03)


def test_several_edges_in_one_bracket_are_reported_not_resolved(desync_k, kernel, lower_edge):
    # 0.022 lies inside the drifting window: ±40 % reaches locked states on both sides.
    counting = Counting(kernel)
    undirected, directed = locate_thresholds(
        (ThresholdSearch(predicted=0.022),
         ThresholdSearch(predicted=0.022, lower_regime=LOCKED, upper_regime=DRIFTING)),
        desync_k, counting, ThresholdSettings(max_rounds=1))
    assert undirected.status is ThresholdStatus.SEVERAL_EDGES
    assert math.isnan(undirected.full_system) and undirected.below is None and undirected.above is None
    regimes = [r.regime for r in undirected.records]
    assert regimes[0] is LOCKED and regimes[-1] is LOCKED and DRIFTING in regimes
    # Asking for the locked → drifting edge picks the lower one (one refinement round allowed here).
    assert directed.status is ThresholdStatus.BUDGET_EXHAUSTED and (directed.below, directed.above) == (LOCKED, DRIFTING)
    assert directed.bracket[0] <= lower_edge.bracket[0] and lower_edge.bracket[1] <= directed.bracket[1]
    # The bracketing values both searches share are simulated once.
    assert sum(counting.batches) == directed.simulations == undirected.simulations + ThresholdSettings().batch


def test_no_change_in_range_is_not_found(desync_k, kernel):
    found = locate_threshold(desync_k, kernel, 0.0025)  # the uncontrolled desync pair stays locked
    assert found.status is ThresholdStatus.NOT_FOUND
    assert math.isnan(found.full_system) and all(math.isnan(v) for v in found.bracket)
    assert found.searched == pytest.approx((0.0015, 0.0035))
    assert found.simulations == 11 and {r.regime for r in found.records} == {LOCKED}
    data = json.loads(json.dumps(found.to_json(), allow_nan=False))
    assert data["full_system"] == "nan" and data["below"] is None and data["status"] == "not_found"
    assert {"predicted", "full_system", "below", "above", "method"} <= set(data)


def test_a_budget_stops_the_refinement_and_says_so(desync_k, kernel, lower_edge):
    found = locate_threshold(desync_k, kernel, FOLD, settings=ThresholdSettings(max_rounds=1))
    assert found.status is ThresholdStatus.BUDGET_EXHAUSTED
    low, high = found.bracket
    assert high - low > 1e-3 * found.full_system
    assert low <= lower_edge.bracket[0] and lower_edge.bracket[1] <= high  # a real, wider bracket
    assert found.to_json()["below"] == "locked" and found.to_json()["above"] == "drifting"


def _evaluation(omega, amplitude=(2.0, 2.0), flags=(), penalty=None):
    return Evaluation(
        law=UNCONTROLLED, omega=omega, amplitude=amplitude, costs=(0.0,), flags=flags, penalty=penalty,
        penalty_message=None, steps=0, rhs_calls=0,
    )


def test_regimes_and_slip_counts_of_single_evaluations(desync_problem):
    window = analysed_window(desync_problem)
    assert window == desync_problem.simulation.t_end  # paper measure: the whole span from t = 0
    quantum = math.pi / window  # one zero crossing over the window
    assert phase_slips(_evaluation((1.4, 1.4 + quantum)), desync_problem) == 0  # a phase offset, no slip
    assert full_regime(_evaluation((1.4, 1.4 + quantum)), desync_problem) is LOCKED
    assert phase_slips(_evaluation((1.4, 1.4 + 2 * quantum)), desync_problem) == 1
    assert full_regime(_evaluation((1.4, 1.4 + 2 * quantum)), desync_problem) is DRIFTING
    assert phase_slips(_evaluation((1.4, 1.4 + 7 * quantum)), desync_problem) == 3
    assert full_regime(_evaluation((1.4, 1.4), flags=("quenched:1",)), desync_problem) is QUENCHED
    # Without a flag, an amplitude below 0.05 of the free amplitude 2/√β counts as quenched.
    assert full_regime(_evaluation((1.4, 1.4), amplitude=(0.09, 2.0)), desync_problem) is QUENCHED
    assert full_regime(_evaluation((1.4, 1.4), amplitude=(0.11, 2.0)), desync_problem) is LOCKED
    assert full_regime(_evaluation((math.nan, 1.4), flags=("no_frequency:0",), penalty=NO_FREQUENCY),
                       desync_problem) is QUENCHED
    assert full_regime(_evaluation((math.nan, math.nan), amplitude=(math.nan, math.nan), penalty="state_bound"),
                       desync_problem) is FAILED

    robust = replace(desync_problem, measure=replace(desync_problem.measure, kind=FrequencyMeasure.ROBUST,
                                                     transient_fraction=0.3))
    times = robust.simulation.sample_times()
    assert analysed_window(robust) == pytest.approx(times[-1] - times[int(0.3 * len(times))])

    longer = lengthened(desync_problem, 2.5)
    assert longer.simulation.t_end == pytest.approx(2.5 * desync_problem.simulation.t_end)
    spacing = np.diff(desync_problem.simulation.sample_times()[:2])[0]
    assert np.diff(longer.simulation.sample_times()[:2])[0] == pytest.approx(spacing, rel=1e-4)


def test_bad_settings_and_searches_are_rejected():
    with pytest.raises(ValueError, match="absolute_scale"):
        ThresholdSettings().scale(0.0)
    with pytest.raises(ValueError, match="finite"):
        ThresholdSettings().scale(math.inf)
    with pytest.raises(ValueError, match="relative_tolerance"):
        ThresholdSettings(relative_tolerance=0.0)
    with pytest.raises(ValueError, match="batch"):
        ThresholdSettings(batch=0)
    with pytest.raises(ValueError, match="bracket_offsets"):
        ThresholdSettings(bracket_offsets=(0.1, 0.05))
    with pytest.raises(ValueError, match="bracket_offsets"):
        ThresholdSettings(bracket_offsets=())
    with pytest.raises(ValueError, match="window_factor"):
        ThresholdSettings(window_factor=0.5)
    with pytest.raises(ValueError, match="max_simulations"):
        ThresholdSettings(max_simulations=5)
    with pytest.raises(ValueError, match="both locked"):
        ThresholdSearch(predicted=1.0, lower_regime=LOCKED, upper_regime=LOCKED)
    with pytest.raises(ValueError, match="predicted"):
        ThresholdSearch(predicted=math.nan)
    with pytest.raises(ValueError, match="absolute_scale"):
        locate_threshold(lambda v: (None, None), None, 0.0)  # refused before anything is simulated
