"""Averaging at N: mean-field sensors, the closed-form amplitude equations, predicted r.

Independent numbers used here
-----------------------------
* the definition of the mean field, Xdot = Σ_j xdot<j> / N, and the hand-derived
  structure of the averaged equations for global diffusive coupling with u = k·Xdot:
  M = diag((α − c2)/2 + i(ω_j² − ω²)/(2ω)) + (c2 + k)/(2N) 𝟙𝟙ᵀ;
* the symbolic and the quadrature paths of :func:`analysis.average` (a second method)
  for the closed form, and central finite differences for its Jacobian;
* the full network integrated by the reference simulator (DOP853) and its Kuramoto
  order parameter from Hilbert phases, for the predicted r.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import sympy

from analysis import AveragingMethod, average, prepare_law
from analysis.network import (
    OrderParameterSettings,
    PredictionStatus,
    amplitude_equations,
    compare_order_parameter,
    initial_amplitudes,
    mean_field_law,
    order_parameter,
    predict_order_parameter,
)
from analysis.symbolic import expand_mean_fields, sensor_expression
from crystalbox import ExpressionError, OscillatorNetwork, Primitives, Problem, SimulationSettings, parse_infix
from crystalbox.expression import symbol


def global_network(
    size: int, *, c2: float = 0.05, spread: float = 0.01, seed: int = 1, kappa_ring: float = 0.0, **extra
) -> OscillatorNetwork:
    """N van der Pol oscillators (α = 0.1, β = 1), ω_j = 1 ± spread, global diffusive coupling."""
    rng = np.random.default_rng(seed)
    omega = 1.0 + spread * rng.uniform(-1.0, 1.0, size)
    epsilon = np.ones((size, size)) / size - np.eye(size)
    ring = np.roll(np.eye(size), 1, axis=1) + np.roll(np.eye(size), -1, axis=1) if size > 2 else np.zeros((size, size))
    return OscillatorNetwork(
        omega=tuple(omega), alpha=(0.1,) * size, beta=(1.0,) * size, c1=kappa_ring, c2=c2,
        kappa=tuple(map(tuple, ring)), epsilon=tuple(map(tuple, epsilon)), actuator=(1.0,) * size,
        x_initial=tuple(rng.uniform(-2.0, 2.0, size)), xdot_initial=tuple(rng.uniform(-2.0, 2.0, size)), **extra,
    )


def network_problem(network: OscillatorNetwork, sensors: tuple[str, ...], *, t_end: float = 600.0) -> Problem:
    # rtol 1e-7 keeps a 10-oscillator reference run at about 2 s; r moves by < 1e-4.
    simulation = SimulationSettings(t_end=t_end, n_samples=int(8 * t_end), rtol=1e-7, atol=1e-9)
    return Problem(name="network", network=network, primitives=Primitives(sensors=sensors), simulation=simulation)


def velocities(size: int) -> tuple[str, ...]:
    return tuple(f"xdot{j}" for j in range(size))


def test_mean_field_sensors_expand_to_per_oscillator_means():
    network = global_network(6, clusters=(2, 4))
    xdot = [symbol(f"xdot{j}") for j in range(6)]
    x = [symbol(f"x{j}") for j in range(6)]
    assert sympy.simplify(sensor_expression("Xdot", network) - sum(xdot) / 6) == 0
    assert sympy.simplify(sensor_expression("X_c1", network) - sum(x[2:]) / 4) == 0
    law = symbol("k") * symbol("Xdot") ** 2 + symbol("X")
    expanded = expand_mean_fields(law, network, ("Xdot",))  # X is not a sensor here: left alone
    assert sympy.simplify(expanded - (symbol("k") * (sum(xdot) / 6) ** 2 + symbol("X"))) == 0
    with pytest.raises(ExpressionError, match="cluster 2"):
        sensor_expression("Xdot_c2", network)


def test_a_law_in_Xdot_prepares_and_averages_as_the_same_law_in_the_sum():
    network = global_network(3, c2=0.04)
    mean_field = network_problem(network, ("Xdot",))
    summed = network_problem(network, velocities(3))
    by_name = prepare_law(parse_infix("k*Xdot", mean_field.primitives, {"k": -0.2}), mean_field)
    by_sum = prepare_law(mean_field_law(summed.primitives, 3, -0.2), summed)
    assert by_name.kind == by_sum.kind == "linear"
    assert by_name.coefficients == by_sum.coefficients
    assert by_name.description == "linear mean-field velocity feedback on all 3 oscillators with gain 0.2"
    one = average(mean_field, by_name, method=AveragingMethod.NUMERICAL)
    other = average(summed, by_sum, method=AveragingMethod.NUMERICAL)
    state = np.array([1.9, 1.7, 2.1, 0.4, -1.1])
    np.testing.assert_allclose(one.vector_field(state), other.vector_field(state), rtol=1e-12, atol=1e-14)
    # The closed form reads the mean field too, and mean_field_law uses the sensor when it exists.
    named_law = mean_field_law(mean_field.primitives, 3, -0.2)
    assert named_law.tokens == ("mul", "k", "Xdot")
    np.testing.assert_allclose(amplitude_equations(mean_field, named_law).linear,
                               amplitude_equations(summed, by_sum.law).linear, rtol=1e-14, atol=1e-16)


def test_closed_form_has_the_hand_derived_mean_field_structure():
    size, c2, k = 7, 0.05, -0.3
    problem = network_problem(global_network(size, c2=c2), velocities(size))
    equations = amplitude_equations(problem, mean_field_law(problem.primitives, size, k))
    omega = np.asarray(problem.network.omega)
    w = omega.mean()
    expected = np.diag((0.1 - c2) / 2 + 1j * (omega**2 - w**2) / (2 * w)) + (c2 + k) / (2 * size)
    np.testing.assert_allclose(equations.linear, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(equations.cubic, 0.1 / 8)
    # The limit cycle of one oscillator, R = 2/√β, for u = 0 and no coupling.
    single = network_problem(global_network(1, c2=0.0), ("xdot0",))
    lone = amplitude_equations(single, parse_infix("0*xdot0", single.primitives))
    assert lone.polar_vector_field(np.array([2.0]))[0] == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize(
    ("size", "method"), [(2, AveragingMethod.SYMBOLIC), (4, AveragingMethod.NUMERICAL)]
)
def test_closed_form_matches_average(size, method):
    # Position coupling on a ring, velocity coupling global, a mean-field law plus a
    # position feedback: every block of M is exercised.
    problem = network_problem(global_network(size, c2=0.05, spread=0.05, kappa_ring=0.03), velocities(size) + ("x1",))
    sum_law = " + ".join(f"xdot{j}" for j in range(size))
    law = parse_infix(f"k*{1 / size!r}*({sum_law}) + 0.02*x1", problem.primitives, {"k": -0.15})
    reference = average(problem, law, method=method)
    equations = amplitude_equations(problem, law)
    rng = np.random.default_rng(7)
    for _ in range(5):
        state = np.concatenate((rng.uniform(0.5, 2.5, size), rng.uniform(-math.pi, math.pi, size - 1)))
        np.testing.assert_allclose(equations.polar_vector_field(state), reference.vector_field(state),
                                   rtol=1e-10, atol=1e-12)
        assert equations.frequency_shift(state) == pytest.approx(reference.frequency_shift(state), abs=1e-12)


def test_fast_linear_gains_agree_with_prepare_law():
    problem = network_problem(global_network(6, kappa_ring=0.02), velocities(6) + ("x2", "x4"))
    law = parse_infix("k*(xdot0 + xdot3)*cos(k) + 2*(0.5*x2 + -1.5*x4) + 0.3", problem.primitives, {"k": 0.7})
    slow = amplitude_equations(problem, prepare_law(law, problem))
    fast = amplitude_equations(problem, law)
    np.testing.assert_allclose(fast.linear, slow.linear, rtol=1e-13, atol=1e-15)


def test_real_jacobian_against_finite_differences():
    problem = network_problem(global_network(5), velocities(5))
    equations = amplitude_equations(problem, mean_field_law(problem.primitives, 5, -0.1))
    y = np.random.default_rng(3).uniform(-2.0, 2.0, 10)
    h = 1e-6
    numeric = np.column_stack([
        (equations.real_vector_field(y + h * e) - equations.real_vector_field(y - h * e)) / (2 * h) for e in np.eye(10)
    ])
    np.testing.assert_allclose(equations.real_jacobian(y), numeric, rtol=1e-7, atol=1e-9)


def test_closed_form_refuses_a_nonlinear_law():
    problem = network_problem(global_network(3), velocities(3))
    for formula in ("k*xdot0*xdot1", "sin(xdot0)", "k*xdot0*xdot0"):
        with pytest.raises(ExpressionError, match="linear law"):
            amplitude_equations(problem, parse_infix(formula, problem.primitives))
        with pytest.raises(ExpressionError, match="linear law"):
            amplitude_equations(problem, prepare_law(parse_infix(formula, problem.primitives), problem))


def test_order_parameter_of_amplitudes():
    assert order_parameter(np.array([1.0, 3.0])) == pytest.approx(1.0)
    assert order_parameter(np.exp(2j * np.pi * np.arange(5) / 5)) == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(initial_amplitudes(network_problem(global_network(1, c2=0.0), ("xdot0",))).real,
                               global_network(1, c2=0.0).x_initial)


@pytest.fixture(scope="module")
def ten() -> Problem:
    return network_problem(global_network(10), velocities(10))


def test_synchronised_uncontrolled_network_predicted_r_matches_simulation(ten):
    comparison = compare_order_parameter(ten, mean_field_law(ten.primitives, 10, 0.0))
    assert comparison.simulation_status == "success"
    assert comparison.predicted.status is PredictionStatus.SUCCESS
    assert comparison.simulated_mean_r > 0.9  # the population is synchronised
    assert abs(comparison.difference) < 0.05
    assert comparison.amplitude_error < 0.05
    # Locked: one collective frequency, within the frequency spread of the population.
    frequencies = np.asarray(comparison.predicted.final_frequencies)
    assert np.ptp(frequencies) < 1e-6
    assert min(ten.network.omega) < frequencies[0] < max(ten.network.omega)


def test_desynchronising_mean_field_feedback_lowers_r_as_the_simulation_shows(ten):
    # The scan is on the averaged prediction alone (cheap); the full network then checks
    # the gain it picks. The feedback turns the phase coupling K = c2/2 into (c2 + k)/2;
    # Kuramoto's threshold for detunings uniform on ±γ is K_c = 4γ/π (Strogatz, Physica D
    # 143, 2000), so incoherence needs k < 2 K_c − c2.
    gains = -np.array([0.01, 0.02, 0.04, 0.06, 0.1, 0.2])
    settings = OrderParameterSettings()
    equations = [amplitude_equations(ten, mean_field_law(ten.primitives, 10, k)) for k in gains]
    window = (ten.simulation.t_start, ten.simulation.t_end)
    predicted = [predict_order_parameter(e, initial_amplitudes(ten), window, settings).mean_r for e in equations]
    assert predicted[0] > 0.9 and all(np.diff(predicted) < 0.02)  # r falls with the gain
    chosen = gains[int(np.argmax(np.array(predicted) < 0.3))]
    assert chosen < 2 * 4 * 0.01 / math.pi - 0.05
    comparison = compare_order_parameter(ten, mean_field_law(ten.primitives, 10, float(chosen)), settings)
    assert comparison.simulated_mean_r < 0.3
    assert abs(comparison.difference) < 0.05


def test_amplitude_death_is_reported_and_the_full_network_dies_too():
    # c2 = 0.5 > α and k = −c2: every mode of the averaged system is damped.
    problem = network_problem(global_network(4, c2=0.5), velocities(4), t_end=300.0)
    comparison = compare_order_parameter(problem, mean_field_law(problem.primitives, 4, -0.5))
    assert comparison.predicted.status is PredictionStatus.AMPLITUDE_COLLAPSE
    assert math.isnan(comparison.predicted.mean_r)
    assert max(comparison.simulated_amplitudes) < 1e-3


def test_settings_validate():
    with pytest.raises(ValueError, match="transient_fraction"):
        OrderParameterSettings(transient_fraction=1.0)
    with pytest.raises(ValueError, match="window_samples"):
        replace(OrderParameterSettings(), window_samples=1)
