"""Limit cycles of the averaged system (analysis.cycles) against independent computations.

The branch born at the desync preset's Hopf point (u = −k·ẋ0) is checked against: the
Hopf frequency of the polar equilibrium continuation (the period at birth), the
amplitude law √(k* − k) of a supercritical Hopf, direct integrations of the averaged
equations with scipy written here (libration above the located cycle end, phase slips
below it; the slip rate at k = 0.024), and the equilibrium fold of the polar
continuation (where the rotation cycle's period diverges: a SNIC).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from analysis.arclength import ContinuationProblem
from analysis.branches import PointKind
from analysis.cycles import (
    AttractorKind,
    AttractorSettings,
    CycleEndReason,
    CycleKind,
    CycleSettings,
    continue_cycle,
    cycle_attractor,
)
from analysis.engine import continue_law
from analysis.equilibria import Stability
from analysis.frame import rotating_frame
from analysis.parameters import continuation_parameter, gain_law

from .conftest import law

BOUNDS = (0.0, 0.2)


@pytest.fixture(scope="module")
def desync(desync_problem):
    """The law, the polar problem, its continuation (Hopf, fold) and the frame of oscillator 1."""
    control = law(desync_problem, "-k*xdot0", k=0.03)
    system, parameter = continuation_parameter(desync_problem, control, "k")
    polar = ContinuationProblem(system=system, parameter=parameter, bounds=BOUNDS)
    result = continue_law(desync_problem, control, "k", BOUNDS)
    (hopf,) = [p for p in result.special_points if p.kind is PointKind.HOPF]
    (fold,) = [p for p in result.special_points if p.kind is PointKind.FOLD]
    frame = rotating_frame(desync_problem, control, reference=1)
    framed = ContinuationProblem(system=frame.system, parameter=parameter, bounds=BOUNDS)
    return {"law": control, "polar": polar, "hopf": hopf, "fold": fold, "frame": frame, "framed": framed}


@pytest.fixture(scope="module")
def branch(desync_problem, desync):
    started = time.perf_counter()
    # Coarse but honest: the located values agree with the defaults' (rtol 1e-9) to 1e-8.
    settings = CycleSettings(rtol=1e-8, atol=1e-10, tolerance=1e-7, max_step=0.25)
    result = continue_cycle(desync_problem, desync["law"], desync["polar"], desync["hopf"], settings)
    return result, time.perf_counter() - started


def _integrate_phase(frame, problem, value, start, transient, window):
    """Unwrapped arg z0 (z0 = R0 e^{i(θ0 − θ1)}) sampled over ``window`` after ``transient``: an
    integration of the averaged frame equations (the system's own tape) with scipy's RK45,
    independent of analysis.cycles (DOP853 on its own evaluation of the field)."""
    parameters = problem.values(value)

    def rhs(_t, y):
        return frame.system.vector_field(y, parameters)

    settle = solve_ivp(rhs, (0.0, transient), start, method="RK45", rtol=1e-9, atol=1e-11)
    times = np.linspace(0.0, window, int(window) + 1)
    run = solve_ivp(rhs, (0.0, window), settle.y[:, -1], method="RK45", rtol=1e-9, atol=1e-11, t_eval=times)
    z = run.y[1] + 1j * run.y[2]
    return times, np.unwrap(np.angle(z)), np.abs(z)


@pytest.mark.slow
def test_the_cycle_born_at_the_supercritical_hopf_is_a_stable_libration_with_the_hopf_period(branch, desync):
    result, seconds = branch
    hopf = desync["hopf"]
    omega = max(abs(complex(e).imag) for e in hopf.eigenvalues)
    assert omega == pytest.approx(0.01467, abs=1e-4)
    first = result.points[0]
    assert result.reference == 1  # R1 = 1.80 > R0 = 0.95 at the Hopf point
    assert result.ends[0] is CycleEndReason.HOPF
    assert first.libration and first.stability is Stability.STABLE
    assert first.period == pytest.approx(2 * math.pi / omega, rel=5e-3)
    assert first.value < hopf.value  # supercritical: the cycle exists below k*, where the equilibrium is unstable
    for point in result.points:
        assert point.trivial_error < 1e-5
        assert point.stability is Stability.STABLE
    assert seconds < 60


@pytest.mark.slow
def test_the_cycle_grows_like_the_square_root_of_the_distance_to_the_hopf(branch, desync):
    result, _ = branch
    k_star = desync["hopf"].value
    near = [p for p in result.points if k_star - p.value < 3e-4][:4]
    assert len(near) >= 3
    # Half the peak-to-peak swing of R0 squared over the distance: constant for a Hopf cycle.
    ratios = [((p.max_amplitudes[0] - p.min_amplitudes[0]) / 2) ** 2 / (k_star - p.value) for p in near]
    assert max(ratios) / min(ratios) < 1.1, ratios


@pytest.mark.slow
def test_the_libration_ends_where_r0_reaches_zero_as_direct_integration_shows(branch, desync):
    result, _ = branch
    (end,) = [s for s in result.special_points if s.kind is CycleKind.CYCLE_END and s.reason == "amplitude_zero"]
    assert end.located
    assert 0.027 < end.value < 0.029
    assert min(end.bracket) <= end.value <= max(end.bracket)
    frame, framed = desync["frame"], desync["framed"]
    start = end.state
    # Above: ψ librates (the phase of z0 stays bounded); below: it slips by 2π per period.
    _, above, _ = _integrate_phase(frame, framed, 1.02 * end.value, start, 2000.0, 2500.0)
    assert np.ptp(above) < 2 * math.pi
    _, below, _ = _integrate_phase(frame, framed, 0.98 * end.value, start, 2000.0, 2500.0)
    assert below[-1] - below[0] < -3 * 2 * math.pi  # T ≈ 700 there: three slips or more
    after = [p for p in result.points if p.value < end.value]
    assert after and all(p.winding == (-1,) for p in after)
    assert all(p.winding == (0,) for p in result.points if p.value > end.bracket[0])


@pytest.mark.slow
def test_the_rotation_cycle_ends_where_its_period_diverges_at_the_equilibrium_fold(branch, desync):
    result, _ = branch
    assert result.ends[1] is CycleEndReason.PERIOD_DIVERGES
    (end,) = [s for s in result.special_points if s.reason == "period_diverges"]
    assert end.period > CycleSettings().max_period
    limit = end.bracket[1]
    # The fold of the polar equilibria (located by the equilibrium continuation): a SNIC.
    assert limit == pytest.approx(desync["fold"].value, abs=2e-5)
    assert desync["fold"].value == pytest.approx(0.01632158568, abs=1e-8)
    periods = [p.period for p in result.points]
    assert periods[-1] == max(periods)
    payload = json.loads(json.dumps(result.to_json()))
    assert payload["ends"] == ["hopf", "period_diverges"]
    assert {s["kind"] for s in payload["special_points"]} == {"cycle_end"}
    assert all(-math.pi < p["polar"][2] <= math.pi for p in payload["points"])


@pytest.mark.slow
def test_attractors_of_the_averaged_system_in_each_regime(desync):
    frame, framed = desync["frame"], desync["framed"]
    hopf = desync["hopf"]
    start = frame.from_polar(np.array(hopf.state)) + np.array([0.0, 0.05, 0.0])
    settings = AttractorSettings(transient=3000.0)
    rotation = cycle_attractor(frame, framed, 0.024, start, settings)
    assert rotation.kind is AttractorKind.ROTATION and rotation.winding == (-1,)
    assert rotation.frequency_difference == pytest.approx(2 * math.pi / rotation.period)
    # The slip rate of an independent integration: mean d(arg z0)/dt over many slips.
    times, phase, _ = _integrate_phase(frame, framed, 0.024, start, 3000.0, 6000.0)
    slips = np.flatnonzero(np.diff(np.floor(phase / (2 * math.pi))))
    span = slips[-1] - slips[0]
    rate = (phase[slips[-1]] - phase[slips[0]]) / (times[slips[-1]] - times[slips[0]])
    assert span > 0 and len(slips) >= 6
    assert rotation.frequency_difference == pytest.approx(abs(rate), rel=2e-3)
    assert 0.006 < rotation.frequency_difference < 0.009  # the full system drifts at |ΔΩ| ≈ 0.007–0.008
    libration = cycle_attractor(frame, framed, 0.0300, start, settings)
    assert libration.kind is AttractorKind.LIBRATION and libration.frequency_difference == 0.0
    assert libration.min_amplitudes[0] > 0.1
    locked = cycle_attractor(frame, framed, 0.035, start, settings)
    assert locked.kind is AttractorKind.EQUILIBRIUM
    assert math.isnan(locked.period)
    assert json.loads(json.dumps(rotation.to_json()))["kind"] == "rotation"


def test_invalid_input_is_rejected_with_a_clear_error(desync_problem, desync):
    with pytest.raises(ValueError, match="Hopf point"):
        continue_cycle(desync_problem, desync["law"], desync["polar"], desync["fold"])
    with pytest.raises(ValueError, match="min_step"):
        CycleSettings(step=1.0, max_step=0.1)
    with pytest.raises(ValueError, match="integrator"):
        CycleSettings(integrator="Euler")
    with pytest.raises(ValueError, match="max_period"):
        CycleSettings(max_period=math.inf)
    with pytest.raises(ValueError, match="start"):
        cycle_attractor(desync["frame"], desync["framed"], 0.03, [1.0, 0.0])
    with pytest.raises(ValueError, match="frame's system"):
        cycle_attractor(desync["frame"], desync["polar"], 0.03, [1.0, 1.0, 0.0])


@pytest.mark.slow
def test_sync_gain_cycle_turns_into_beating_between_the_full_systems_beating_and_locked_gains(sync_problem):
    """u = −γ·ẋ0 on the sync preset (continued in γ, law γ·u): the supercritical Hopf at
    γ* = 0.0659 is not the locking edge; the libration ends at a lower γ, which must lie
    between the full system's beating (0.059) and locked (0.072) gains."""
    control = law(sync_problem, "-xdot0")
    system, parameter = continuation_parameter(sync_problem, control, "gamma")
    polar = ContinuationProblem(system=system, parameter=parameter, bounds=(0.0, 0.2))
    result = continue_law(sync_problem, control, "gamma", (0.0, 0.2))
    (hopf,) = [p for p in result.special_points if p.kind is PointKind.HOPF]
    assert hopf.value == pytest.approx(0.0659, abs=1e-4)
    branch = continue_cycle(sync_problem, gain_law(control), polar, hopf, CycleSettings())
    kinds = [s.kind for s in branch.special_points]
    assert kinds == [CycleKind.CYCLE_END]  # the parameter decreases monotonically: no fold of cycles
    (end,) = branch.special_points
    assert end.located and 0.059 < end.value < 0.0659
    assert branch.ends[1] is CycleEndReason.PARAMETER_BOUND
    frame = rotating_frame(sync_problem, gain_law(control), reference=branch.reference)
    framed = ContinuationProblem(system=frame.system, parameter=parameter, bounds=(0.0, 0.2))
    _, above, _ = _integrate_phase(frame, framed, 1.02 * end.value, end.state, 1000.0, 1000.0)
    assert np.ptp(above) < 2 * math.pi
    _, below, _ = _integrate_phase(frame, framed, 0.98 * end.value, end.state, 1000.0, 1000.0)
    assert abs(below[-1] - below[0]) > 4 * 2 * math.pi


@pytest.mark.slow
def test_the_cycle_of_a_numerically_averaged_law_stays_on_its_branch(sync_problem):
    """sin ẋ1 on the sync preset: with steps of 0.15 the corrector jumped from the libration
    (min R0 = 0.73 at γ = 0.0887) to another family of cycles at γ = 0.0954, reporting ten
    folds of cycles at one value. On its own branch the libration ends like sin ẋ0's (the
    pair's symmetry): R0 reaches 0 at γ = 0.08255, and beyond it ψ rotates."""
    control = law(sync_problem, "sin(xdot1)")
    system, parameter = continuation_parameter(sync_problem, control, "gamma")
    polar = ContinuationProblem(system=system, parameter=parameter, bounds=(0.075, 0.2))
    result = continue_law(sync_problem, control, "gamma", (0.075, 0.2))
    (hopf,) = [p for p in result.special_points if p.kind is PointKind.HOPF]
    branch = continue_cycle(sync_problem, gain_law(control), polar, hopf, CycleSettings())
    assert [(s.kind, s.reason) for s in branch.special_points] == [(CycleKind.CYCLE_END, "amplitude_zero")]
    assert branch.special_points[0].value == pytest.approx(0.08255, abs=2e-5)
    values = [p.value for p in branch.points]
    assert all(b < a for a, b in zip(values, values[1:]))  # γ decreases along the branch: no jump back up
