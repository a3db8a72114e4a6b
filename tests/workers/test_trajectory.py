"""FastEvaluator.trajectory: the kernel's dense-output samples of x and ẋ against scipy's integrators."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from crystalbox import IntegrationStatus, load_config, parse_infix, simulate
from crystalbox.frequency import amplitudes
from crystalbox.simulation import Integrator
from workers.fast import FastEvaluator, fast_trajectory

ROOT = Path(__file__).resolve().parents[2]
LAWS = ("-xdot0", "cos(xdot1)", "-1.56*xdot0 + cos(xdot1)", "0")


@pytest.fixture(scope="module")
def problem():
    """The sync preset over 20 periods at 1000 samples: milliseconds in the kernel, ~0.1 s in scipy."""
    problem = load_config(ROOT / "examples" / "sync.toml").problem
    period = 2 * math.pi / problem.network.omega[0]
    return dataclasses.replace(problem, simulation=dataclasses.replace(
        problem.simulation, t_end=20 * period, n_samples=1000))


@pytest.fixture(scope="module")
def evaluator(problem):
    return FastEvaluator(problem)


@pytest.mark.parametrize("text", LAWS)
def test_trajectory_equals_scipy_rk45_at_the_kernel_tolerances(problem, evaluator, text):
    # The kernel is Dormand–Prince 5(4) with scipy's RK45 step control, so scipy's RK45 at the
    # same tolerances takes the same steps: only rounding (FMA contraction) tells them apart.
    law = parse_infix(text, problem.primitives)
    trajectory = evaluator.trajectory(law)
    settings = dataclasses.replace(problem.simulation, integrator=Integrator.RK45, rtol=problem.kernel.rtol,
                                   atol=problem.kernel.atol)
    rk45 = simulate(problem.network, law, problem.primitives.sensors, settings)
    assert trajectory.status is rk45.status is IntegrationStatus.SUCCESS
    assert trajectory.steps == rk45.steps
    assert trajectory.states.shape == (problem.simulation.n_samples, 2 * problem.network.size)
    np.testing.assert_array_equal(trajectory.t, rk45.t)
    np.testing.assert_allclose(trajectory.states, rk45.states, rtol=0, atol=1e-11)
    assert trajectory.t_reached == problem.simulation.t_end


@pytest.mark.parametrize("text", LAWS[:2])
def test_trajectory_is_within_the_kernel_tolerance_of_the_tight_reference(problem, evaluator, text):
    # DOP853 at rtol 1e-9 is the oracle; the kernel runs at rtol 1e-6 / atol 1e-9 and its global
    # error over 20 periods of a limit cycle grows to ~2e-5 (measured), well below 1e-4 of an amplitude 2.
    law = parse_infix(text, problem.primitives)
    reference = simulate(problem.network, law, problem.primitives.sensors, problem.simulation)
    trajectory = evaluator.trajectory(law)
    error = np.max(np.abs(trajectory.states - reference.states))
    assert 1e-9 < error < 1e-4  # above zero: the two really are different integrators
    np.testing.assert_allclose(trajectory.xdot, reference.xdot, rtol=0, atol=1e-4)


def test_positions_are_the_samples_the_evaluation_measured(problem, evaluator):
    # Amplitudes are max − min, exact in floating point: equal bits mean the same x samples.
    law = parse_infix("-1.56*xdot0 + cos(xdot1)", problem.primitives)
    evaluation = evaluator.evaluate(law)
    trajectory = evaluator.trajectory(law)
    assert np.array_equal(amplitudes(trajectory.x, problem.measure.amplitude_window_fraction),
                          np.array(evaluation.amplitude))
    assert trajectory.steps == evaluation.steps and trajectory.rhs_calls == evaluation.rhs_calls


def test_a_failing_law_fails_as_in_the_reference(problem, evaluator):
    law = parse_infix("10*exp(exp(xdot0))", problem.primitives)
    trajectory = evaluator.trajectory(law)
    reference = simulate(problem.network, law, problem.primitives.sensors, dataclasses.replace(
        problem.simulation, integrator=Integrator.RK45, rtol=problem.kernel.rtol, atol=problem.kernel.atol))
    assert trajectory.status is reference.status is IntegrationStatus.STEP_COLLAPSE
    assert np.isnan(trajectory.states[-1]).all() and np.isfinite(trajectory.states[0]).all()
    reached = np.isfinite(trajectory.states).all(axis=1)
    assert trajectory.t_reached == trajectory.t[reached][-1] < problem.simulation.t_end


def test_fast_trajectory_is_the_injectable_function(problem):
    law = parse_infix("-xdot0", problem.primitives)
    trajectory = fast_trajectory(problem)(law)
    assert np.array_equal(trajectory.states, FastEvaluator(problem).trajectory(law).states)
    assert not trajectory.states.flags.writeable
