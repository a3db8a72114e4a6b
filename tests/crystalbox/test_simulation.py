"""The reference simulation against analytic limits, a second integrator and bad laws."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from crystalbox import (
    FrequencyMeasure,
    IntegrationStatus,
    MeasureSettings,
    OscillatorNetwork,
    Primitives,
    Problem,
    SimulationSettings,
    evaluate,
    observed_frequencies,
    parse_infix,
    simulate,
)


def _single(omega: float, alpha: float, beta: float, periods: int = 150) -> Problem:
    t_end = periods * 2 * math.pi / omega
    return Problem(
        name="single",
        network=OscillatorNetwork(
            omega=(omega,), alpha=(alpha,), beta=(beta,), c1=0.0, c2=0.0, kappa=((0.0,),), epsilon=((0.0,),),
            actuator=(1.0,), x_initial=(0.1,), xdot_initial=(0.0,),
        ),
        primitives=Primitives(sensors=("xdot0",)),
        simulation=SimulationSettings(t_end=t_end, n_samples=20 * periods),
        measure=MeasureSettings(kind=FrequencyMeasure.ROBUST),
    )


@pytest.mark.parametrize(("omega", "alpha", "beta"), [(1.0, 0.1, 4.0), (math.log(4), 0.1, 1.0), (2.0, 0.05, 0.25)])
def test_uncoupled_oscillator_settles_on_the_analytic_limit_cycle(omega, alpha, beta):
    problem = _single(omega, alpha, beta)
    result = evaluate(problem, parse_infix("0", problem.primitives), flag_quenching=False)
    assert result.penalty is None
    # first-order averaging: R = 2/√β, frequency ω (corrections are O(α²/ω²))
    assert result.amplitude[0] == pytest.approx(2 / math.sqrt(beta), rel=0.01)
    assert result.omega[0] == pytest.approx(omega, rel=0.01)


def _short_sync(sync_config, periods: int = 200) -> Problem:
    problem = sync_config.problem
    omega0 = problem.network.omega[0]
    return replace(
        problem,
        simulation=replace(problem.simulation, t_end=periods * 2 * math.pi / omega0, n_samples=20 * periods),
    )


def _rk4_three_laws(problem: Problem, substeps: int) -> np.ndarray:
    """Classical RK4 at a fixed step, written out for -xdot0, cos(xdot1), sin(exp(xdot0)).

    Shares nothing with the reference but the parameters: its own right-hand side (the
    paper's equations), its own stepping, landing exactly on the sample times.
    """
    net = problem.network
    w0, w1 = net.omega
    alpha, beta, c = net.alpha[0], net.beta[0], net.c2
    t = problem.simulation.sample_times()
    dt = (t[1] - t[0]) / substeps

    def derivative(state):
        x0, x1, v0, v1 = state
        u = np.array([-v0[0], math.cos(v1[1]), math.sin(math.exp(v0[2]))])
        a0 = -w0 * w0 * x0 + alpha * v0 * (1 - beta * x0 * x0) + c * (v1 - v0) + u
        a1 = -w1 * w1 * x1 + alpha * v1 * (1 - beta * x1 * x1) + c * (v0 - v1) + u
        return np.array([v0, v1, a0, a1])

    state = np.array([[1.0] * 3, [1.0] * 3, [0.0] * 3, [0.0] * 3])  # rows x0, x1, v0, v1; a column per law
    samples = np.empty((len(t), 4, 3))
    samples[0] = state
    for i in range(1, len(t)):
        for _ in range(substeps):
            k1 = derivative(state)
            k2 = derivative(state + 0.5 * dt * k1)
            k3 = derivative(state + 0.5 * dt * k2)
            k4 = derivative(state + dt * k3)
            state = state + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        samples[i] = state
    return samples


@pytest.mark.slow
def test_reference_agrees_with_an_independent_rk4(sync_config):
    problem = _short_sync(sync_config)
    laws = ["-xdot0", "cos(xdot1)", "sin(exp(xdot0))"]
    samples = _rk4_three_laws(problem, substeps=16)
    t = problem.simulation.sample_times()
    for column, formula in enumerate(laws):
        law = parse_infix(formula, problem.primitives)
        reference = simulate(problem.network, law, problem.primitives.sensors, problem.simulation)
        assert reference.status is IntegrationStatus.SUCCESS
        rk4_states = samples[:, :, column]
        np.testing.assert_allclose(reference.states, rk4_states, atol=2e-5, err_msg=formula)  # seen: 4e-6
        gamma_rk4 = abs(np.subtract(*observed_frequencies(t, rk4_states[:, :2], problem.measure)))
        gamma_reference = evaluate(problem, law, flag_quenching=False).costs[0]
        assert abs(gamma_reference - gamma_rk4) <= 1e-6, formula


@pytest.mark.parametrize(
    "formula",
    ["exp(exp(exp(xdot0)))", "xdot0*xdot0", "exp(exp(xdot0*xdot0))", "-exp(exp(exp(k)))*xdot0", "-1000*xdot0"],
)
def test_blow_up_and_stiff_laws_get_a_penalty_quickly(sync_config, formula):
    problem = sync_config.problem
    law = parse_infix(formula, problem.primitives)
    started = time.perf_counter()
    result = evaluate(problem, law, flag_quenching=False)
    elapsed = time.perf_counter() - started
    assert result.penalty in {"non_finite", "state_bound", "max_steps", "step_collapse"}
    assert result.costs == (problem.objectives.penalty, float(law.length))
    assert all(math.isnan(w) for w in result.omega)
    assert elapsed < 10.0  # a hang guard, not a speed goal: these take milliseconds


def test_failures_are_reported_by_status_with_the_samples_so_far(sync_config):
    problem = _short_sync(sync_config, periods=50)
    law = parse_infix("xdot0", problem.primitives)  # anti-damping: amplitude grows to about 6.6
    bounded = replace(problem.simulation, max_abs_state=5.0)
    trajectory = simulate(problem.network, law, problem.primitives.sensors, bounded)
    assert trajectory.status is IntegrationStatus.STATE_BOUND
    assert trajectory.status.code == "state_bound" and "max_abs_state" in trajectory.status.message
    reached = trajectory.t <= trajectory.t_reached
    assert np.all(np.isfinite(trajectory.states[reached])) and np.all(np.isnan(trajectory.states[~reached]))
    assert np.max(np.abs(trajectory.states[reached])) <= 5.0 + 1.0

    few_steps = replace(problem.simulation, max_steps=50)
    assert simulate(problem.network, law, problem.primitives.sensors, few_steps).status is IntegrationStatus.MAX_STEPS
    tiny = replace(problem.simulation, min_step=1.0)
    assert simulate(problem.network, law, problem.primitives.sensors, tiny).status is IntegrationStatus.STEP_COLLAPSE
