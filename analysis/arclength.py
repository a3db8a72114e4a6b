"""The continuation problem and the numerical kernels every engine here shares.

What is continued (:class:`ContinuationProblem`: the equilibria ``F(x, p) = 0`` of an
averaged system in one parameter, engine-independent) and the pieces of Keller's
pseudo-arclength method that the native engine (:mod:`analysis.continuation`), the
detection of special points (:mod:`analysis.bifurcation`), the two-parameter
continuation (:mod:`analysis.two_parameter`) and the start search of AUTO-07p
(:mod:`analysis.auto07p`) all use: :class:`PseudoArclength` (tangent and bordered
Newton), :class:`BranchPoint`, :func:`correct_start` and :func:`start_points`.

It imports no engine, so every engine can import it (the dependency graph of the
continuation modules is ``branches ← arclength ← bifurcation ← continuation ← engine``,
with :mod:`analysis.auto07p` on ``arclength`` and ``branches`` only).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import sympy

from crystalbox.expression import symbol

from .averaging import AveragedSystem, AveragingMethod
from .branches import EndReason
from .equilibria import EquilibriumSettings, start_states
from .numeric import Program, compile_expressions
from .parameters import ContinuationParameter, system_parameter

_TAU = sympy.Symbol("tau", real=True)  # the fast phase of numerically averaged systems


def check_arclength_steps(settings) -> None:
    """The step control every pseudo-arclength settings object shares, checked.

    ``settings`` has ``step``, ``min_step``, ``max_step``, ``max_steps``, ``growth`` and
    ``max_turn`` (:class:`ContinuationSettings`, :class:`analysis.cycles.CycleSettings`).

    Raises
    ------
    ValueError
        Naming the setting and what it must be.
    """
    if not 0 < settings.min_step <= settings.step <= settings.max_step:
        raise ValueError(
            f"need 0 < min_step <= step <= max_step, got {settings.min_step}, {settings.step}, {settings.max_step}: "
            "choose step between min_step and max_step"
        )
    if settings.max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {settings.max_steps}")
    if not settings.growth >= 1:
        raise ValueError(f"growth must be >= 1 (1 keeps the step fixed), got {settings.growth}")
    if not 0 < settings.max_turn < math.pi / 2:
        raise ValueError(f"max_turn must be in (0, pi/2) radians, got {settings.max_turn}")


@dataclass(frozen=True, slots=True, kw_only=True)
class ContinuationSettings:
    """Settings of the continuation; immutable and validated.

    Parameters
    ----------
    step, min_step, max_step
        Initial, smallest and largest arclength step (state and scaled parameter units;
        the parameter interval has width 1 in these units).
    max_steps
        Steps per direction of one branch.
    growth
        Factor on the step after an easy correction.
    max_turn
        Largest angle (radians) between successive tangents; a larger turn is treated
        as a failed step, which keeps the corrector from jumping to another branch.
    tolerance
        Newton stops when the max-norm of F (and of the arclength equation) is below this.
    max_iterations
        Newton iterations per correction.
    amplitude_floor
        A branch ends (``ZERO_AMPLITUDE``) when an amplitude falls below this.
    stability_tolerance
        Real parts above this count as unstable.
    detect, locate
        Detect special points; locate them (bisection + Newton on the augmented system).
    location_tolerance
        Target accuracy of located points in the parameter.
    start_values
        Number of parameter values (evenly spaced over the bounds) at which equilibria
        are searched for by multi-start Newton (:func:`continuation`).
    """

    step: float = 0.01
    min_step: float = 1e-7
    max_step: float = 0.02
    max_steps: int = 2000
    growth: float = 1.5
    max_turn: float = 0.5
    tolerance: float = 1e-11
    max_iterations: int = 10
    amplitude_floor: float = 1e-3
    stability_tolerance: float = 1e-9
    detect: bool = True
    locate: bool = True
    location_tolerance: float = 1e-8
    start_values: int = 9

    def __post_init__(self) -> None:
        check_arclength_steps(self)
        if not 0 < self.tolerance < 1e-4:
            raise ValueError(f"tolerance must be in (0, 1e-4), got {self.tolerance}")
        if self.max_iterations < 2:
            raise ValueError(f"max_iterations must be >= 2, got {self.max_iterations}")
        if not 0 < self.amplitude_floor < 0.1:
            raise ValueError(f"amplitude_floor must be in (0, 0.1), got {self.amplitude_floor}")
        if not self.stability_tolerance >= 0:
            raise ValueError(f"stability_tolerance must be >= 0, got {self.stability_tolerance}")
        if not 0 < self.location_tolerance < 1e-3:
            raise ValueError(f"location_tolerance must be in (0, 1e-3), got {self.location_tolerance}")
        if self.start_values < 1:
            raise ValueError(f"start_values must be >= 1, got {self.start_values}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ContinuationProblem:
    """Equilibria ``F(x, p) = 0`` of an averaged system in one parameter.

    Attributes
    ----------
    system
        The averaged system.
    parameter
        The continuation parameter (an affine direction in the system's parameters).
    bounds
        ``(low, high)``; branches stop there.
    fixed
        Values of other system parameters, overriding the system's defaults.
    """

    system: AveragedSystem
    parameter: ContinuationParameter
    bounds: tuple[float, float]
    fixed: Mapping[str, float] = field(default_factory=dict)
    _derivative: Program = field(init=False, repr=False)

    def __post_init__(self) -> None:
        low, high = (float(b) for b in self.bounds)
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"bounds must be finite with low < high, got {self.bounds}")
        object.__setattr__(self, "bounds", (low, high))
        known = set(self.system.parameter_names)
        unknown = sorted((set(self.parameter.symbols) | set(self.fixed)) - known)
        if unknown:
            raise ValueError(f"the system has no parameter(s) {', '.join(unknown)}; it has {', '.join(known)}")
        object.__setattr__(self, "fixed", MappingProxyType(dict(self.fixed)))
        # dF/dp = sum over moved system parameters of direction * dF/d(symbol), exact.
        direction = [(symbol(name), coefficient) for name, coefficient in self.parameter.direction]
        derivative = [
            sympy.Add(*(c * sympy.diff(rhs, s) for s, c in direction)) for rhs in self.system.right_hand_sides
        ]
        object.__setattr__(self, "_derivative", compile_expressions(derivative))

    @classmethod
    def of(
        cls, system: AveragedSystem, name: str, bounds: tuple[float, float], fixed: Mapping[str, float] | None = None
    ) -> ContinuationProblem:
        """A problem in a raw system parameter (``"k"``, ``"c2"``, ...)."""
        return cls(system=system, parameter=system_parameter(system, name), bounds=bounds, fixed=fixed or {})

    @property
    def name(self) -> str:
        return self.parameter.name

    @property
    def scale(self) -> float:
        """Width of the parameter interval: the parameter unit of the arclength."""
        return self.bounds[1] - self.bounds[0]

    @property
    def size(self) -> int:
        return self.system.size

    @property
    def dimension(self) -> int:
        return self.system.dimension

    def values(self, value: float) -> dict[str, float]:
        """System parameter overrides at parameter ``value``."""
        return {**self.fixed, **self.parameter.overrides(value)}

    def field(self, state: np.ndarray, value: float) -> np.ndarray:
        """F(x, p)."""
        return self.system.vector_field(state, self.values(value))

    def jacobian(self, state: np.ndarray, value: float) -> np.ndarray:
        """F_x(x, p), analytic."""
        return self.system.jacobian(state, self.values(value))

    def derivative(self, state: np.ndarray, value: float) -> np.ndarray:
        """F_p(x, p), analytic (sympy derivative along the parameter's direction)."""
        return self.derivative_with(state, self.values(value))

    def derivative_with(self, state: np.ndarray, overrides: Mapping[str, float]) -> np.ndarray:
        """F_p at ``state`` with the system's parameters overridden by ``overrides`` (all of them)."""
        system = self.system
        env = {symbol(n): v for n, v in (system.parameters | dict(overrides)).items()}
        env.update({symbol(n): float(v) for n, v in zip(system.state_names, np.asarray(state, dtype=float))})
        numerical = system.method is AveragingMethod.NUMERICAL
        if numerical:
            env[_TAU] = 2.0 * np.pi * np.arange(system.quadrature_nodes) / system.quadrature_nodes
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            raw = self._derivative.run(env)
            if numerical:
                m = system.quadrature_nodes
                raw = [np.broadcast_to(r, (m,)).mean() for r in raw]
        out = np.array([float(r) for r in raw])
        out[~np.isfinite(out)] = np.nan
        return out

    def eigenvalues(self, state: np.ndarray, value: float) -> np.ndarray:
        """Eigenvalues of F_x, sorted by decreasing real part (then decreasing imaginary part)."""
        return sorted_eigenvalues(np.linalg.eigvals(self.jacobian(state, value)))

    # Scaled unknowns z = (x, p / scale) for the arclength machinery.

    def pack(self, state: np.ndarray, value: float) -> np.ndarray:
        return np.append(np.asarray(state, dtype=float), value / self.scale)

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, float]:
        return z[:-1], float(z[-1] * self.scale)

    def residual(self, z: np.ndarray) -> np.ndarray:
        state, value = self.unpack(z)
        return self.field(state, value)

    def full_jacobian(self, z: np.ndarray) -> np.ndarray:
        """``[F_x  scale·F_p]``, shape (d, d + 1)."""
        state, value = self.unpack(z)
        return np.column_stack((self.jacobian(state, value), self.scale * self.derivative(state, value)))

    def admissible(self, z: np.ndarray) -> bool:
        """Finite, with every amplitude positive (the polar chart)."""
        return bool(np.all(np.isfinite(z)) and np.all(z[: self.size] > 0))


def sorted_eigenvalues(eigenvalues: np.ndarray) -> np.ndarray:
    """By decreasing real part, then decreasing imaginary part."""
    eigenvalues = np.asarray(eigenvalues, dtype=complex)
    order = np.lexsort((-np.round(eigenvalues.imag, 14), -np.round(eigenvalues.real, 14)))
    return eigenvalues[order]


@dataclass(frozen=True, slots=True, kw_only=True)
class Correction:
    """Result of a bordered Newton solve."""

    z: np.ndarray
    iterations: int
    converged: bool
    residual: float


@dataclass(frozen=True, slots=True)
class PseudoArclength:
    """Keller's pseudo-arclength continuation: tangent predictor, bordered Newton corrector.

    The algorithm object holds the two numerical kernels that every continuation here
    shares (equilibria in one parameter, fold and Hopf curves in two): the tangent of
    ``G(z) = 0`` for ``G: R^{m+1} → R^m`` and Newton's method on ``G`` bordered by one
    linear equation ``row · z = target``.
    """

    def tangent(self, jacobian: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
        """Unit null vector of an (m, m+1) Jacobian, oriented along ``previous``.

        Without ``previous`` the null vector from the SVD (sign arbitrary).
        """
        if previous is None:
            t = np.linalg.svd(jacobian)[2][-1]
        else:
            bordered = np.vstack((jacobian, previous))
            rhs = np.zeros(bordered.shape[0])
            rhs[-1] = 1.0
            try:
                t = np.linalg.solve(bordered, rhs)
            except np.linalg.LinAlgError:
                t = np.linalg.svd(jacobian)[2][-1]
            if previous @ t < 0:
                t = -t
        return t / np.linalg.norm(t)

    def solve(
        self,
        residual: Callable[[np.ndarray], np.ndarray],
        jacobian: Callable[[np.ndarray], np.ndarray],
        start: np.ndarray,
        row: np.ndarray,
        target: float,
        *,
        tolerance: float,
        max_iterations: int,
        admissible: Callable[[np.ndarray], bool],
        max_change: float = math.inf,
    ) -> Correction:
        """Newton on ``G(z) = 0, row · z = target`` from ``start``.

        Fails (``converged=False``) on a non-finite or inadmissible iterate, a singular
        bordered matrix, a total change above ``max_change`` (a jump to another branch) or
        no convergence within ``max_iterations``.
        """
        z = np.array(start, dtype=float)
        norm = math.inf
        for iteration in range(max_iterations + 1):
            g = residual(z)
            r = np.append(g, row @ z - target)
            if not np.all(np.isfinite(r)):
                return Correction(z=z, iterations=iteration, converged=False, residual=math.inf)
            norm = float(np.max(np.abs(r)))
            if norm < tolerance:
                return Correction(z=z, iterations=iteration, converged=True, residual=norm)
            if iteration == max_iterations:
                break
            matrix = np.vstack((jacobian(z), row))
            if not np.all(np.isfinite(matrix)):
                break
            try:
                dz = np.linalg.solve(matrix, -r)
            except np.linalg.LinAlgError:
                break
            z = z + dz
            if not admissible(z) or np.linalg.norm(z - start) > max_change:
                break
        return Correction(z=z, iterations=max_iterations, converged=False, residual=norm)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class BranchPoint:
    """One point of a branch as the continuation produces it.

    Attributes
    ----------
    value, state
        Parameter and state (phases continuous along the branch).
    tangent
        Unit tangent in scaled unknowns ``(x, p/scale)``, along the direction of travel.
    eigenvalues, unstable_count, stable
        Linear stability (eigenvalues of F_x by decreasing real part).
    iterations, step
        Newton iterations and arclength step that produced it.
    end
        Set on the last point of a direction: why it stopped.
    branch
        Index of the branch being computed (set by :func:`continuation`).
    """

    value: float
    state: np.ndarray
    tangent: np.ndarray
    eigenvalues: np.ndarray
    unstable_count: int
    stable: bool
    iterations: int
    step: float
    end: EndReason | None = None
    branch: int = 0


def correct_start(problem: ContinuationProblem, state: np.ndarray, value: float,
                  settings: ContinuationSettings) -> np.ndarray | None:
    """Newton at fixed parameter from ``state``; the converged state or None."""
    algorithm = PseudoArclength()
    z0 = problem.pack(state, value)
    row = np.zeros(z0.size)
    row[-1] = 1.0
    result = algorithm.solve(
        problem.residual, problem.full_jacobian, z0, row, z0[-1], tolerance=settings.tolerance,
        max_iterations=4 * settings.max_iterations, admissible=problem.admissible,
    )
    return problem.unpack(result.z)[0] if result.converged else None


def start_points(problem: ContinuationProblem, settings: ContinuationSettings) -> list[tuple[float, np.ndarray]]:
    """Equilibria by multi-start Newton at ``settings.start_values`` parameter values.

    Reuses the starts and the damped Newton of :mod:`analysis.equilibria`; only states
    with every amplitude above the floor are kept (the trivial state is not a branch in
    polar coordinates).
    """
    low, high = problem.bounds
    count = settings.start_values
    values = [0.5 * (low + high)] if count == 1 else list(np.linspace(low, high, count))
    system = problem.system
    beta = np.array([system.parameters.get(f"beta{j}", 1.0) for j in range(problem.size)])
    base = 2.0 / np.sqrt(np.abs(beta))
    # The starts of find_equilibria; plain Newton (the bordered solve at fixed parameter)
    # instead of its damped line search: cheap failures, and a start that misses a branch
    # at one value usually hits it at a neighbouring value.
    starts = start_states(system, base, EquilibriumSettings(amplitude_scales=(0.5, 1.0), phase_starts=6))
    algorithm = PseudoArclength()
    found: list[tuple[float, np.ndarray]] = []
    row = np.zeros(problem.dimension + 1)
    row[-1] = 1.0
    for value in values:
        here: list[np.ndarray] = []
        for start in starts:
            result = algorithm.solve(
                problem.residual, problem.full_jacobian, problem.pack(start, value), row, value / problem.scale,
                tolerance=settings.tolerance, max_iterations=20, admissible=problem.admissible,
            )
            if not result.converged:
                continue
            state = problem.unpack(result.z)[0]
            if np.any(state[: problem.size] < settings.amplitude_floor):
                continue
            if not any(same_state(problem, state, other) for other in here):
                here.append(state)
        found.extend((value, s) for s in here)
    return found


def same_state(problem: ContinuationProblem, a: np.ndarray, b: np.ndarray, tolerance: float = 1e-6) -> bool:
    n = problem.size
    if np.max(np.abs(a[:n] - b[:n])) > tolerance * (1 + np.max(np.abs(a[:n]))):
        return False
    phases = a[n:] - b[n:]
    return bool(np.all(np.abs(np.remainder(phases + math.pi, 2 * math.pi) - math.pi) < tolerance))
