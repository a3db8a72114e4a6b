"""Detection and location of folds, Hopf points, branch points and end points on a branch.

Test functions, evaluated at every branch point (Kuznetsov, *Elements of Applied
Bifurcation Theory*, 3rd ed., §10.2; Govaerts, *Numerical Methods for Bifurcations of
Dynamical Equilibria*, SIAM 2000):

* fold: the parameter component of the unit tangent changes sign (the branch turns back);
* branch point: ``det F_x`` changes sign while the tangent's parameter component does not
  (the branch goes straight through a point where another branch crosses);
* Hopf: ``det(2 F_x ⊙ I)`` changes sign, where ``2A ⊙ I`` is the bialternate product whose
  eigenvalues are the sums ``λ_i + λ_j`` (i < j); it vanishes when a complex pair has zero
  real part. A neutral saddle (two real eigenvalues with zero sum) makes it vanish too; it
  is recognised by the eigenvalues at the located point and discarded.

Location: bisection along the branch (Brent's method on the arclength σ of the step, each
σ corrected by the pseudo-arclength Newton of the continuation) to 1e-13 in σ; folds and
Hopf points are then polished by Newton on the minimally augmented system
``F(x, p) = 0, g(x, p) = 0`` with ``g`` from the bordered system
``[[B, b], [cᵀ, 0]] [w; g] = [0; 1]`` (B = F_x for folds, B = 2 F_x ⊙ I for Hopf points)
and ``∇g = −vᵀ (∇B) w`` (Govaerts §4.4), ∇B by central differences of the analytic F_x.

End points: where an amplitude reached the floor, the branch is followed with the
amplitude itself as the continuation variable (``R_j = r`` for four values of r) and the
parameter and the state are extrapolated to r = 0 by a cubic in r (polar coordinates are
singular at r = 0). When every amplitude vanishes there the locked state is born from the
trivial state; that is checked independently: the Cartesian linearisation at the origin
(:meth:`~analysis.averaging.AveragedSystem.origin_matrix`) has an eigenvalue with zero real
part at the extrapolated value, and its real part is reported as the residual.

This module takes the continuation problem and algorithm as arguments; their types come
from :mod:`analysis.arclength`, so it does not import :mod:`analysis.continuation`
(which imports it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

import numpy as np
from scipy.optimize import brentq

from .arclength import BranchPoint, ContinuationProblem, ContinuationSettings, PseudoArclength
from .branches import EndReason, PointKind, SpecialPoint

logger = logging.getLogger(__name__)

#: Imaginary parts below this count as real when telling a Hopf point from a neutral saddle.
_REAL = 1e-8


def bialternate(a: np.ndarray) -> np.ndarray:
    """The bialternate product ``2A ⊙ I`` of a square matrix (size n(n−1)/2).

    Rows and columns are indexed by pairs (p, q) with p > q; its eigenvalues are
    ``λ_p + λ_q`` (Kuznetsov §10.2.2, eq. 10.52; Govaerts §2.4).
    """
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    pairs = [(p, q) for p in range(1, n) for q in range(p)]
    out = np.zeros((len(pairs), len(pairs)))
    for i, (p, q) in enumerate(pairs):
        for j, (r, s) in enumerate(pairs):
            if r == q:
                out[i, j] = -a[p, s]
            elif r != p and s == q:
                out[i, j] = a[p, r]
            elif r == p and s == q:
                out[i, j] = a[p, p] + a[q, q]
            elif r == p and s != q:
                out[i, j] = a[q, s]
            elif s == p:
                out[i, j] = -a[q, r]
    return out


def hopf_test(jacobian: np.ndarray) -> float:
    """``det(2 F_x ⊙ I)``: zero when two eigenvalues sum to zero (a Hopf pair ±iω)."""
    if jacobian.shape[0] < 2:
        return 1.0
    return float(np.linalg.det(bialternate(jacobian)))


def _bordered(matrix: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """g, w, v of ``[[B, b], [cᵀ, 0]] [w; g] = [0; 1]`` and its transpose."""
    n = matrix.shape[0]
    bordered = np.zeros((n + 1, n + 1))
    bordered[:n, :n] = matrix
    bordered[:n, n] = b
    bordered[n, :n] = c
    rhs = np.zeros(n + 1)
    rhs[n] = 1.0
    right = np.linalg.solve(bordered, rhs)
    left = np.linalg.solve(bordered.T, rhs)
    return float(right[n]), right[:n], left[:n]


class MinimallyAugmented:
    """``G(z) = [F(z); g(z)]`` for folds (B = F_x) or Hopf points (B = 2F_x ⊙ I).

    ``z`` is the continuation's scaled unknown; ``jacobian_of(z)`` gives F_x and
    ``full_jacobian(z)`` the rows ``[F_x, F_q...]`` of F with respect to all of ``z``.
    The bordering vectors are fixed at construction (the singular vectors of B at the
    first guess); :meth:`rebase` resets them, which two-parameter continuation does
    after every step.
    """

    def __init__(self, kind: PointKind, residual: Callable, full_jacobian: Callable, jacobian_of: Callable,
                 z: np.ndarray, step: float = 1e-6) -> None:
        if kind not in (PointKind.FOLD, PointKind.HOPF):
            raise ValueError(f"minimally augmented systems exist for folds and Hopf points, not {kind}")
        self.kind = kind
        self._residual = residual
        self._full_jacobian = full_jacobian
        self._jacobian_of = jacobian_of
        self._step = step
        self.rebase(z)

    def matrix(self, z: np.ndarray) -> np.ndarray:
        jac = self._jacobian_of(z)
        return jac if self.kind is PointKind.FOLD else bialternate(jac)

    def rebase(self, z: np.ndarray) -> None:
        u, _, vh = np.linalg.svd(self.matrix(z))
        self.b, self.c = u[:, -1], vh[-1]

    def test(self, z: np.ndarray) -> float:
        return _bordered(self.matrix(z), self.b, self.c)[0]

    def residual(self, z: np.ndarray) -> np.ndarray:
        return np.append(self._residual(z), self.test(z))

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        _, w, v = _bordered(self.matrix(z), self.b, self.c)
        gradient = np.empty(z.size)
        for i in range(z.size):
            h = self._step * max(1.0, abs(z[i]))
            up, down = z.copy(), z.copy()
            up[i] += h
            down[i] -= h
            gradient[i] = -(v @ (self.matrix(up) - self.matrix(down)) @ w) / (2 * h)
        return np.vstack((self._full_jacobian(z), gradient))


def _newton_square(residual: Callable, jacobian: Callable, z: np.ndarray, tolerance: float,
                   max_iterations: int = 12) -> tuple[np.ndarray, bool, float]:
    z = np.array(z, dtype=float)
    norm = math.inf
    for _ in range(max_iterations):
        r = residual(z)
        if not np.all(np.isfinite(r)):
            return z, False, math.inf
        norm = float(np.max(np.abs(r)))
        if norm < tolerance:
            return z, True, norm
        try:
            z = z - np.linalg.solve(jacobian(z), r)
        except np.linalg.LinAlgError:
            return z, False, norm
    r = residual(z)
    norm = float(np.max(np.abs(r))) if np.all(np.isfinite(r)) else math.inf
    return z, norm < tolerance, norm


def _describe_side(name: str, side: float, value: float) -> str:
    return f"{name} {'>' if side > 0 else '<'} {value:.6g}"


def _fold_meaning(name: str, value: float, before: int, after: int, side: float) -> str:
    low, high = sorted((before, after))
    exists = _describe_side(name, side, value)
    if low == 0:
        return (f"fold (saddle-node) at {name} = {value:.6g}: the stable locked state meets an unstable one "
                f"({high} unstable eigenvalue{'s' if high != 1 else ''}) and both disappear; they exist for "
                f"{exists} only, so this locked (synchronised) state is lost when {name} crosses {value:.6g}")
    return (f"fold at {name} = {value:.6g}: two unstable locked states ({low} and {high} unstable eigenvalues) "
            f"merge and disappear; they exist for {exists} only")


def _hopf_meaning(name: str, value: float, frequency: float, before: int, after: int, direction: float) -> str:
    if min(before, after) == 0:
        # direction > 0: the parameter increases from the 'before' side to the 'after' side.
        stable_side = "<" if (before == 0) == (direction > 0) else ">"
        return (f"Hopf point at {name} = {value:.6g}: a complex pair crosses the imaginary axis (frequency "
                f"{frequency:.4g}); the locked state is stable for {name} {stable_side} {value:.6g} and unstable "
                "on the other side, where amplitudes and phase difference oscillate (a torus of the full system)")
    return (f"Hopf point at {name} = {value:.6g} on an unstable locked state: a complex pair crosses the imaginary "
            f"axis (frequency {frequency:.4g}); unstable eigenvalues {before} -> {after}")


def _branch_meaning(name: str, value: float, before: int, after: int) -> str:
    return (f"branch point at {name} = {value:.6g}: det F_x changes sign without a fold, another branch of locked "
            f"states crosses here; unstable eigenvalues {before} -> {after}")


class _Segment:
    """The step between two consecutive branch points, parameterised by arclength σ from the first."""

    def __init__(self, problem: ContinuationProblem, algorithm: PseudoArclength, a: BranchPoint, b: BranchPoint,
                 settings: ContinuationSettings) -> None:
        self.problem, self.algorithm, self.settings = problem, algorithm, settings
        self.za = problem.pack(a.state, a.value)
        self.zb = problem.pack(b.state, b.value)
        self.t = a.tangent
        self.length = float(self.t @ (self.zb - self.za))
        self._cache: dict[float, np.ndarray | None] = {0.0: self.za, self.length: self.zb}

    def at(self, sigma: float) -> np.ndarray | None:
        if sigma in self._cache:
            return self._cache[sigma]
        result = self.algorithm.solve(
            self.problem.residual, self.problem.full_jacobian, self.za + sigma * self.t, self.t,
            self.t @ self.za + sigma, tolerance=self.settings.tolerance, max_iterations=self.settings.max_iterations,
            admissible=self.problem.admissible,
        )
        z = result.z if result.converged else None
        self._cache[sigma] = z
        return z

    def bisect(self, test: Callable[[np.ndarray], float]) -> tuple[np.ndarray, bool]:
        """The point where ``test`` changes sign on the segment, and whether Brent's method converged."""

        def phi(sigma: float) -> float:
            z = self.at(sigma)
            if z is None:
                raise _CorrectorFailed
            return test(z)

        try:
            fa, fb = phi(0.0), phi(self.length)
            if fa == 0:
                return self.za, True
            if fb == 0:
                return self.zb, True
            if fa * fb > 0:
                return 0.5 * (self.za + self.zb), False
            sigma = brentq(phi, 0.0, self.length, xtol=1e-13, rtol=4 * np.finfo(float).eps, maxiter=100)
        except (_CorrectorFailed, RuntimeError, ValueError):
            return 0.5 * (self.za + self.zb), False
        z = self.at(sigma)
        return (z, True) if z is not None else (0.5 * (self.za + self.zb), False)


