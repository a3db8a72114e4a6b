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
(automatic starts, every branch, special points) and :class:`Crystalbox`, the engine
object that :func:`analysis.engine.continue_law` takes (``engine=CRYSTALBOX``, the
default). The problem, the settings and the predictor-corrector live in
:mod:`analysis.arclength`, shared with the other engine.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from . import bifurcation
from .arclength import (
    BranchPoint,
    ContinuationProblem,
    ContinuationSettings,
    PseudoArclength,
    correct_start,
    same_state,
    start_points,
)
from .branches import Branch, ContinuationResult, EndReason, PointKind

__all__ = [
    "CRYSTALBOX", "Crystalbox", "Trace", "continuation", "iterate_branch", "iterate_continuation", "make_branch",
    "on_branch", "trace_branch", "trace_branch_from",
]

logger = logging.getLogger(__name__)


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
        if corrected is not None and same_state(problem, corrected, state):
            return True
    return any(abs(v - value) < 1e-12 and same_state(problem, s, state) for v, s in zip(values, states))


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


@dataclass(frozen=True, slots=True)
class Crystalbox:
    """The native engine: pseudo-arclength continuation with detected and located special points.

    Implements :class:`analysis.engine.Engine`. The method is in this module's docstring
    (Keller's predictor-corrector, step control, ends) and in :mod:`analysis.bifurcation`
    (test functions, bisection, Newton on the minimally augmented systems). It needs
    nothing outside this package, so it is always available.

    Parameters
    ----------
    settings
        Steps, tolerances, detection and the number of start values.
    algorithm
        Predictor and corrector.
    """

    settings: ContinuationSettings = ContinuationSettings()
    algorithm: PseudoArclength = PseudoArclength()
    name: ClassVar[str] = "crystalbox"

    def run(self, problem: ContinuationProblem, *,
            starts: Sequence[tuple[float, np.ndarray]] | None = None) -> ContinuationResult:
        """Every branch through ``starts`` (default: :func:`start_points`) and its special points."""
        return continuation(problem, self.settings, algorithm=self.algorithm, starts=starts)

    def iterate(self, problem: ContinuationProblem, *, starts: Sequence[tuple[float, np.ndarray]] | None = None
                ) -> Generator[BranchPoint, None, ContinuationResult]:
        """The streaming form: :func:`iterate_continuation` with this engine's settings."""
        return iterate_continuation(problem, self.settings, algorithm=self.algorithm, starts=starts)


#: The native engine with the default settings.
CRYSTALBOX = Crystalbox()
