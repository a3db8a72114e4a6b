"""First-order averaging: analytic limits, a hand derivation, a second method.

Independent numbers used here
-----------------------------
* the van der Pol limit cycle R = 2/√β and the pitchfork normal form
  Ṙ = ((α − k)/2) R − (αβ/8) R³ for u = −k ẋ0 (written out below);
* the reduced equations of the paper's two oscillators with u = −k ẋ0, derived by hand
  in :func:`_hand_derivation` (see docs/averaging.md for the integrals);
* a plain-numpy integrand averaged with scipy's adaptive ``quad``;
* the numerical (quadrature) path against the symbolic path, and its Jacobian against
  central finite differences.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy
from scipy.integrate import quad

from analysis import AveragingMethod, average
from analysis.averaging import trig_monomial_mean
from crystalbox import ExpressionError, Primitives, parse_infix
from crystalbox.expression import symbol

from .conftest import law, single_oscillator

R0, R1, PSI = symbol("R0"), symbol("R1"), symbol("psi1")


def _hand_derivation():
    """Ṙ0, Ṙ1, ψ̇1 for ẍ_j = −ω_j² x_j + a_j ẋ_j − b_j x_j² ẋ_j + c_j ẋ_{1−j}, by hand.

    With x = R cos φ, ẋ = −ωR sin φ: ⟨sin² φ⟩ = 1/2, ⟨sin² φ cos² φ⟩ = 1/8 and
    ⟨sin φ_m sin φ_j⟩ = cos(θ_m − θ_j)/2, ⟨sin φ_m cos φ_j⟩ = sin(θ_m − θ_j)/2.
    """
    alpha0, alpha1, beta0, beta1 = (symbol(n) for n in ("alpha0", "alpha1", "beta0", "beta1"))
    c, k, w, w0, w1 = (symbol(n) for n in ("c2", "k", "omega_ref", "omega0", "omega1"))
    a0, a1, c0, c1 = alpha0 - c - k, alpha1 - c, c, c - k
    r0_dot = a0 / 2 * R0 - alpha0 * beta0 / 8 * R0**3 + c0 / 2 * R1 * sympy.cos(PSI)
    r1_dot = a1 / 2 * R1 - alpha1 * beta1 / 8 * R1**3 + c1 / 2 * R0 * sympy.cos(PSI)
    theta0_dot = (w0**2 - w**2) / (2 * w) + c0 / 2 * R1 / R0 * sympy.sin(PSI)
    theta1_dot = (w1**2 - w**2) / (2 * w) - c1 / 2 * R0 / R1 * sympy.sin(PSI)
    return r0_dot, r1_dot, theta1_dot - theta0_dot, theta0_dot


def test_trig_monomial_means_against_quadrature():
    for p in range(7):
        for q in range(7):
            expected = quad(lambda t: np.cos(t) ** p * np.sin(t) ** q, 0, 2 * np.pi)[0] / (2 * np.pi)
            assert float(trig_monomial_mean(p, q)) == pytest.approx(expected, abs=1e-13)


@pytest.mark.parametrize("beta", [0.5, 1.0, 3.0])
def test_single_van_der_pol_is_the_pitchfork_normal_form(beta):
    alpha = 0.1
    problem = single_oscillator(alpha=alpha, beta=beta)
    system = average(problem, law(problem, "-k*xdot0", k=0.04))
    assert system.method is AveragingMethod.SYMBOLIC
    assert system.state_names == ("R0",)
    a, b, k = symbol("alpha0"), symbol("beta0"), symbol("k")
    expected = (a - k) / 2 * R0 - a * b / 8 * R0**3
    assert sympy.simplify(system.right_hand_sides[0] - expected) == 0
    # u = 0 (k = 0): the limit cycle of the van der Pol oscillator, R = 2/√β.
    radius = 2 / math.sqrt(beta)
    assert system.vector_field(np.array([radius]), {"k": 0.0})[0] == pytest.approx(0.0, abs=1e-15)


def test_two_oscillators_with_velocity_feedback_match_the_hand_derivation(sync_problem):
    system = average(sync_problem, law(sync_problem, "-k*xdot0", k=0.03))
    assert system.state_names == ("R0", "R1", "psi1")
    r0_dot, r1_dot, psi_dot, theta0_dot = _hand_derivation()
    for derived, hand in zip(system.right_hand_sides, (r0_dot, r1_dot, psi_dot)):
        assert sympy.simplify(derived - hand) == 0
    assert sympy.simplify(system.frequency_shift_expression - theta0_dot) == 0
    # The printed equations of the paper (eq:amplitude_and_phase) lack the factor 1/2 on
    # the coupling terms: they are not what averaging gives.
    c0 = symbol("c2")
    paper_r0 = (symbol("alpha0") - c0 - symbol("k")) / 2 * R0 - symbol("alpha0") * symbol("beta0") / 8 * R0**3
    paper_r0 += c0 * R1 * sympy.cos(PSI)
    assert sympy.simplify(system.right_hand_sides[0] - paper_r0) != 0
    assert system.parameters["omega_ref"] == pytest.approx(np.mean(sync_problem.network.omega), rel=1e-15)
    latex = system.latex()
    assert len(latex) == 3 and latex[0].startswith(r"\dot{R_{0}} = ") and r"\bar{\omega}" in latex[2]


def _numpy_forcing(problem, u, t, radii, thetas, w):
    """G_j(τ) written directly in numpy from the model's equation (no sympy)."""
    net = problem.network
    x = [r * np.cos(t + th) for r, th in zip(radii, thetas)]
    v = [-w * r * np.sin(t + th) for r, th in zip(radii, thetas)]
    control = u(x, v)
    forcing = []
    for j in range(net.size):
        g = (w**2 - net.omega[j] ** 2) * x[j] + net.alpha[j] * v[j] * (1 - net.beta[j] * x[j] ** 2)
        g = g + net.c1 * sum(net.kappa[j][m] * x[m] for m in range(net.size))
        g = g + net.c2 * sum(net.epsilon[j][m] * v[m] for m in range(net.size))
        forcing.append(g + net.actuator[j] * control)
    return forcing


