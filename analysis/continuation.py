"""Pseudo-arclength continuation of the equilibria of an averaged system in one parameter.

Method (Keller's pseudo-arclength continuation; Keller, *Lectures on Numerical Methods
in Bifurcation Problems*, Tata 1987; Kuznetsov, *Elements of Applied Bifurcation
Theory*, 3rd ed., §10.2; Allgower & Georg, *Numerical Continuation Methods*, 1990):

* Unknowns ``z = (x, p/s)``: the state and the parameter scaled by the width ``s`` of the
  parameter interval, so that one arclength unit is comparable in state and parameter.
* Tangent ``t``: the unit null vector of ``G_z = [F_x  s·F_p]``, oriented along the
  direction of travel (bordered solve ``[G_z; t_prev] t = e``).
* Predictor ``z + Δs·t``; corrector: Newton on the bordered system
  ``F(z) = 0, t·(z − z_prev) = Δs`` (quadratically convergent, regular at folds).
* Step control: Δs grows by ``growth`` after an easy step (≤ 3 Newton iterations), is
  halved after a failed correction or a tangent turn above ``max_turn``; below ``min_step``
  the branch ends with ``CORRECTOR_FAILED``.
* Ends: a parameter bound (the end point is put exactly on the bound), a return to the
  start modulo 2π in the phases (``CLOSED``), an amplitude below ``amplitude_floor``
  (``ZERO_AMPLITUDE``: polar coordinates are singular at R = 0; the exact end value is
  extrapolated in :mod:`analysis.bifurcation`), or ``max_steps``.

F_x is the analytic Jacobian of :class:`~analysis.averaging.AveragedSystem`; F_p is
analytic too: the sympy derivatives of the right-hand sides along the parameter's
direction (:class:`~analysis.parameters.ContinuationParameter`), compiled once.

Phases are never wrapped inside a branch, so ψ is continuous along it.

Entry points: :func:`iterate_branch` (a generator of :class:`BranchPoint`, for
streaming), :func:`trace_branch` (both directions from a start), :func:`continuation`
(automatic starts, every branch, special points) and :func:`continue_law` (the pure
function behind ``crystalbox analyze --continue``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np
import sympy

from crystalbox import ControlLaw, Problem
from crystalbox.expression import symbol

from . import bifurcation
from .averaging import AveragedSystem, AveragingMethod
from .branches import Branch, ContinuationResult, EndReason, PointKind
from .equilibria import EquilibriumSettings, start_states
from .numeric import Program, compile_expressions
from .parameters import ContinuationParameter, continuation_parameter, system_parameter

logger = logging.getLogger(__name__)

_TAU = sympy.Symbol("tau", real=True)  # the fast phase of numerically averaged systems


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
        if not 0 < self.min_step <= self.step <= self.max_step:
            raise ValueError(
                f"need 0 < min_step <= step <= max_step, got {self.min_step}, {self.step}, {self.max_step}: "
                "choose step between min_step and max_step"
            )
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not self.growth >= 1:
            raise ValueError(f"growth must be >= 1 (1 keeps the step fixed), got {self.growth}")
        if not 0 < self.max_turn < math.pi / 2:
            raise ValueError(f"max_turn must be in (0, pi/2) radians, got {self.max_turn}")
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


def _point(problem: ContinuationProblem, z: np.ndarray, tangent: np.ndarray, settings: ContinuationSettings,
           iterations: int, step: float, end: EndReason | None, branch: int) -> BranchPoint:
    state, value = problem.unpack(z)
    eigenvalues = problem.eigenvalues(state, value)
    unstable = int(np.sum(eigenvalues.real > settings.stability_tolerance))
    return BranchPoint(
        value=value, state=state.copy(), tangent=tangent.copy(), eigenvalues=eigenvalues, unstable_count=unstable,
        stable=bool(np.all(eigenvalues.real < -settings.stability_tolerance)), iterations=iterations, step=step,
        end=end, branch=branch,
    )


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


def _phase_shift(problem: ContinuationProblem, z: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``reference`` with its phases shifted by multiples of 2π to lie nearest ``z``."""
    out = reference.copy()
    n = problem.size
    phases = slice(n, problem.dimension)
    out[phases] += 2 * math.pi * np.round((z[phases] - reference[phases]) / (2 * math.pi))
    return out