class _CorrectorFailed(Exception):
    """The corrector did not converge inside a bisection (caught locally)."""


def special_points(
    problem: ContinuationProblem,
    algorithm: PseudoArclength,
    points: Sequence[BranchPoint],
    ends: tuple[EndReason, EndReason],
    settings: ContinuationSettings,
    branch: int,
) -> tuple[SpecialPoint, ...]:
    """Detect (and, with ``settings.locate``, locate) every special point of a traced branch.

    Parameters
    ----------
    problem, algorithm
        The continuation problem and its corrector.
    points
        The branch points in branch order, tangents along that order.
    ends
        End reasons at the first and the last point.
    settings
        Tolerances; ``locate`` switches the location on.
    branch
        Branch index stored in the points.

    Returns
    -------
    tuple of SpecialPoint
        In branch order: the first end, the bifurcations, the last end.
    """
    found: list[SpecialPoint] = [end_point(problem, algorithm, points, 0, ends[0], settings, branch)]
    found.extend(_scan(problem, algorithm, points, settings, branch, refine=2))
    if ends[1] is not EndReason.CLOSED:  # a closed loop has one end point, already added
        found.append(end_point(problem, algorithm, points, len(points) - 1, ends[1], settings, branch))
    return tuple(p for p in found if p is not None)


