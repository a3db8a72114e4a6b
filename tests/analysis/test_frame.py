"""The rotating Cartesian frame against the polar averaged system it must agree with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.averaging import average
from analysis.frame import rotating_frame, wrap_phase
from crystalbox import ControlLaw, ExpressionError

from .conftest import law


def _chart_derivative(frame, polar_state: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """d(frame state)/d(polar state) by central differences of the conversion."""
    columns = [(frame.from_polar(polar_state + step * e) - frame.from_polar(polar_state - step * e)) / (2 * step)
               for e in np.eye(polar_state.size)]
    return np.column_stack(columns)


@pytest.mark.parametrize("formula, constants, preset", [
    ("-k*xdot0", {"k": 0.03}, "desync"),
    ("sin(xdot0)", {}, "sync"),
    ("cos(exp(xdot1 + cos(cos(xdot0))))", {}, "sync"),
])
@pytest.mark.parametrize("reference", [0, 1])
def test_frame_is_the_polar_system_in_other_coordinates(formula, constants, preset, reference, sync_problem,
                                                        desync_problem):
    problem = sync_problem if preset == "sync" else desync_problem
    candidate = law(problem, formula, **constants)
    polar = average(problem, candidate)
    frame = rotating_frame(problem, candidate, reference=reference)
    assert frame.system.method is polar.method
    rng = np.random.default_rng(7)
    for _ in range(4):
        state = np.array([rng.uniform(0.5, 2.5), rng.uniform(0.5, 2.5), rng.uniform(-3.0, 3.0)])
        z = frame.from_polar(state)
        np.testing.assert_allclose(frame.to_polar(z), state, atol=1e-13)
        # The chain rule carries the polar field into the frame's.
        expected = _chart_derivative(frame, state) @ polar.vector_field(state)
        np.testing.assert_allclose(frame.system.vector_field(z), expected, atol=1e-8)
        # θ̇_r = θ̇_0 + ψ̇_r.
        rotation = polar.frequency_shift(state) + (polar.vector_field(state)[2] if reference == 1 else 0.0)
        assert frame.system.frequency_shift(z) == pytest.approx(rotation, abs=1e-9)
        numerical = np.column_stack([
            (frame.system.vector_field(z + 1e-6 * e) - frame.system.vector_field(z - 1e-6 * e)) / 2e-6
            for e in np.eye(3)
        ])
        np.testing.assert_allclose(frame.system.jacobian(z), numerical, atol=1e-7)


def test_frame_is_regular_where_the_other_amplitude_vanishes(desync_problem):
    """Polar: NaN at R0 = 0. Frame of oscillator 1: finite, and the limit of nearby values."""
    candidate = law(desync_problem, "-k*xdot0", k=0.028)
    polar = average(desync_problem, candidate)
    frame = rotating_frame(desync_problem, candidate, reference=1)
    assert np.isnan(polar.vector_field(np.array([0.0, 1.9, 0.4]))).any()
    at_zero = frame.system.vector_field(np.array([1.9, 0.0, 0.0]))
    nearby = frame.system.vector_field(np.array([1.9, 1e-7, -1e-7]))
    assert np.all(np.isfinite(at_zero))
    np.testing.assert_allclose(at_zero, nearby, atol=1e-6)
    # At z0 = 0 oscillator 0 is driven by the coupling c·ẋ1 and by the law's share of it
    # (the actuator feeds u = −k ẋ0 = 0 there): ż0 = (c/2) R1 − i … , so Re ż0 = (c − 0)/2 · R1.
    c = desync_problem.network.c2
    assert at_zero[1] == pytest.approx(0.5 * c * 1.9, rel=1e-12)


def test_phases_are_wrapped_into_the_half_open_interval():
    assert wrap_phase(math.pi) == pytest.approx(math.pi)
    assert wrap_phase(-math.pi) == pytest.approx(math.pi)
    assert wrap_phase(-5.53) == pytest.approx(-5.53 + 2 * math.pi)
    np.testing.assert_allclose(wrap_phase(np.array([55.0, 0.75])), [55.0 - 18 * math.pi, 0.75])


def test_frame_refuses_a_bad_reference_or_a_clashing_constant(desync_problem):
    with pytest.raises(ValueError, match="reference"):
        rotating_frame(desync_problem, law(desync_problem, "-k*xdot0", k=0.03), reference=2)
    clashing = ControlLaw(("mul", "zre0", "xdot0"), (("zre0", 0.03),))
    with pytest.raises(ExpressionError, match="clash"):
        rotating_frame(desync_problem, clashing, reference=1)
