"""Floquet multipliers by shooting, against analytic limits and independent computations.

Independent numbers used here:

* van der Pol's period by Lindstedt–Poincaré: with ε = α/ω,
  T = (2π/ω)(1 + ε²/16 − 5ε⁴/3072 + …), so T = (2π/ω)(1 + ε²/16) to O(ε⁴).
* Its non-trivial multiplier from averaging: Ṙ = (α/2)R(1 − βR²/4) linearised at
  R = 2/√β decays at the rate −α, so μ = exp(−αT) to O(ε²) in the exponent.
* Liouville's formula: det M = exp(∫₀ᵀ tr J dt), with the trace written out by hand and
  integrated along the orbit from the reference simulator.
* The monodromy matrix by central finite differences of the reference right-hand side.
* The reference simulation's observed frequency.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp, trapezoid

from analysis import Stability, average, find_equilibria
from analysis.floquet import FloquetSettings, FloquetStatus, classify_multipliers, closed_loop, floquet
from crystalbox import FrequencyMeasure, SimulationSettings, evaluate, simulate
from crystalbox.simulation import controlled_rhs

from .conftest import law, single_oscillator


@pytest.fixture(scope="module")
def sync_orbit(sync_problem):
    """The sync preset with the table law sin(ẋ1): a stable locked orbit."""
    control = law(sync_problem, "sin(xdot1)")
    return sync_problem, control, floquet(sync_problem, control, FloquetSettings(transient=300.0))


def test_single_van_der_pol_period_and_multiplier_match_the_analytic_limits():
    omega, alpha = 1.3, 0.1
    problem = single_oscillator(omega=omega, alpha=alpha, beta=1.0)
    result = floquet(problem, law(problem, "0"), FloquetSettings(transient=200.0))
    assert result.status is FloquetStatus.CONVERGED, result.message
    epsilon = alpha / omega
    assert result.period == pytest.approx(2 * math.pi / omega * (1 + epsilon**2 / 16), rel=1e-6)
    assert result.frequency == pytest.approx(2 * math.pi / result.period, rel=1e-15)
    assert result.trivial_error < 1e-6
    (mu,) = result.nontrivial_multipliers
    assert mu.imag == 0.0
    assert math.log(mu.real) == pytest.approx(-alpha * result.period, rel=5e-3)
    assert result.stability is Stability.STABLE and result.stable
    assert result.orbit_amplitudes[0] == pytest.approx(2.0, rel=1e-2)  # 2/√β


def test_repelling_cycle_is_found_from_a_start_and_is_unstable():
    # α < 0 reverses time: the cycle R = 2/√β repels at the rate |α|, μ = exp(|α| T).
    alpha = -0.05
    problem = single_oscillator(alpha=alpha, beta=1.0)
    settings = FloquetSettings(transient=0.0, returns=2, closure_tolerance=0.5)
    result = floquet(problem, law(problem, "0"), settings, start=[2.0, 0.0])
    assert result.status is FloquetStatus.CONVERGED, result.message
    assert result.stability is Stability.UNSTABLE and not result.stable
    (mu,) = result.nontrivial_multipliers
    assert math.log(mu.real) == pytest.approx(-alpha * result.period, rel=5e-3)
    assert result.trivial_error < 1e-6


def test_jacobian_matches_finite_differences_of_the_vector_field(sync_problem, rng):
    for formula in ("sin(xdot1)*cos(xdot0)", "-xdot0*exp(exp(k) + cos(k))", "exp(xdot0 + xdot1*xdot1)", "0"):
        loop = closed_loop(sync_problem, law(sync_problem, formula, k=0.3))
        for _ in range(3):
            state = rng.uniform(-1.5, 1.5, size=4)
            h = 1e-6
            numeric = np.column_stack(
                [(loop.rhs(state + h * e) - loop.rhs(state - h * e)) / (2 * h) for e in np.eye(4)]
            )
            np.testing.assert_allclose(loop.jacobian(state), numeric, rtol=1e-7, atol=1e-8)


def test_sync_law_orbit_is_stable_and_its_frequency_matches_the_simulation(sync_orbit):
    problem, control, result = sync_orbit
    assert result.status is FloquetStatus.CONVERGED, result.message
    assert result.stable and result.trivial_error < 1e-6
    assert max(abs(m) for m in result.nontrivial_multipliers) < 0.95
    short = replace(
        problem,
        simulation=replace(problem.simulation, t_end=1000.0, n_samples=5000, rtol=1e-8, atol=1e-10),
        measure=replace(problem.measure, kind=FrequencyMeasure.ROBUST, transient_fraction=0.5),
    )
    measured = evaluate(short, control, flag_quenching=False)
    # Both oscillators run at the orbit's frequency (the robust measure is accurate to
    # about 1e-5 over this window).
    np.testing.assert_allclose(measured.omega, [result.frequency] * 2, atol=1e-4)


def test_quenching_law_gives_a_stable_orbit_on_the_large_oscillator(sync_problem):
    # -ẋ0 damps oscillator 0 (α − 1 < 0); it is driven by oscillator 1 at a small amplitude.
    result = floquet(sync_problem, law(sync_problem, "-xdot0"), FloquetSettings(transient=300.0))
    assert result.status is FloquetStatus.CONVERGED, result.message
    assert result.section == 1 and result.stable
    assert result.orbit_amplitudes[0] < 0.05 < 1.0 < result.orbit_amplitudes[1]


def test_monodromy_matches_finite_differences_of_the_reference_flow(sync_orbit):
    problem, control, result = sync_orbit
    rhs = controlled_rhs(problem.network, control, problem.primitives.sensors)
    start = np.array(result.orbit_start)
    h = 1e-5

    def flow(y0):
        solution = solve_ivp(rhs, (0.0, result.period), y0, method="DOP853", rtol=1e-12, atol=1e-13)
        return solution.y[:, -1]

    numeric = np.column_stack([(flow(start + h * e) - flow(start - h * e)) / (2 * h) for e in np.eye(4)])
    # Central differences: error O(h²) + O(tol / h), about 1e-10 here.
    np.testing.assert_allclose(result.monodromy, numeric, atol=1e-8)
    # The orbit closes under the independent integration too.
    np.testing.assert_allclose(flow(start), start, atol=1e-9)


def test_determinant_of_the_monodromy_obeys_liouville(sync_orbit):
    problem, control, result = sync_orbit
    net = problem.network
    settings = SimulationSettings(t_end=result.period, n_samples=4001, rtol=1e-11, atol=1e-12)
    orbit = simulate(replace(net, x_initial=result.orbit_start[:2], xdot_initial=result.orbit_start[2:]),
                     control, problem.primitives.sensors, settings)
    x, v = orbit.x, orbit.xdot
    alpha, beta = np.array(net.alpha), np.array(net.beta)
    # tr J = Σ α_j(1 − β_j x_j²) + c2 Σ ε_jj + Σ g_j ∂u/∂ẋ_j, with u = sin(ẋ1): ∂u/∂ẋ1 = cos(ẋ1).
    trace = (
        (alpha * (1 - beta * x**2)).sum(axis=1) + net.c2 * np.trace(net.epsilon) + net.actuator[1] * np.cos(v[:, 1])
    )
    # The trapezoid rule over a full period of a smooth periodic integrand is spectrally
    # accurate (the two agree to about 1e-12).
    integral = trapezoid(trace, orbit.t)
    assert np.linalg.det(result.monodromy) == pytest.approx(math.exp(integral), rel=1e-9)
    assert np.prod(result.multipliers).real == pytest.approx(math.exp(integral), rel=1e-9)


@pytest.mark.parametrize("k", [0.0, 0.05])
def test_floquet_exponents_agree_with_the_averaged_eigenvalues(desync_problem, k):
    # The non-trivial Floquet exponents log|μ|/T of the locked orbit are the real parts of
    # the eigenvalues of the averaged system at its stable locked state, up to the O(ε²)
    # error of first-order averaging (ε = α/ω ≈ 0.07).
    control = law(desync_problem, "-k*xdot0", k=k)
    result = floquet(desync_problem, control, FloquetSettings(transient=500.0))
    assert result.status is FloquetStatus.CONVERGED and result.stable, result.message
    search = find_equilibria(average(desync_problem, control), np.array([2.0, 2.0]))
    (locked,) = [e for e in search.equilibria if e.stable and not e.trivial]
    exponents = sorted(e for i, e in enumerate(result.exponents) if i != result.trivial_index)
    np.testing.assert_allclose(exponents, sorted(v.real for v in locked.eigenvalues), atol=1e-3)
    assert result.frequency == pytest.approx(locked.frequency, abs=1e-3)


def test_loss_of_locking_is_not_periodic(desync_problem):
    # At k = 0.02 the averaged system has no stable locked state and the full system slips
    # phase every ~800 time units; between slips the return map nearly closes, as it does
    # 2000 time units in.
    result = floquet(desync_problem, law(desync_problem, "-k*xdot0", k=0.02), FloquetSettings(transient=2000.0))
    assert result.status is FloquetStatus.NOT_PERIODIC, result.message
    assert result.closure < 0.01  # it was the shooting, not the closure test, that decided


def test_shooting_that_diverges_stops_instead_of_integrating_where_it_leads(desync_problem):
    """At k = 0.02 after 1500 time units Newton walks off to a large, stiff oscillation.

    Before the guard on how far the start may move, the next variational integration there
    ran for minutes (DOP853 at rtol 1e-11 on a stiff orbit); now shooting fails within its
    first steps and says why.
    """
    result = floquet(desync_problem, law(desync_problem, "-k*xdot0", k=0.02), FloquetSettings(transient=1500.0))
    assert result.status in (FloquetStatus.NEWTON_FAILED, FloquetStatus.NOT_PERIODIC), result.message
    assert "left the admissible region" in result.message and result.newton_iterations <= 3


def test_uncontrolled_sync_preset_is_not_periodic(sync_problem):
    # Outside the Arnold tongue (Δω = 0.04 > c = 0.022): a beat at sqrt(Δω² − c²) ≈ 0.033.
    result = floquet(sync_problem, law(sync_problem, "0"), FloquetSettings(transient=300.0))
    assert result.status is FloquetStatus.NOT_PERIODIC, result.message
    assert result.closure > 0.01 and result.multipliers == () and math.isnan(result.period)
    assert not result.stable


def test_quenched_oscillator_has_no_orbit():
    problem = single_oscillator(alpha=0.1)
    result = floquet(problem, law(problem, "-k*xdot0", k=0.3), FloquetSettings(transient=600.0))
    assert result.status is FloquetStatus.NO_OSCILLATION, result.message


def test_blow_up_is_reported_as_diverged():
    problem = single_oscillator(alpha=0.1)
    # ẍ ≈ e^k ẋ³ for large ẋ outgrows the van der Pol saturation −αβx²ẋ: finite-time blow-up.
    result = floquet(problem, law(problem, "exp(k)*xdot0*xdot0*xdot0", k=1.0))
    assert result.status is FloquetStatus.DIVERGED, result.message
    assert result.to_json()["status"] == "diverged"


def test_classification_of_multipliers():
    ordered, trivial, error, stability = classify_multipliers([0.5, 1.0 + 1e-9, -0.2 + 0.1j, -0.2 - 0.1j], 1e-6)
    assert ordered[trivial] == 1.0 + 1e-9 and error == pytest.approx(1e-9)
    assert [abs(m) for m in ordered] == sorted((abs(m) for m in ordered), reverse=True)
    assert stability is Stability.STABLE
    assert classify_multipliers([1.0, 1.2], 1e-6)[3] is Stability.UNSTABLE
    assert classify_multipliers([1.0, 1.0 - 1e-8], 1e-6)[3] is Stability.NEUTRAL


def test_settings_name_the_bad_value():
    with pytest.raises(ValueError, match="returns"):
        FloquetSettings(returns=1)
    with pytest.raises(ValueError, match="rtol"):
        FloquetSettings(rtol=0.0)
    with pytest.raises(ValueError, match="length 2N"):
        problem = single_oscillator()
        floquet(problem, law(problem, "0"), start=[1.0, 0.0, 0.0])