def _scan(problem: ContinuationProblem, algorithm: PseudoArclength, points: Sequence[BranchPoint],
          settings: ContinuationSettings, branch: int, *, refine: int) -> list[SpecialPoint | None]:
    found: list[SpecialPoint | None] = []
    jacobians = [problem.jacobian(p.state, p.value) for p in points]
    dets = [float(np.linalg.det(j)) for j in jacobians]
    hopfs = [hopf_test(j) for j in jacobians]
    for i, (a, b) in enumerate(zip(points[:-1], points[1:])):
        if EndReason.ZERO_AMPLITUDE in (a.end, b.end):
            continue  # the step into R = 0: the end point describes it; tangents there are unreliable
        fold = a.tangent[-1] * b.tangent[-1] < 0
        if not fold and dets[i] * dets[i + 1] < 0 and refine > 0:
            # det F_x changed sign without a turn: a branch point, or two folds and a
            # turn back within one step (near a cusp). Re-walk the step in small pieces.
            pieces = _refine(problem, algorithm, a, b, settings)
            if pieces is not None:
                found.extend(_scan(problem, algorithm, pieces, settings, branch, refine=refine - 1))
                continue
        if fold:
            found.append(_locate(problem, algorithm, a, b, PointKind.FOLD, settings, branch))
        elif dets[i] * dets[i + 1] < 0:
            found.append(_locate(problem, algorithm, a, b, PointKind.BRANCH, settings, branch))
        if hopfs[i] * hopfs[i + 1] < 0:
            found.append(_locate(problem, algorithm, a, b, PointKind.HOPF, settings, branch))
    return found


