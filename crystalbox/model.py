"""The controlled network of van der Pol oscillators.

For oscillators ``i = 0 … N-1``::

    ẍ_i = −ω_i² x_i + α_i ẋ_i (1 − β_i x_i²) + c1 Σ_j κ_ij x_j + c2 Σ_j ε_ij ẋ_j + g_i u(s)

where ``u(s)`` is the control law evaluated on the sensor readings ``s`` and ``g`` is the
actuator gain vector (the paper's global actuator is ``g = (1, …, 1)``).

The state vector is laid out as ``(x_0, …, x_{N-1}, ẋ_0, …, ẋ_{N-1})``; sensors name its
components: ``x0 … x{N-1}`` for positions and ``xdot0 … xdot{N-1}`` for velocities.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

import numpy as np

_SENSOR_PATTERN = re.compile(r"^(x|xdot)(0|[1-9][0-9]*)$")


@dataclass(frozen=True, slots=True, kw_only=True)
class OscillatorNetwork:
    """Parameters and initial state of N coupled van der Pol oscillators.

    All sequences have length N (matrices N×N). The instance is immutable and hashable,
    so it can key caches and be content-hashed.
    """

    omega: tuple[float, ...]
    alpha: tuple[float, ...]
    beta: tuple[float, ...]
    c1: float
    c2: float
    kappa: tuple[tuple[float, ...], ...]
    epsilon: tuple[tuple[float, ...], ...]
    actuator: tuple[float, ...]
    x_initial: tuple[float, ...]
    xdot_initial: tuple[float, ...]

    @property
    def size(self) -> int:
        """Number of oscillators N."""
        return len(self.omega)

    def initial_state(self) -> np.ndarray:
        """The initial state ``(x(t0), ẋ(t0))`` as a fresh array of length 2N."""
        return np.array(self.x_initial + self.xdot_initial, dtype=float)

    def uncoupled(self) -> OscillatorNetwork:
        """The same oscillators with every coupling removed."""
        return replace(self, c1=0.0, c2=0.0)


@dataclass(frozen=True, slots=True)
class VectorFieldCoefficients:
    """The network's parameters as read-only arrays, prepared once per simulation.

    The acceleration is ``linear @ state + (α − αβ x²) ẋ + g u`` with
    ``linear = [−diag(ω²) + c1 κ | c2 ε]`` (N × 2N): one matrix product instead of three
    keeps a right-hand-side call at a few microseconds.
    """

    size: int
    linear: np.ndarray
    alpha: np.ndarray
    alpha_beta: np.ndarray
    actuator: np.ndarray


def vector_field_coefficients(network: OscillatorNetwork) -> VectorFieldCoefficients:
    """Arrays of the network's parameters for :func:`vector_field`."""
    omega = np.asarray(network.omega, dtype=float)
    alpha = np.asarray(network.alpha, dtype=float)
    linear = np.hstack(
        (
            -np.diag(omega**2) + network.c1 * np.asarray(network.kappa, dtype=float),
            network.c2 * np.asarray(network.epsilon, dtype=float),
        )
    )
    arrays = dict(
        linear=linear,
        alpha=alpha,
        alpha_beta=alpha * np.asarray(network.beta, dtype=float),
        actuator=np.asarray(network.actuator, dtype=float),
    )
    for value in arrays.values():
        value.setflags(write=False)
    return VectorFieldCoefficients(size=network.size, **arrays)


def vector_field(state: np.ndarray, actuation: float, coefficients: VectorFieldCoefficients) -> np.ndarray:
    """Time derivative of the state for a given value of the control ``u``.

    Parameters
    ----------
    state
        ``(x_0, …, x_{N-1}, ẋ_0, …, ẋ_{N-1})``.
    actuation
        The control law's value ``u(s)`` at this state.
    coefficients
        From :func:`vector_field_coefficients`.

    Returns
    -------
    numpy.ndarray
        ``(ẋ, ẍ)``, a new array of length 2N.
    """
    n = coefficients.size
    x = state[:n]
    v = state[n:]
    acceleration = (
        coefficients.linear @ state
        + (coefficients.alpha - coefficients.alpha_beta * x * x) * v
        + coefficients.actuator * actuation
    )
    return np.concatenate((v, acceleration))


def default_sensors(size: int) -> tuple[str, ...]:
    """The default sensors: the velocities ``xdot0 … xdot{N-1}``."""
    return tuple(f"xdot{i}" for i in range(size))


def is_sensor_name(name: str) -> bool:
    """Whether ``name`` has the form of a state component (``x3``, ``xdot0``)."""
    return _SENSOR_PATTERN.match(name) is not None


def sensor_index(name: str, size: int) -> int:
    """Index of the named state component in the state vector of an N-oscillator network.

    Raises
    ------
    ValueError
        If the name is not ``x<i>`` or ``xdot<i>`` with ``0 <= i < size``.
    """
    match = _SENSOR_PATTERN.match(name)
    if match is None:
        raise ValueError(f"sensor {name!r} is not a state component (x<i> or xdot<i>)")
    kind, index = match.group(1), int(match.group(2))
    if index >= size:
        raise ValueError(f"sensor {name!r} refers to oscillator {index}, but the network has {size}")
    return index if kind == "x" else size + index