def _quad_vector_field(problem, u, state):
    """The averaged right-hand side by adaptive quadrature of the numpy integrand."""
    w = float(np.mean(problem.network.omega))
    radii, psi = state[:2], state[2]
    thetas = (0.0, psi)

    def mean(j, trig):
        integrand = lambda t: _numpy_forcing(problem, u, t, radii, thetas, w)[j] * trig(t + thetas[j])
        return quad(integrand, 0, 2 * np.pi, epsabs=1e-11, epsrel=1e-11, limit=400)[0] / (2 * np.pi)

    r_dot = [-mean(j, np.sin) / w for j in range(2)]
    theta_dot = [-mean(j, np.cos) / (w * radii[j]) for j in range(2)]
    return np.array([r_dot[0], r_dot[1], theta_dot[1] - theta_dot[0]])


@pytest.mark.parametrize(
    ("formula", "u"),
    [
        ("-k*xdot0", lambda x, v: -0.7 * v[0]),
        ("xdot0*xdot1*xdot1 + -0.3*x1", lambda x, v: v[0] * v[1] ** 2 - 0.3 * x[1]),
        ("cos(exp(xdot1 + cos(cos(xdot0))))", lambda x, v: np.cos(np.exp(v[1] + np.cos(np.cos(v[0]))))),
    ],
)
def test_vector_field_matches_adaptive_quadrature_of_a_numpy_integrand(sync_problem, rng, formula, u):
    primitives = Primitives(sensors=("x1", "xdot0", "xdot1"))
    system = average(sync_problem, parse_infix(formula, primitives, {"k": 0.7}))
    for _ in range(3):
        state = np.array([rng.uniform(0.3, 2.5), rng.uniform(0.3, 2.5), rng.uniform(-np.pi, np.pi)])
        np.testing.assert_allclose(system.vector_field(state), _quad_vector_field(sync_problem, u, state), atol=1e-9)


@pytest.mark.parametrize("formula", ["-k*xdot0", "xdot0*xdot1*xdot1 + -0.3*xdot1"])
def test_numerical_and_symbolic_paths_agree(sync_problem, rng, formula):
    law_ = law(sync_problem, formula, k=0.05)
    exact = average(sync_problem, law_, method=AveragingMethod.SYMBOLIC)
    numeric = average(sync_problem, law_, method=AveragingMethod.NUMERICAL)
    assert numeric.method is AveragingMethod.NUMERICAL and numeric.quadrature_nodes >= 32
    assert numeric.latex() == ()
    for _ in range(5):
        state = np.array([rng.uniform(0.2, 2.5), rng.uniform(0.2, 2.5), rng.uniform(-np.pi, np.pi)])
        np.testing.assert_allclose(numeric.vector_field(state), exact.vector_field(state), rtol=0, atol=1e-8)
        np.testing.assert_allclose(numeric.jacobian(state), exact.jacobian(state), rtol=0, atol=1e-8)
        assert numeric.frequency_shift(state) == pytest.approx(exact.frequency_shift(state), abs=1e-8)