def _refine(problem: ContinuationProblem, algorithm: PseudoArclength, a: BranchPoint, b: BranchPoint,
            settings: ContinuationSettings, count: int = 32) -> list[BranchPoint] | None:
    """The step a → b re-walked in ``count`` pieces (each corrected from the previous one)."""
    segment = _Segment(problem, algorithm, a, b, settings)
    out = [a]
    z_previous, t_previous = segment.za, a.tangent
    for sigma in np.linspace(0.0, segment.length, count + 1)[1:-1]:
        step = float(t_previous @ (segment.za + sigma * segment.t - z_previous))
        result = algorithm.solve(
            problem.residual, problem.full_jacobian, z_previous + step * t_previous, t_previous,
            t_previous @ z_previous + step, tolerance=settings.tolerance, max_iterations=settings.max_iterations,
            admissible=problem.admissible,
        )
        if not result.converged:
            return None
        tangent = algorithm.tangent(problem.full_jacobian(result.z), t_previous)
        state, value = problem.unpack(result.z)
        eigenvalues = problem.eigenvalues(state, value)
        out.append(BranchPoint(
            value=value, state=state, tangent=tangent, eigenvalues=eigenvalues,
            unstable_count=int(np.sum(eigenvalues.real > settings.stability_tolerance)),
            stable=bool(np.all(eigenvalues.real < -settings.stability_tolerance)), iterations=result.iterations,
            step=step, branch=a.branch,
        ))
        z_previous, t_previous = result.z, tangent
    out.append(b)
    return out


