"""The controlled network of van der Pol oscillators.

For oscillators ``i = 0 … N-1``::

    ẍ_i = −ω_i² x_i + α_i ẋ_i (1 − β_i x_i²) + c1 Σ_j κ_ij x_j + c2 Σ_j ε_ij ẋ_j + g_i u(s)

where ``u(s)`` is the control law evaluated on the sensor readings ``s`` and ``g`` is the
actuator gain vector (the paper's global actuator is ``g = (1, …, 1)``).

The state vector is laid out as ``(x_0, …, x_{N-1}, ẋ_0, …, ẋ_{N-1})``. Sensors are
linear read-outs of it: ``x0 … x{N-1}`` and ``xdot0 … xdot{N-1}`` name single components;
``X`` and ``Xdot`` are the population's mean fields ``mean_i x_i`` and ``mean_i ẋ_i``, and
``X_c<k>``, ``Xdot_c<k>`` the means over cluster k (clusters are contiguous blocks of
oscillators, ``OscillatorNetwork.clusters`` gives their sizes). A mean-field sensor is
what a single electrode records from a large population.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

_SENSOR_PATTERN = re.compile(r"(x|xdot)(0|[1-9][0-9]*)")
_MEAN_FIELD_PATTERN = re.compile(r"(X|Xdot)(?:_c(0|[1-9][0-9]*))?")

# A field with this metadata is left out of the canonical wire form while it has its
# default value, so adding it kept the problem hash of every existing problem unchanged.
WIRE_OMIT_DEFAULT = {"wire_omit_default": True}

# The fields of OscillatorNetwork with one entry per oscillator, besides omega (which defines N).
_PER_OSCILLATOR = ("alpha", "beta", "actuator", "x_initial", "xdot_initial")


@dataclass(frozen=True, slots=True, kw_only=True)
class OscillatorNetwork:
    """Parameters and initial state of N coupled van der Pol oscillators.

    All sequences have length N (matrices N×N) and every number is finite; construction
    checks both, so that no array built from a network (the reference's vector field, the
    workers' kernel) can be shorter than N, whoever sent the network. The instance is
    immutable and hashable, so it can key caches and be content-hashed.

    Raises
    ------
    ValueError
        Naming the field whose length or value is wrong, and N.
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
    # Sizes of contiguous clusters of oscillators (empty: no clusters); they sum to N.
    clusters: tuple[int, ...] = field(default=(), metadata=WIRE_OMIT_DEFAULT)

    def __post_init__(self) -> None:
        size = len(self.omega)
        if size < 1:
            raise ValueError("OscillatorNetwork.omega must have one entry per oscillator, got none")
        for name in _PER_OSCILLATOR:
            length = len(getattr(self, name))
            if length != size:
                raise ValueError(f"OscillatorNetwork.{name} has {length} entries, but the network has "
                                 f"N = {size} oscillators (omega): one per oscillator is needed")
        for name in ("kappa", "epsilon"):
            matrix = getattr(self, name)
            rows = [len(row) for row in matrix]
            if len(rows) != size or any(length != size for length in rows):
                shape = f"{len(rows)} rows of {sorted(set(rows)) or [0]} entries"
                raise ValueError(f"OscillatorNetwork.{name} must be N × N = {size} × {size}, got {shape}"[:300])
        numbers = {name: getattr(self, name) for name in _PER_OSCILLATOR + ("omega",)}
        numbers.update(c1=(self.c1,), c2=(self.c2,), kappa=itertools.chain.from_iterable(self.kappa),
                       epsilon=itertools.chain.from_iterable(self.epsilon))
        for name, values in numbers.items():
            if not all(map(math.isfinite, values)):
                raise ValueError(f"OscillatorNetwork.{name} must be finite, got a NaN or an infinity")
        if self.clusters and (sum(self.clusters) != size or min(self.clusters) < 1):
            raise ValueError(
                f"OscillatorNetwork.clusters must be positive sizes summing to N = {size}, got {self.clusters}"[:300]
            )

    def cluster_members(self, cluster: int) -> range:
        """Indices of the oscillators of cluster ``cluster``.

        Raises
        ------
        ValueError
            If the network has no such cluster.
        """
        if not 0 <= cluster < len(self.clusters):
            raise ValueError(f"cluster {cluster} does not exist: the network has {len(self.clusters)} cluster(s)")
        start = sum(self.clusters[:cluster])
        return range(start, start + self.clusters[cluster])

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
    """Whether ``name`` has the form of a sensor: a state component (``x3``, ``xdot0``) or
    a mean field (``X``, ``Xdot``, ``X_c2``, ``Xdot_c0``)."""
    return _SENSOR_PATTERN.fullmatch(name) is not None or _MEAN_FIELD_PATTERN.fullmatch(name) is not None


def sensor_index(name: str, size: int) -> int:
    """Index of the named state component in the state vector of an N-oscillator network.

    Raises
    ------
    ValueError
        If the name is not ``x<i>`` or ``xdot<i>`` with ``0 <= i < size``.
    """
    match = _SENSOR_PATTERN.fullmatch(name)
    if match is None:
        raise ValueError(f"sensor {name!r} is not a state component (x<i> or xdot<i>)")
    kind, index = match.group(1), int(match.group(2))
    if index >= size:
        raise ValueError(f"sensor {name!r} refers to oscillator {index}, but the network has {size}")
    return index if kind == "x" else size + index


def sensor_weights(name: str, network: OscillatorNetwork) -> tuple[tuple[int, float], ...]:
    """The sensor as a linear read-out: ``(state index, weight)`` pairs, reading = Σ w y[i].

    Raises
    ------
    ValueError
        If the name is no sensor of this network (an oscillator or cluster it lacks).
    """
    size = network.size
    if _SENSOR_PATTERN.fullmatch(name):
        return ((sensor_index(name, size), 1.0),)
    match = _MEAN_FIELD_PATTERN.fullmatch(name)
    if match is None:
        raise ValueError(f"sensor {name!r} is not a state component (x<i>, xdot<i>) nor a mean field "
                         "(X, Xdot, X_c<k>, Xdot_c<k>)")
    offset = 0 if match.group(1) == "X" else size
    if match.group(2) is None:
        members: Sequence[int] = range(size)
    else:
        try:
            members = network.cluster_members(int(match.group(2)))
        except ValueError as error:
            raise ValueError(f"sensor {name!r}: {error}") from None
    weight = 1.0 / len(members)
    return tuple((offset + i, weight) for i in members)


@dataclass(frozen=True, slots=True)
class SensorReadout:
    """Where a law finds its sensors: state components directly, mean fields as readings.

    ``positions[name]`` indexes the extended vector ``(state, readings)``: below 2N a state
    component, from 2N on reading ``positions[name] - 2N``. The readings are a sparse
    (CSR) product ``W @ state``; ``pointers``, ``indices`` and ``weights`` are W's arrays.
    """

    state_size: int
    positions: dict[str, int]
    pointers: np.ndarray
    indices: np.ndarray
    weights: np.ndarray

    @property
    def reading_count(self) -> int:
        return len(self.pointers) - 1

    def readings(self, states: np.ndarray) -> np.ndarray:
        """Mean-field readings of states, shape ``(..., 2N) -> (..., R)``.

        One dense product with the (R × 2N) weight matrix: R is a handful of sensors, and
        a BLAS product over many samples beats gathering the columns of each reading.
        """
        matrix = np.zeros((self.reading_count, self.state_size))
        for r in range(self.reading_count):
            lo, hi = self.pointers[r], self.pointers[r + 1]
            matrix[r, self.indices[lo:hi]] = self.weights[lo:hi]
        # contiguous: numpy multiplies by a transposed view without BLAS, 100× slower
        return states @ np.ascontiguousarray(matrix.T)


def sensor_readout(sensors: Sequence[str], network: OscillatorNetwork) -> SensorReadout:
    """How to read the named sensors from the state of ``network``.

    Raises
    ------
    ValueError
        As :func:`sensor_weights`.
    """
    state_size = 2 * network.size
    positions: dict[str, int] = {}
    pointers = [0]
    indices: list[int] = []
    weights: list[float] = []
    for name in sensors:
        pairs = sensor_weights(name, network)
        if _SENSOR_PATTERN.fullmatch(name):
            positions[name] = pairs[0][0]
            continue
        positions[name] = state_size + len(pointers) - 1
        indices += [i for i, _ in pairs]
        weights += [w for _, w in pairs]
        pointers.append(len(indices))
    arrays = (np.array(pointers, dtype=np.int64), np.array(indices, dtype=np.int64), np.array(weights, dtype=float))
    for value in arrays:
        value.setflags(write=False)
    return SensorReadout(state_size, positions, *arrays)
