"""Continuation of the full system's periodic orbit, against independent computations.

Independent numbers used here:

* :func:`analysis.floquet.floquet` run afresh from the network's initial state at
  branch values on either side of a located point (its own transient, section returns
  and shooting): the stability verdict, the period and the multipliers.
* Direct simulations with the compiled kernel (``workers.LocalEvaluator``), read as
  the confirmation step reads them: ``|Ω0 − Ω1|`` over the second half of a long
  window, on either side of a located fold of cycles.
* A reference simulation (:func:`crystalbox.simulate`) just below the torus point: the
  maxima of x0 stay modulated, at the frequency ``arg μ / T`` of the critical pair.
* Theory: at a fold of cycles a second multiplier is +1, at a Neimark–Sacker point a
  complex pair has modulus 1; the torus's modulation frequency is of the order of the
  frequency at the averaged system's Hopf point (0.01467, first-order averaging).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from analysis.floquet import FloquetSettings, FloquetStatus, floquet
from analysis.orbits import OrbitEnd, OrbitPointKind, OrbitSettings, continue_orbit
from analysis.parameters import apply_parameter
from crystalbox import ConfigError, FrequencyMeasure, SimulationSettings, simulate
from workers import LocalEvaluator

from .conftest import law

#: Looser integration and Newton tolerances for speed; the located values agree with the
#: default tolerances (rtol 1e-11) to about 1e-8 relative.
LOOSE = OrbitSettings(start=FloquetSettings(transient=1000.0), rtol=1e-9, atol=1e-10, newton_tolerance=1e-8,
                      step=0.1, max_step=0.3)


def _frequency_spreads(problem, control, name, values, t_end=8000.0):
    """``|Ω0 − Ω1|`` of direct simulations at each value (robust measure, second half of the window)."""
    problem = replace(
        problem,
        simulation=replace(problem.simulation, t_end=t_end, n_samples=int(4 * t_end)),
        measure=replace(problem.measure, kind=FrequencyMeasure.ROBUST, transient_fraction=0.5),
    )
    evaluator = LocalEvaluator()
    spreads = []
    for value in values:
        full_problem, full_law = apply_parameter(problem, control, name, value)
        (evaluation,) = evaluator.evaluate(full_problem, [full_law])
        assert evaluation.penalty is None, evaluation.penalty_message
        assert not evaluation.flags, evaluation.flags  # neither oscillator quenched
        spreads.append(abs(evaluation.omega[0] - evaluation.omega[1]))
    return spreads


def _late_peaks(problem, control, t_end=4500.0, after=2500.0):
    """The maxima of x0 and their times after ``after`` in a reference simulation."""
    trajectory = simulate(problem.network, control, problem.primitives.sensors,
                          SimulationSettings(t_end=t_end, n_samples=int(10 * t_end) + 1, rtol=1e-8, atol=1e-11))
    late = trajectory.t > after
    x, t = trajectory.x[late, 0], trajectory.t[late]
    at = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])) + 1
    return x[at], t[at]


@pytest.fixture(scope="module")
def desync_upper(desync_problem):
    """The locked orbit of −k·ẋ0 at k = 0.035 continued over [0.028, 0.036] (default tolerances)."""
    control = law(desync_problem, "-k*xdot0", k=0.035)
    settings = OrbitSettings(start=FloquetSettings(transient=1000.0), step=0.1, max_step=0.3)
    return continue_orbit(desync_problem, control, "k", (0.028, 0.036), settings)


@pytest.mark.slow
def test_desync_orbit_loses_stability_at_a_torus_point_confirmed_by_fresh_floquet_runs(desync_problem, desync_upper):
    branch = desync_upper
    assert branch.ends == (OrbitEnd.BOUNDS, OrbitEnd.BOUNDS), branch.message
    assert [p.value for p in branch.points] == sorted(p.value for p in branch.points)  # no fold in this window
    (torus,) = branch.special_points
    assert torus.kind is OrbitPointKind.TORUS and torus.located
    # docs/continuation.md: the full system's multipliers lose stability at k ≈ 0.0300,
    # a little below the averaged Hopf point 0.03119.
    assert 0.0295 < torus.value < 0.0305
    assert torus.bracket[0] < torus.value < torus.bracket[1]
    pair = [m for m in torus.multipliers if m.imag > 0]
    assert len(pair) == 1 and abs(pair[0]) == pytest.approx(1.0, abs=1e-6)
    assert 0 < torus.rotation < math.pi
    # Of the order of the frequency at the averaged system's Hopf point (first-order averaging).
    assert torus.modulation_frequency == pytest.approx(0.01467, rel=0.15)
    assert "loses stability as k decreases" in torus.meaning
    # The branch says: stable above, unstable below.
    for point in branch.points:
        assert point.stable == (point.value > torus.value), point

    # Brute force: floquet() from the network's initial state at branch values either side.
    above = min((p for p in branch.points if p.value > torus.value + 5e-4), key=lambda p: p.value)
    fresh = floquet(desync_problem, law(desync_problem, "-k*xdot0", k=above.value), FloquetSettings(transient=1000.0))
    assert fresh.status is FloquetStatus.CONVERGED and fresh.stable, fresh.message
    assert fresh.period == pytest.approx(above.period, rel=1e-8)
    np.testing.assert_allclose([abs(m) for m in fresh.multipliers], [abs(m) for m in above.multipliers], atol=1e-6)
    np.testing.assert_allclose(fresh.orbit_amplitudes, above.amplitudes, rtol=1e-4)

    # A direct simulation just below the torus point: the peaks of x0 stay modulated, at about
    # the modulation frequency arg μ / T of the critical pair (the torus is small there).
    peaks, times = _late_peaks(desync_problem, law(desync_problem, "-k*xdot0", k=torus.value - 3e-4))
    assert peaks.max() - peaks.min() > 0.1
    centred = peaks - peaks.mean()
    ups = times[1:][(centred[:-1] < 0) & (centred[1:] >= 0)]
    assert len(ups) >= 3
    assert 2 * math.pi / np.mean(np.diff(ups)) == pytest.approx(torus.modulation_frequency, rel=0.08)

    below = max((p for p in branch.points if p.value < torus.value - 5e-4), key=lambda p: p.value)
    fresh = floquet(desync_problem, law(desync_problem, "-k*xdot0", k=below.value), FloquetSettings(transient=1000.0))
    # On the torus side the return map does not close, or shooting finds the unstable orbit inside the torus.
    assert fresh.status in (FloquetStatus.NOT_PERIODIC, FloquetStatus.CONVERGED), fresh.message
    if fresh.converged:
        assert not fresh.stable
        assert fresh.period == pytest.approx(below.period, rel=1e-8)


def test_orbit_branch_to_json_is_plain_data(desync_upper):
    data = json.loads(json.dumps(desync_upper.to_json(), allow_nan=False))
    assert data["parameter"] == "k" and data["ends"] == ["bounds", "bounds"]
    assert len(data["points"]) == len(desync_upper.points)
    point = data["points"][0]
    assert set(point) >= {"value", "period", "frequency", "multipliers", "stable", "amplitudes", "start"}
    assert all(len(m) == 2 for m in point["multipliers"])  # complex as [re, im]
    (special,) = data["special_points"]
    assert special["kind"] == "torus" and special["located"] is True
    assert math.isfinite(special["rotation"])


@pytest.mark.slow
def test_desync_locked_orbit_ends_at_a_fold_of_cycles_confirmed_by_direct_simulation(desync_problem):
    control = law(desync_problem, "-k*xdot0", k=0.015)
    branch = continue_orbit(desync_problem, control, "k", (0.012, 0.02), LOOSE)
    folds = [s for s in branch.special_points if s.kind is OrbitPointKind.CYCLE_FOLD]
    assert len(folds) == 1, branch.message
    (fold,) = folds
    assert fold.located
    # A little above the averaged fold 0.01632 (the error of first-order averaging).
    assert 0.0163 < fold.value < 0.0172
    # Two multipliers at +1 there (the trivial one and the one of the fold).
    assert sorted(abs(m - 1.0) for m in fold.multipliers)[1] < 1e-4
    # The branch turns: stable orbits below the fold on the start's side, unstable after the turn.
    values = [p.value for p in branch.points]
    turn = int(np.argmax(values))
    assert all(p.stable for p in branch.points[:turn]) and not branch.points[-1].stable
    assert max(values) <= fold.value * (1 + 1e-6)
    # Direct simulations: locked 1 % below the fold, drifting 3 % above.
    locked, drifting = _frequency_spreads(desync_problem, control, "k", [fold.value * 0.99, fold.value * 1.03])
    assert locked < 1e-4 < 1e-3 < drifting


@pytest.mark.slow
def test_sync_cos_law_has_a_full_system_critical_gain_at_a_fold_of_cycles(sync_problem):
    # cos ẋ1: its first-order average vanishes, so averaging predicts no critical gain.
    control = law(sync_problem, "cos(xdot1)")
    start = floquet(sync_problem, control, FloquetSettings(transient=500.0))
    assert start.converged and start.stable, start.message
    assert start.frequency == pytest.approx(1.35738, abs=1e-5)  # the locked frequency of the full system
    settings = replace(LOOSE, step=0.2, max_step=0.4, max_steps=8)
    branch = continue_orbit(sync_problem, control, "gamma", (0.45, 1.0), settings, start=start)
    assert branch.ends[1] == OrbitEnd.BOUNDS  # the start is on the upper bound
    assert branch.points[-1].value == 1.0 and branch.points[-1].period == pytest.approx(start.period, rel=1e-8)
    folds = [s for s in branch.special_points if s.kind is OrbitPointKind.CYCLE_FOLD]
    assert folds and folds[0].located, branch.message
    critical = folds[-1].value  # the first fold met coming down from γ = 1
    assert 0.45 < critical < 0.55
    assert "stable synchronised orbit" in folds[-1].meaning
    assert all(p.stable for p in branch.points if p.value > critical + 1e-3 and p.period > folds[-1].period)
    # Direct simulations: drifting 3 % below γ*, locked 3 % above.
    drifting, locked = _frequency_spreads(sync_problem, control, "gamma", [critical * 0.97, critical * 1.03])
    assert locked < 1e-4 < 2e-3 < drifting


def test_no_orbit_at_the_start_gives_an_empty_branch_with_the_reason(sync_problem):
    control = law(sync_problem, "0")
    start = floquet(sync_problem, control, FloquetSettings(transient=0.0, returns=3))
    assert not start.converged
    branch = continue_orbit(sync_problem, control, "gamma", (0.5, 1.5), start=start)
    assert branch.points == () and branch.special_points == ()
    assert branch.ends == (OrbitEnd.NO_START, OrbitEnd.NO_START)
    assert "no periodic orbit at gamma = 1" in branch.message and start.status.message in branch.message
    assert json.loads(json.dumps(branch.to_json()))["points"] == []


def test_bad_input_is_refused_with_a_clear_error(sync_problem):
    control = law(sync_problem, "cos(xdot1)")
    with pytest.raises(ConfigError, match="cannot continue the orbit in 'zeta'"):
        continue_orbit(sync_problem, control, "zeta", (0.0, 1.0))
    with pytest.raises(ValueError, match="outside the bounds"):
        continue_orbit(sync_problem, control, "gamma", (2.0, 3.0))
    with pytest.raises(ValueError, match="low < high"):
        continue_orbit(sync_problem, control, "gamma", (1.0, math.inf))
    with pytest.raises(ValueError, match="min_step <= step <= max_step"):
        OrbitSettings(step=1.0, max_step=0.5)
    with pytest.raises(ValueError, match="rtol"):
        OrbitSettings(rtol=0.0)
    with pytest.raises(ValueError, match="max_turn"):
        OrbitSettings(max_turn=2.0)
    with pytest.raises(ValueError, match="max_iterations"):
        OrbitSettings(max_iterations=1)