def _locate(problem: ContinuationProblem, algorithm: PseudoArclength, a: BranchPoint, b: BranchPoint,
            kind: PointKind, settings: ContinuationSettings, branch: int) -> SpecialPoint | None:
    segment = _Segment(problem, algorithm, a, b, settings)

    def fold_test(z: np.ndarray) -> float:
        return float(algorithm.tangent(problem.full_jacobian(z), segment.t)[-1])

    def det_test(z: np.ndarray) -> float:
        state, value = problem.unpack(z)
        return float(np.linalg.det(problem.jacobian(state, value)))

    def hopf_z(z: np.ndarray) -> float:
        state, value = problem.unpack(z)
        return hopf_test(problem.jacobian(state, value))

    test = {PointKind.FOLD: fold_test, PointKind.BRANCH: det_test, PointKind.HOPF: hopf_z}[kind]
    if settings.locate:
        z, located = segment.bisect(test)
    else:
        z, located = 0.5 * (segment.za + segment.zb), False
    extra = 0.0
    if located and kind in (PointKind.FOLD, PointKind.HOPF):
        augmented = MinimallyAugmented(
            kind, problem.residual, problem.full_jacobian,
            lambda zz: problem.jacobian(*problem.unpack(zz)), z,
        )
        polished, converged, norm = _newton_square(augmented.residual, augmented.jacobian, z, 1e-12)
        moved = abs(polished[-1] - z[-1]) * problem.scale
        if converged and moved < 1e-6 and problem.admissible(polished):
            z = polished
            extra = abs(augmented.test(z))
        else:
            logger.debug("%s polish did not converge (|G| = %.2g, moved %.2g); keeping the bisection",
                         kind, norm, moved)
            extra = abs(test(z)) if kind is PointKind.HOPF else 0.0
    if not problem.admissible(z):
        z, located = 0.5 * (segment.za + segment.zb), False
    state, value = problem.unpack(z)
    eigenvalues = problem.eigenvalues(state, value)
    residual = max(float(np.max(np.abs(problem.field(state, value)))), extra)
    frequency = 0.0
    if kind is PointKind.HOPF:
        complex_pairs = [e for e in eigenvalues if abs(e.imag) > _REAL]
        if not complex_pairs:
            return None  # a neutral saddle: two real eigenvalues with zero sum
        critical = min(complex_pairs, key=lambda e: abs(e.real))
        scale = max(1.0, float(np.max(np.abs(eigenvalues))))
        if located and abs(critical.real) > 1e-6 * scale:
            return None  # the bialternate test vanished for another reason (neutral saddle)
        frequency = abs(critical.imag)
        if not located and not (np.sum(a.eigenvalues.real > 0) != np.sum(b.eigenvalues.real > 0)):
            return None
    name = problem.name
    if kind is PointKind.FOLD:
        meaning = _fold_meaning(name, value, a.unstable_count, b.unstable_count, np.sign(a.value - value))
    elif kind is PointKind.HOPF:
        meaning = _hopf_meaning(name, value, frequency, a.unstable_count, b.unstable_count, np.sign(b.value - a.value))
    else:
        meaning = _branch_meaning(name, value, a.unstable_count, b.unstable_count)
    return SpecialPoint(
        kind=kind, parameter=name, value=value, state=tuple(float(s) for s in state), located=bool(located),
        bracket=(float(a.value), float(b.value)), residual=residual,
        eigenvalues=tuple(complex(e) for e in eigenvalues), branch=branch, meaning=meaning,
    )


def end_point(problem: ContinuationProblem, algorithm: PseudoArclength, points: Sequence[BranchPoint], index: int,
              reason: EndReason, settings: ContinuationSettings, branch: int) -> SpecialPoint:
    """The special point describing one end of a branch."""
    point = points[index]
    name = problem.name
    neighbour = points[1 if index == 0 else -2] if len(points) > 1 else point
    if reason is EndReason.ZERO_AMPLITUDE:
        return _zero_amplitude(problem, algorithm, point, neighbour, settings, branch)
    status = "stable" if point.stable else f"unstable ({point.unstable_count} unstable eigenvalues)"
    meaning = {
        EndReason.PARAMETER_BOUND: f"parameter bound {name} = {point.value:.6g}; the locked state there is {status}",
        EndReason.CLOSED: f"closed loop: the branch returns to its start at {name} = {point.value:.6g} (isola)",
        EndReason.MAX_STEPS: f"branch stopped after the step budget at {name} = {point.value:.6g}: increase max_steps",
        EndReason.CORRECTOR_FAILED: (f"branch stopped at {name} = {point.value:.6g}: the corrector failed at the "
                                     "minimum step"),
    }[reason]
    return SpecialPoint(
        kind=PointKind.ENDPOINT, parameter=name, value=float(point.value), state=tuple(float(s) for s in point.state),
        located=reason in (EndReason.PARAMETER_BOUND, EndReason.CLOSED),
        bracket=(float(min(point.value, neighbour.value)), float(max(point.value, neighbour.value))),
        residual=float(np.max(np.abs(problem.field(point.state, point.value)))),
        eigenvalues=tuple(complex(e) for e in point.eigenvalues), branch=branch, meaning=meaning, end_reason=reason,
    )


