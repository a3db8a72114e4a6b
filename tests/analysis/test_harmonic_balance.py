"""Harmonic balance of the full network against independent numbers: the Lindstedt series
of the van der Pol frequency, long direct integrations (scipy DOP853, zero crossings), and
the network's own vector field evaluated sample by sample."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from analysis.harmonic_balance import (
    HarmonicBalanceSettings,
    HarmonicBalanceStatus,
    HarmonicBranchEnd,
    HarmonicContinuationSettings,
    continue_harmonic_balance,
    harmonic_balance,
    harmonic_convergence,
)
from crystalbox import ConfigError
from crystalbox.expression import law_function
from crystalbox.model import sensor_readout, vector_field, vector_field_coefficients

from .conftest import law, single_oscillator

SINUSOID = HarmonicBalanceSettings(transient=0.0)


def _lindstedt_frequency(omega: float, alpha: float) -> float:
    """ẍ = −ω²x + αẋ(1 − βx²): with y = √β x and τ = ωt it is y'' + y = ε(1 − y²)y',
    ε = α/ω, whose frequency is 1 − ε²/16 + 17ε⁴/3072 + O(ε⁶) (Lindstedt–Poincaré)."""
    epsilon = alpha / omega
    return omega * (1.0 - epsilon**2 / 16.0 + 17.0 * epsilon**4 / 3072.0)


def _lindstedt_first_harmonic(alpha: float, omega: float, beta: float) -> float:
    """y = 2 cos τ + ε(¾ sin τ − ¼ sin 3τ) − ε²/8 cos τ + …: the first harmonic of y has
    amplitude √((2 − ε²/8)² + (3ε/4)²) = 2 + ε²/64 + O(ε⁴); x = y/√β."""
    epsilon = alpha / omega
    return (2.0 + epsilon**2 / 64.0) / math.sqrt(beta)


def _simulated_frequencies(problem, control, *, t_end, transient, rtol):
    """Each oscillator's mean angular frequency from upward zero crossings after a transient,
    and the drift of the unwrapped phase difference per unit time over that window."""
    readout = sensor_readout(problem.primitives.sensors, problem.network)
    u = law_function(control, readout.positions)
    coefficients = vector_field_coefficients(problem.network)
    solution = solve_ivp(lambda t, y: vector_field(y, u(y.tolist()), coefficients), (0.0, t_end),
                         problem.network.initial_state(), method="DOP853", rtol=rtol, atol=rtol * 1e-2,
                         dense_output=True)
    assert solution.status == 0
    times = np.linspace(transient, t_end, int(40 * (t_end - transient)))
    y = solution.sol(times)
    n = problem.network.size
    frequencies, phases = [], []
    for j in range(n):
        x = y[j]
        up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
        crossings = times[up] - x[up] * (times[up + 1] - times[up]) / (x[up + 1] - x[up])
        frequencies.append(2.0 * math.pi * (len(crossings) - 1) / (crossings[-1] - crossings[0]))
        phases.append(np.unwrap(np.arctan2(-y[n + j] / problem.network.omega[j], x)))
    # a fitted slope: the phase difference of a locked pair still wobbles within a period
    drift = float(np.polyfit(times - times[0], phases[0] - phases[1], 1)[0])
    amplitudes = 0.5 * (y[:n].max(axis=1) - y[:n].min(axis=1))
    return np.array(frequencies), drift, amplitudes


# ---------------------------------------------------------------- single oscillator


@pytest.mark.parametrize("alpha", [0.05, 0.1])
def test_small_alpha_frequency_and_amplitude_follow_the_lindstedt_series(alpha):
    omega, beta = 1.3, 2.0
    problem = single_oscillator(omega=omega, alpha=alpha, beta=beta)
    one, nine = harmonic_convergence(problem, law(problem, "0"), (1, 9), settings=SINUSOID)
    assert one.converged and nine.converged
    # One harmonic is first-order averaging: exactly Ω = ω and R = 2/√β.
    assert one.frequency == pytest.approx(omega, abs=1e-12)
    assert one.first_harmonic_amplitudes[0] == pytest.approx(2.0 / math.sqrt(beta), abs=1e-12)
    # Nine harmonics: the second- and fourth-order frequency corrections (ε⁶ ≈ 2e-7 · a
    # small coefficient is what remains).
    assert nine.frequency == pytest.approx(_lindstedt_frequency(omega, alpha), abs=1e-9)
    assert nine.frequency < omega
    epsilon = alpha / omega
    assert nine.first_harmonic_amplitudes[0] == pytest.approx(_lindstedt_first_harmonic(alpha, omega, beta),
                                                              rel=epsilon**4)
    assert nine.peak_amplitudes[0] == pytest.approx(2.0 / math.sqrt(beta), rel=epsilon**2)
    assert abs(nine.coefficients[0, 0]) < 1e-10  # x → −x symmetry: no mean, no even harmonics
    assert np.max(np.abs(nine.coefficients[0, 3::4])) < 1e-10 and np.max(np.abs(nine.coefficients[0, 4::4])) < 1e-10


def test_strongly_nonlinear_oscillator_converges_in_h_to_a_long_integration():
    """α = 0.5 (ε = 0.38): the series needs many harmonics; the reference is a DOP853
    integration at rtol 1e-11 with the period from event-located zero crossings."""
    omega, alpha, beta = 1.3, 0.5, 2.0
    problem = single_oscillator(omega=omega, alpha=alpha, beta=beta)

    def van_der_pol(t, y):  # written out here, independent of crystalbox.model
        return [y[1], -omega**2 * y[0] + alpha * y[1] * (1.0 - beta * y[0] ** 2)]

    def upward(t, y):
        return y[0]

    upward.direction = 1.0
    settled = solve_ivp(van_der_pol, (0.0, 60.0), [1.0, 0.0], method="DOP853", rtol=1e-9, atol=1e-11)
    window = solve_ivp(van_der_pol, (60.0, 200.0), settled.y[:, -1], method="DOP853", rtol=1e-11, atol=1e-13,
                       events=upward)
    crossings = window.t_events[0]
    integrated = 2.0 * math.pi * (len(crossings) - 1) / (crossings[-1] - crossings[0])

    results = harmonic_convergence(problem, law(problem, "0"), (1, 3, 5, 7, 9, 11), settings=SINUSOID)
    assert all(r.converged for r in results)
    errors = [abs(r.frequency - integrated) for r in results]
    print("H, Ω_HB, |Ω_HB − Ω_integrated|:", [(r.harmonics, r.frequency, e) for r, e in zip(results, errors)])
    assert errors[0] > 1e-2  # first order: Ω = ω, off by ε²ω/16
    assert all(later < earlier for earlier, later in zip(errors[:4], errors[1:5]))
    assert errors[-1] < 1e-9
    # against the Lindstedt series too, whose neglected ε⁶ term is ≈ 1e-7 here
    assert results[-1].frequency == pytest.approx(_lindstedt_frequency(omega, alpha), abs=1e-6)


# ----------------------------------------------------------------------- sync preset


@pytest.mark.slow
def test_cos_xdot1_locks_at_the_full_systems_frequency_with_nine_harmonics_not_one(sync_problem):
    control = law(sync_problem, "cos(xdot1)")
    table = harmonic_convergence(sync_problem, control, (1, 3, 5, 7, 9))
    print("H  status  Ω  R0  R1:")
    for r in table:
        print(r.harmonics, r.status.code, f"{r.frequency:.10f}", *(f"{a:.5f}" for a in r.first_harmonic_amplitudes))
    assert all(r.converged for r in table)
    frequencies, drift, amplitudes = _simulated_frequencies(sync_problem, control, t_end=1200.0, transient=400.0,
                                                            rtol=1e-9)
    assert abs(drift) < 1e-5 and frequencies[0] == pytest.approx(frequencies[1], abs=1e-6)  # locked
    simulated = float(frequencies.mean())
    nine = table[-1]
    assert round(nine.frequency, 5) == round(simulated, 5) == 1.35738
    assert abs(nine.frequency - simulated) < 1e-6
    assert nine.first_harmonic_amplitudes[0] == pytest.approx(2.49, abs=0.005)
    assert nine.peak_amplitudes == pytest.approx(tuple(amplitudes), abs=1e-4)
    # One harmonic misses the locked state entirely; the error then falls with H.
    errors = [abs(r.frequency - simulated) for r in table]
    assert errors[0] > 0.02
    assert all(later < earlier for earlier, later in zip(errors, errors[1:]))


def test_the_balanced_residual_is_the_networks_vector_field_sample_by_sample(sync_problem):
    """The series solves the network's equations up to harmonics above H: ẍ − f(x, ẋ, u)
    evaluated point by point by crystalbox.model.vector_field has no component ≤ H."""
    control = law(sync_problem, "cos(xdot1)")
    result = harmonic_balance(sync_problem, control, 5, settings=SINUSOID)
    assert result.converged, result.message
    c, omega, harmonics = np.asarray(result.coefficients), result.frequency, result.harmonics
    theta = 2.0 * math.pi * np.arange(512) / 512
    x = np.zeros((2, 512))
    v = np.zeros((2, 512))
    a = np.zeros((2, 512))
    x += c[:, :1]
    for h in range(1, harmonics + 1):
        cos, sin = np.cos(h * theta), np.sin(h * theta)
        ah, bh = c[:, 2 * h - 1 : 2 * h], c[:, 2 * h : 2 * h + 1]
        x += ah * cos + bh * sin
        v += h * omega * (-ah * sin + bh * cos)
        a += -((h * omega) ** 2) * (ah * cos + bh * sin)
    readout = sensor_readout(sync_problem.primitives.sensors, sync_problem.network)
    u = law_function(control, readout.positions)
    coefficients = vector_field_coefficients(sync_problem.network)
    residual = np.empty((2, 512))
    for m in range(512):
        state = np.concatenate((x[:, m], v[:, m]))
        residual[:, m] = a[:, m] - vector_field(state, u(state.tolist()), coefficients)[2:]
    low = np.fft.rfft(residual, axis=1)[:, : harmonics + 1] / 512
    assert np.max(np.abs(low)) < 1e-9
    assert np.max(np.abs(residual)) > 1e-4  # the truncation leaves harmonics above H
    assert result.positions(theta / omega) == pytest.approx(x, abs=1e-12)


@pytest.mark.slow
def test_continuation_in_gamma_locates_the_fold_that_simulations_bracket(sync_problem):
    """u = γ cos ẋ1 from γ = 1 downwards: the locked solution ends at a fold γ* < 1. Direct
    simulations at γ*(1 ± 0.05): locked above, drifting below."""
    control = law(sync_problem, "cos(xdot1)")
    branch = continue_harmonic_balance(sync_problem, control, "gamma", (0.45, 1.0), 5,
                                       continuation=HarmonicContinuationSettings(max_step=0.05))
    assert branch.folds, branch.message
    fold = branch.folds[0]
    print(f"fold at γ* = {fold.value:.8f}, Ω = {fold.frequency:.8f}; {branch.message}")
    assert fold.located and 0.45 < fold.value < 1.0
    assert branch.values[0] == 1.0 and np.all(branch.values[: fold.index + 1] > fold.value)
    assert branch.end in (HarmonicBranchEnd.PARAMETER_BOUND, HarmonicBranchEnd.POINT_BUDGET)
    # The fold is where the solution ceases to exist: from the branch's solution just
    # above, Newton converges at γ* + 0.003 and finds nothing at γ* − 0.003.
    above = harmonic_balance(sync_problem, law(sync_problem, f"{fold.value + 0.003}*cos(xdot1)"), 5,
                             start=branch.start)
    assert above.converged
    below = harmonic_balance(sync_problem, law(sync_problem, f"{fold.value - 0.003}*cos(xdot1)"), 5, start=above)
    assert below.status is HarmonicBalanceStatus.NOT_CONVERGED
    verdicts = {}
    for factor in (1.05, 0.95):
        gained = law(sync_problem, f"{fold.value * factor}*cos(xdot1)")
        _, drift, _ = _simulated_frequencies(sync_problem, gained, t_end=1400.0, transient=600.0, rtol=1e-8)
        verdicts[factor] = drift
    print("phase-difference drift at γ*(1 ± 0.05):", verdicts)
    assert abs(verdicts[1.05]) < 1e-4  # locked: the phase difference does not drift
    assert abs(verdicts[0.95]) > 3e-3  # drifting: |ΔΩ| ≈ 0.01 measured over a longer window


# ------------------------------------------------------------------- status and input


def test_bad_input_is_refused_with_a_clear_error(sync_problem):
    control = law(sync_problem, "cos(xdot1)")
    with pytest.raises(ValueError, match="harmonics"):
        harmonic_balance(sync_problem, control, 0)
    with pytest.raises(ValueError, match="harmonics"):
        harmonic_convergence(sync_problem, control, ())
    with pytest.raises(ValueError, match="oversampling"):
        HarmonicBalanceSettings(oversampling=3)
    with pytest.raises(ValueError, match="tolerance"):
        HarmonicBalanceSettings(tolerance=math.nan)
    with pytest.raises(ValueError, match="min_step"):
        HarmonicContinuationSettings(step=1.0, max_step=0.1)
    with pytest.raises(ConfigError, match="cannot continue"):
        continue_harmonic_balance(sync_problem, control, "nope", (0.0, 1.0), 3)
    with pytest.raises(ValueError, match="bounds"):
        continue_harmonic_balance(sync_problem, control, "gamma", (1.0, 0.0), 3)
    with pytest.raises(ValueError, match="outside"):
        continue_harmonic_balance(sync_problem, control, "gamma", (0.0, 0.5), 3)
    single = single_oscillator()
    other = harmonic_balance(single, law(single, "0"), 1, settings=SINUSOID)
    with pytest.raises(ValueError, match="oscillators"):
        harmonic_balance(sync_problem, control, 3, start=other)


def test_an_unresolved_spectrum_and_a_blow_up_are_statuses_with_lossless_json(sync_problem):
    coarse = HarmonicBalanceSettings(transient=0.0, oversampling=4, max_samples=16)
    unresolved = harmonic_balance(sync_problem, law(sync_problem, "cos(xdot1)"), 3, settings=coarse)
    assert unresolved.status is HarmonicBalanceStatus.UNRESOLVED and "32 samples" in unresolved.message
    assert unresolved.aliasing > unresolved.residual
    blown = harmonic_balance(sync_problem, law(sync_problem, "exp(exp(exp(xdot0)))"), 3, settings=SINUSOID)
    assert blown.status in (HarmonicBalanceStatus.DIVERGED, HarmonicBalanceStatus.NOT_CONVERGED)
    payload = json.loads(json.dumps(blown.to_json(), allow_nan=False))
    assert payload["status"] == blown.status.code and payload["harmonics"] == 3
    assert len(payload["coefficients"]) == 2 and len(payload["coefficients"][0]) == 7
    failed = harmonic_balance(sync_problem, law(sync_problem, "exp(exp(exp(xdot0)))"), 3)
    assert failed.status is HarmonicBalanceStatus.DIVERGED and math.isnan(failed.frequency)
    assert json.loads(json.dumps(failed.to_json(), allow_nan=False))["frequency"] == "nan"


def test_an_unlocked_pair_has_no_solution_and_says_so(sync_problem):
    """The uncontrolled sync preset drifts (|Ω0 − Ω1| ≈ 0.033): from its simulation there
    is no common-frequency solution to converge to."""
    result = harmonic_balance(sync_problem, law(sync_problem, "0"), 3)
    assert result.status is HarmonicBalanceStatus.NOT_CONVERGED
    assert "residual" in result.message and result.residual > 1e-3
    branch = continue_harmonic_balance(sync_problem, law(sync_problem, "0"), "c", (0.0, 0.05), 3, settings=SINUSOID)
    assert branch.end is HarmonicBranchEnd.START_FAILED and branch.threshold is None and len(branch.values) == 0
    payload = json.loads(json.dumps(branch.to_json(), allow_nan=False))
    assert payload["end"] == "start_failed" and payload["start"]["status"] == "not_converged"