def iterate_branch(
    problem: ContinuationProblem,
    state: np.ndarray,
    value: float,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    direction: int = 1,
    algorithm: PseudoArclength = PseudoArclength(),
    branch: int = 0,
    detect_closure: bool = True,
) -> Iterator[BranchPoint]:
    """Continue a branch from an equilibrium in one direction, yielding every point.

    Parameters
    ----------
    problem
        The continuation problem.
    state, value
        A (converged) equilibrium and its parameter value.
    settings
        Steps, tolerances, ends.
    direction
        +1 starts towards increasing parameter, −1 towards decreasing (at a fold, where
        the tangent has no parameter component, +1 follows the SVD null vector's sign).
    algorithm
        Predictor and corrector.
    branch
        Stored in each :class:`BranchPoint`.
    detect_closure
        Stop with ``CLOSED`` when the branch returns to the start modulo 2π.

    Yields
    ------
    BranchPoint
        The start first; the last point has ``end`` set.
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction}")
    z = problem.pack(state, value)
    t = algorithm.tangent(problem.full_jacobian(z), None)
    if t[-1] * direction < 0 or (t[-1] == 0 and direction < 0):
        t = -t
    start = z.copy()
    low, high = problem.bounds[0] / problem.scale, problem.bounds[1] / problem.scale
    ds = settings.step
    cos_turn = math.cos(settings.max_turn)
    travelled = 0.0
    if not low - 1e-15 <= z[-1] <= high + 1e-15:
        yield _point(problem, z, t, settings, 0, 0.0, EndReason.PARAMETER_BOUND, branch)
        return
    yield _point(problem, z, t, settings, 0, 0.0, None, branch)
    for _ in range(settings.max_steps):
        while True:
            result = algorithm.solve(
                problem.residual, problem.full_jacobian, z + ds * t, t, t @ z + ds,
                tolerance=settings.tolerance, max_iterations=settings.max_iterations,
                admissible=problem.admissible, max_change=3.0 * ds,
            )
            if result.converged:
                t_new = algorithm.tangent(problem.full_jacobian(result.z), t)
                if t_new @ t >= cos_turn or ds <= 2 * settings.min_step:
                    break
            ds *= 0.5
            if ds < settings.min_step:
                yield _point(problem, z, t, settings, 0, ds, EndReason.CORRECTOR_FAILED, branch)
                return
        z_new = result.z
        # A parameter bound: put the end point exactly on it.
        if not low <= z_new[-1] <= high:
            bound = high if z_new[-1] > high else low
            fraction = (bound - z[-1]) / (z_new[-1] - z[-1])
            row = np.zeros(z.size)
            row[-1] = 1.0
            at_bound = algorithm.solve(
                problem.residual, problem.full_jacobian, z + fraction * (z_new - z), row, bound,
                tolerance=settings.tolerance, max_iterations=settings.max_iterations, admissible=problem.admissible,
            )
            if at_bound.converged:
                tangent = algorithm.tangent(problem.full_jacobian(at_bound.z), t)
                yield _point(problem, at_bound.z, tangent, settings, at_bound.iterations, ds,
                             EndReason.PARAMETER_BOUND, branch)
            else:
                yield _point(problem, z, t, settings, 0, ds, EndReason.PARAMETER_BOUND, branch)
            return
        if np.min(z_new[: problem.size]) < settings.amplitude_floor:
            yield _point(problem, z_new, t_new, settings, result.iterations, ds, EndReason.ZERO_AMPLITUDE, branch)
            return
        travelled += ds
        if detect_closure and travelled > 4 * settings.max_step:
            closed = _closes(problem, algorithm, z, t, z_new, start, settings)
            if closed is not None:
                yield _point(problem, closed, algorithm.tangent(problem.full_jacobian(closed), t), settings,
                             0, ds, EndReason.CLOSED, branch)
                return
        yield _point(problem, z_new, t_new, settings, result.iterations, ds, None, branch)
        z, t = z_new, t_new
        if result.iterations <= 3:
            ds = min(ds * settings.growth, settings.max_step)
    yield _point(problem, z, t, settings, 0, ds, EndReason.MAX_STEPS, branch)


def _closes(problem: ContinuationProblem, algorithm: PseudoArclength, z: np.ndarray, t: np.ndarray,
            z_new: np.ndarray, start: np.ndarray, settings: ContinuationSettings) -> np.ndarray | None:
    """The start (phases shifted by 2πm) if it lies on the step z → z_new, else None."""
    target = _phase_shift(problem, z_new, start)
    segment = z_new - z
    length2 = float(segment @ segment)
    if length2 == 0:
        return None
    fraction = float((target - z) @ segment) / length2
    if not 0 <= fraction <= 1:
        return None
    distance = np.linalg.norm(z + fraction * segment - target)
    if distance > 0.25 * math.sqrt(length2) + 1e-9:
        return None
    # Confirm: the corrector from z towards the start lands on it.
    sigma = float(t @ (target - z))
    check = algorithm.solve(
        problem.residual, problem.full_jacobian, z + sigma * t, t, t @ z + sigma,
        tolerance=settings.tolerance, max_iterations=settings.max_iterations, admissible=problem.admissible,
    )
    if check.converged and np.linalg.norm(check.z - target) < 1e-6:
        return target
    return None


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Trace:
    """The raw points of one branch, both directions joined, in branch order."""

    points: tuple[BranchPoint, ...]
    ends: tuple[EndReason, EndReason]


def trace_branch(
    problem: ContinuationProblem,
    state: np.ndarray,
    value: float,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    algorithm: PseudoArclength = PseudoArclength(),
    branch: int = 0,
    on_point: Callable[[BranchPoint], None] | None = None,
) -> Trace:
    """Continue from an equilibrium in both directions and join the two halves.

    The backward half is reversed and its tangents flipped, so tangents point along the
    branch order everywhere. A branch that closes is not continued backwards.
    """
    forward = []
    for point in iterate_branch(problem, state, value, settings, direction=1, algorithm=algorithm, branch=branch):
        forward.append(point)
        if on_point:
            on_point(point)
    trace = trace_branch_from(problem, state, value, settings, algorithm, branch, forward)
    if on_point:
        for point in trace.points:
            if not any(point is p for p in forward):
                on_point(point)
    return trace


def _deduplicate(points: list[BranchPoint]) -> list[BranchPoint]:
    # A start on a bound gives the same point twice (start, then its bound end point).
    out = [points[0]]
    for p in points[1:]:
        q = out[-1]
        if abs(p.value - q.value) < 1e-14 and np.max(np.abs(p.state - q.state)) < 1e-12:
            if p.end is not None:
                out[-1] = p
            continue
        out.append(p)
    return out


def make_branch(
    problem: ContinuationProblem,
    trace: Trace,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    algorithm: PseudoArclength = PseudoArclength(),
    index: int = 0,
) -> Branch:
    """A :class:`Branch` from a trace, with its special points detected and located."""
    points = trace.points
    specials = ()
    if settings.detect:
        specials = bifurcation.special_points(problem, algorithm, points, trace.ends, settings, index)
    return Branch(
        parameter=problem.name,
        values=np.array([p.value for p in points]),
        states=np.array([p.state for p in points]),
        eigenvalues=np.array([p.eigenvalues for p in points]),
        stable=np.array([p.stable for p in points], dtype=bool),
        unstable_count=np.array([p.unstable_count for p in points], dtype=int),
        special_points=specials,
        ends=trace.ends,
    )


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
            if not any(_same_state(problem, state, other) for other in here):
                here.append(state)
        found.extend((value, s) for s in here)
    return found


def _same_state(problem: ContinuationProblem, a: np.ndarray, b: np.ndarray, tolerance: float = 1e-6) -> bool:
    n = problem.size
    if np.max(np.abs(a[:n] - b[:n])) > tolerance * (1 + np.max(np.abs(a[:n]))):
        return False
    phases = a[n:] - b[n:]
    return bool(np.all(np.abs(np.remainder(phases + math.pi, 2 * math.pi) - math.pi) < tolerance))


def on_branch(problem: ContinuationProblem, values: np.ndarray, states: np.ndarray, value: float, state: np.ndarray,
              settings: ContinuationSettings) -> bool:
    """Whether the equilibrium (value, state) lies on a branch given by its values and states.

    Every branch segment whose parameter range contains ``value`` is corrected at that
    value (Newton from the linear interpolation) and the result compared with ``state``,
    phases modulo 2π.
    """
    n = problem.size
    for i in range(len(values) - 1):
        a, b = float(values[i]), float(values[i + 1])
        lo, hi = sorted((a, b))
        if not lo - 1e-12 <= value <= hi + 1e-12:
            continue
        if min(np.max(np.abs(states[i][:n] - state[:n])), np.max(np.abs(states[i + 1][:n] - state[:n]))) > 0.5:
            continue
        fraction = 0.0 if hi == lo else (value - a) / (b - a)
        guess = states[i] + fraction * (states[i + 1] - states[i])
        corrected = correct_start(problem, guess, value, settings)
        if corrected is not None and _same_state(problem, corrected, state):
            return True
    return any(abs(v - value) < 1e-12 and _same_state(problem, s, state) for v, s in zip(values, states))


def iterate_continuation(
    problem: ContinuationProblem,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    algorithm: PseudoArclength = PseudoArclength(),
    starts: Sequence[tuple[float, np.ndarray]] | None = None,
) -> Generator[BranchPoint, None, ContinuationResult]:
    """Find starts, trace every branch, detect special points; yield points as they come.

    A generator: it yields every :class:`BranchPoint` (with its branch index) while it
    works and *returns* the :class:`ContinuationResult` (``result = yield from ...`` or
    :func:`continuation`).

    Parameters
    ----------
    problem
        The continuation problem.
    settings
        Steps, tolerances, detection, number of start values.
    algorithm
        Predictor and corrector.
    starts
        ``(value, state)`` equilibria to start from; by default :func:`start_points`
        (multi-start Newton at ``settings.start_values`` parameter values). A start
        already on a traced branch is skipped, so isolas are found and no branch twice.
    """
    if starts is None:
        starts = start_points(problem, settings)
    traces: list[Trace] = []
    traced: list[tuple[np.ndarray, np.ndarray]] = []
    for value, state in starts:
        if any(on_branch(problem, *arrays, value, state, settings) for arrays in traced):
            continue
        corrected = correct_start(problem, state, value, settings)
        if corrected is None:
            logger.debug("start %s at %s = %g did not converge; skipped", state, problem.name, value)
            continue
        collected: list[BranchPoint] = []
        index = len(traces)
        forward = iterate_branch(problem, corrected, value, settings, direction=1, algorithm=algorithm, branch=index)
        for point in forward:
            collected.append(point)
            yield point
        trace = trace_branch_from(problem, corrected, value, settings, algorithm, index, collected)
        for point in trace.points:
            if not any(point is p for p in collected):
                yield point
        traces.append(trace)
        traced.append((np.array([p.value for p in trace.points]), np.array([p.state for p in trace.points])))
    branches = _cross_reference(
        tuple(make_branch(problem, t, settings, algorithm=algorithm, index=i) for i, t in enumerate(traces))
    )
    fixed = {n: v for n, v in (problem.system.parameters | problem.fixed).items() if n not in problem.parameter.symbols}
    return ContinuationResult(
        parameter=problem.name, bounds=problem.bounds, state_names=problem.system.state_names,
        fixed=fixed, branches=branches,
    )


def _cross_reference(branches: tuple[Branch, ...]) -> tuple[Branch, ...]:
    """Say in the meanings where two traced branches meet.

    * Where R_j passes through zero the polar chart flips (R_j → −R_j, ψ → ψ + π), so the
      same locked state continues as another traced branch that ends at the same value
      with the same other amplitudes and the phase shifted by π (mod 2π).
    * A fold of one branch at the branch point of another is a pitchfork: the branch
      through the branch point turns there (its two halves are images of each other).
    """
    notes: dict[int, str] = {}
    specials = [(i, p) for i, b in enumerate(branches) for p in b.special_points]
    crossings = [(i, p) for i, p in specials if p.end_reason is EndReason.ZERO_AMPLITUDE
                 and "passes through zero" in p.meaning]
    for a, (i, p) in enumerate(crossings):
        for j, q in crossings[a + 1:]:
            n = (len(p.state) + 1) // 2
            phase = np.remainder(np.array(p.state[n:]) - np.array(q.state[n:]) + math.pi, 2 * math.pi) - math.pi
            if (i != j and abs(p.value - q.value) < 1e-8 and np.allclose(p.state[:n], q.state[:n], atol=1e-6)
                    and np.allclose(np.abs(phase), math.pi, atol=1e-6)):
                notes[id(p)], notes[id(q)] = f"it continues as branch {j}", f"it continues as branch {i}"
    folds = [(i, p) for i, p in specials if p.kind is PointKind.FOLD]
    for i, p in specials:
        if p.kind is not PointKind.BRANCH:
            continue
        for j, q in folds:
            if i != j and abs(p.value - q.value) < 1e-7 and np.allclose(p.state, q.state, atol=1e-5):
                notes[id(p)] = f"pitchfork: branch {j} passes through this point and turns there"
                notes[id(q)] = (f"this fold is the pitchfork at the branch point of branch {i}: the two halves of "
                                "this branch are symmetric images, so their stability is the same")
    if not notes:
        return branches
    out = []
    for branch in branches:
        points = tuple(replace(p, meaning=f"{p.meaning}; {notes[id(p)]}") if id(p) in notes else p
                       for p in branch.special_points)
        out.append(replace(branch, special_points=points))
    return tuple(out)


def trace_branch_from(problem: ContinuationProblem, state: np.ndarray, value: float, settings: ContinuationSettings,
                      algorithm: PseudoArclength, index: int, forward: list[BranchPoint]) -> Trace:
    """Complete a trace whose forward half is already computed (used by the streaming form)."""
    if forward[-1].end is EndReason.CLOSED:
        return Trace(points=tuple(forward), ends=(EndReason.CLOSED, EndReason.CLOSED))
    backward = list(iterate_branch(problem, state, value, settings, direction=-1, algorithm=algorithm, branch=index,
                                   detect_closure=False))
    flipped = [
        BranchPoint(value=p.value, state=p.state, tangent=-p.tangent, eigenvalues=p.eigenvalues,
                    unstable_count=p.unstable_count, stable=p.stable, iterations=p.iterations, step=p.step,
                    end=p.end, branch=p.branch)
        for p in reversed(backward[1:])
    ]
    return Trace(points=tuple(_deduplicate(flipped + forward)), ends=(backward[-1].end, forward[-1].end))


def continuation(
    problem: ContinuationProblem,
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    algorithm: PseudoArclength = PseudoArclength(),
    starts: Sequence[tuple[float, np.ndarray]] | None = None,
) -> ContinuationResult:
    """:func:`iterate_continuation` run to the end: every branch and its special points."""
    iterator = iterate_continuation(problem, settings, algorithm=algorithm, starts=starts)
    while True:
        try:
            next(iterator)
        except StopIteration as stop:
            return stop.value


def continue_law(
    problem: Problem,
    law: ControlLaw,
    parameter: str,
    bounds: tuple[float, float],
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    method: AveragingMethod = AveragingMethod.AUTO,
) -> ContinuationResult:
    """Average a law on a problem and continue its equilibria in one parameter.

    The pure function behind ``crystalbox analyze --law ... --problem ... --continue k
    --range 0:0.2 [--set c=0.022] --json``: the command applies the overrides to the
    problem (:func:`analysis.apply_overrides`), builds the law, calls this and prints
    ``json.dumps(result.to_json())``.

    Parameters
    ----------
    problem
        The problem, overrides applied.
    law
        The control law with its constant values.
    parameter
        A name of :func:`analysis.parameters.parameter_names`: a law constant, ``gamma``,
        ``c``, ``c1`` or ``delta_omega``.
    bounds
        ``(low, high)`` of the parameter.
    settings
        Continuation settings.
    method
        Averaging path.

    Returns
    -------
    ContinuationResult

    Raises
    ------
    crystalbox.ConfigError
        On a parameter name the law and problem do not have.
    ValueError
        On bad bounds.
    """
    system, continued = continuation_parameter(problem, law, parameter, method=method)
    return continuation(ContinuationProblem(system=system, parameter=continued, bounds=bounds), settings)