def _zero_amplitude(problem: ContinuationProblem, algorithm: PseudoArclength, point: BranchPoint,
                    neighbour: BranchPoint, settings: ContinuationSettings, branch: int) -> SpecialPoint:
    name = problem.name
    n = problem.size
    j = int(np.argmin(point.state[:n]))
    floor = settings.amplitude_floor
    radii = floor * np.array([2.0, 1.0, 0.5, 0.25])
    row = np.zeros(problem.dimension + 1)
    row[j] = 1.0
    z = problem.pack(point.state, point.value)
    solutions = []
    for r in radii:
        result = algorithm.solve(
            problem.residual, problem.full_jacobian, z, row, r, tolerance=settings.tolerance,
            max_iterations=4 * settings.max_iterations, admissible=problem.admissible,
        )
        if not result.converged:
            break
        z = result.z
        solutions.append(z)
    located = len(solutions) == len(radii)
    if located:
        zs = np.array(solutions)
        # z as a cubic in r through four points, evaluated at r = 0: error O(r⁴) ~ 1e-12.
        end = np.array([np.polyfit(radii, zs[:, i], 3)[-1] for i in range(zs.shape[1])])
        quadratic = np.polyfit(radii[1:], zs[1:, -1], 2)[-1]
        located = abs(quadratic - end[-1]) * problem.scale < settings.location_tolerance
        end[j] = 0.0
    else:
        end = problem.pack(point.state, point.value)
    state, value = problem.unpack(end)
    vanished = [i for i in range(n) if state[i] < 10 * settings.location_tolerance or i == j]
    state[vanished] = 0.0  # extrapolated to round-off: the amplitude is zero there by construction
    # p(r) = p* + a1 r + a2 r² + ...: a1 ≠ 0 means R_j passes through zero linearly (a
    # regular point of the Cartesian system, the polar chart flips R_j → −R_j, ψ → ψ + π);
    # a1 = 0 means R_j ∝ √|p − p*|: the state is born from / dies into R_j = 0.
    crossing = False
    if located:
        a3, a2, a1, _ = np.polyfit(radii, zs[:, -1], 3)
        crossing = abs(a1) > 10 * (abs(a2) * floor + abs(a3) * floor**2)
    which = ", ".join(f"R{i}" for i in vanished)
    if crossing:
        residual = float(np.max(np.abs(problem.field(*problem.unpack(solutions[-1])))))
        meaning = (f"R{j} passes through zero at {name} = {value:.6g} (linearly in {name}): oscillator {j} gets "
                   "no net forcing there; an artefact of the polar coordinates, not a bifurcation: the locked state "
                   f"continues with R{j} -> -R{j}, psi -> psi + pi (stability unchanged, "
                   f"{point.unstable_count} unstable eigenvalues)")
    elif len(vanished) == n:
        origin = np.linalg.eigvals(problem.system.origin_matrix(problem.values(value)))
        residual = float(np.min(np.abs(origin.real)))
        meaning = (f"{which} -> 0 at {name} = {value:.6g}: the locked state is born from (or dies into) the trivial "
                   "state, which changes stability there (an eigenvalue of its Cartesian linearisation crosses zero "
                   "real part); polar coordinates are singular, this is not a fold")
    else:
        residual = float(np.max(np.abs(problem.field(*problem.unpack(solutions[-1]))))) if solutions else math.nan
        meaning = (f"{which} -> 0 at {name} = {value:.6g}: oscillator {j} is quenched; the locked state ends on a "
                   f"state with R{j} = 0 where the phase is undefined (polar coordinates singular; not a fold)")
    return SpecialPoint(
        kind=PointKind.ENDPOINT, parameter=name, value=float(value), state=tuple(float(s) for s in state),
        located=bool(located), bracket=(float(min(point.value, value)), float(max(point.value, value))),
        residual=residual, eigenvalues=tuple(complex(e) for e in point.eigenvalues), branch=branch, meaning=meaning,
        end_reason=EndReason.ZERO_AMPLITUDE,
    )