def test_numerical_jacobian_matches_finite_differences(sync_problem):
    system = average(sync_problem, law(sync_problem, "cos(exp(xdot1 + cos(cos(xdot0))))"))
    assert system.method is AveragingMethod.NUMERICAL
    state = np.array([1.7, 0.9, -2.0])
    h = 1e-6
    columns = [(system.vector_field(state + h * e) - system.vector_field(state - h * e)) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(system.jacobian(state), np.array(columns).T, atol=1e-7)
    # converged quadrature: doubling the nodes changes nothing
    doubled = system.vector_field(state, nodes=2 * system.quadrature_nodes)
    np.testing.assert_allclose(system.vector_field(state), doubled, atol=1e-12)


def test_zero_amplitude_is_reported_not_raised(sync_problem):
    system = average(sync_problem, law(sync_problem, "-k*xdot0", k=0.03))
    state = np.array([0.0, 1.5, 0.4])
    value = system.vector_field(state)
    assert np.isnan(value[2]) and np.all(np.isfinite(value[:2]))
    assert system.singular_oscillators(state) == (0,)
    assert system.singular_oscillators(np.array([1.0, 1.5, 0.4])) == ()


def test_origin_linearisation_for_identical_oscillators(desync_problem):
    # ω0 = ω1, u = 0: Ȧ = (D/2) A with D = [[α − c, c], [c, α − c]]: rates α/2 and α/2 − c.
    from analysis import apply_overrides

    problem = apply_overrides(desync_problem, {"omega1": desync_problem.network.omega[0]})
    system = average(problem, law(problem, "0"))
    rates = np.sort(np.linalg.eigvals(system.origin_matrix()).real)
    np.testing.assert_allclose(rates, [0.05 - 0.022] * 2 + [0.05] * 2, atol=1e-15)


def test_symbolic_path_refuses_non_polynomial_laws(sync_problem):
    with pytest.raises(ExpressionError, match="polynomial"):
        average(sync_problem, law(sync_problem, "sin(xdot0)"), method=AveragingMethod.SYMBOLIC)


def test_three_oscillator_chain_both_paths_agree_and_match_the_table(rng):
    # A chain 0 – 1 – 2 with diffusive velocity coupling, u = −k ẋ0 on all three.
    from crystalbox import OscillatorNetwork, Problem, SimulationSettings

    net = OscillatorNetwork(
        omega=(1.38, 1.39, 1.40), alpha=(0.1,) * 3, beta=(1.0,) * 3, c1=0.0, c2=0.03, kappa=((0.0,) * 3,) * 3,
        epsilon=((-1.0, 1.0, 0.0), (1.0, -2.0, 1.0), (0.0, 1.0, -1.0)), actuator=(1.0,) * 3,
        x_initial=(1.0, 0.5, 0.2), xdot_initial=(0.0,) * 3,
    )
    problem = Problem(
        name="chain", network=net, primitives=Primitives(sensors=("xdot0", "xdot1", "xdot2")),
        simulation=SimulationSettings(t_end=10.0, n_samples=10),
    )
    law_ = parse_infix("-k*xdot0", problem.primitives, {"k": 0.01})
    exact = average(problem, law_)
    numeric = average(problem, law_, method=AveragingMethod.NUMERICAL)
    assert exact.state_names == ("R0", "R1", "R2", "psi1", "psi2")
    # Ṙ2 by the table: (a2/2) R2 − (b/8) R2³ + (c/2) R1 cos(ψ1 − ψ2) + (−k/2) R0 cos(ψ2)
    r0, r1, r2, p1, p2 = (symbol(n) for n in exact.state_names)
    a, b, c, k = symbol("alpha2"), symbol("beta2"), symbol("c2"), symbol("k")
    hand = (a - c) / 2 * r2 - a * b / 8 * r2**3 + c / 2 * r1 * sympy.cos(p1 - p2) - k / 2 * r0 * sympy.cos(p2)
    assert sympy.simplify(exact.right_hand_sides[2] - hand) == 0
    for _ in range(3):
        state = np.concatenate((rng.uniform(0.3, 2.5, 3), rng.uniform(-np.pi, np.pi, 2)))
        np.testing.assert_allclose(numeric.vector_field(state), exact.vector_field(state), atol=1e-8)
        np.testing.assert_allclose(numeric.jacobian(state), exact.jacobian(state), atol=1e-8)
