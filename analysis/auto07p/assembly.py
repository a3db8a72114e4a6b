"""From AUTO-07p's rows to our :class:`~analysis.branches.Branch` and special points.

Each start is continued twice (``DS`` > 0 and < 0) and the two halves are joined into
one branch. AUTO does not notice that a branch closed on itself (an isola), so a return
to the start is detected here and the branch cut there.

Kinds: AUTO's ``LP`` is a fold, ``HB`` a Hopf point, ``BP`` a branch point; the first
and last rows of the joined branch are end points (``UZ`` at a bound or at an amplitude
0, ``EP``/``MX`` where AUTO gave up). Near a zero amplitude the ψ equations (which divide
by R_j) make AUTO's behaviour depend on rounding: it may stop at R_j = 0, label a
spurious fold at R_j ≈ 1e-10, or step across zero. Every run is therefore cut at its
first amplitude below :data:`ZERO_AMPLITUDE` (or at the interpolated crossing), which
becomes an end point with :attr:`EndReason.ZERO_AMPLITUDE`: the locked state is born
from the trivial state there, not at an ordinary fold, as the native engine reports it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..averaging import AveragedSystem
from ..branches import Branch, EndReason, PointKind, SpecialPoint
from .codegen import AutoProblem
from .parse import DiagramRow, Diagnostics
from .settings import ENGINE, Auto07pError, AutoSettings

#: An amplitude below this where AUTO labels or ends a point counts as zero: AUTO locates
#: the zero crossing of an amplitude to ~1e-15, a regular point has amplitudes of order 1.
ZERO_AMPLITUDE = 1e-7


@dataclass(frozen=True, slots=True, kw_only=True)
class HalfBranch:
    """One AUTO run from a start in one direction: its rows as arrays, in run order."""

    values: np.ndarray
    states: np.ndarray
    stable: np.ndarray
    eigenvalues: list[tuple[complex, ...]]
    kinds: list[str]
    located: list[bool]
    points: list[int]


def half_from_output(
    diagram: Sequence[DiagramRow], diagnostics: Sequence[Diagnostics], problem: AutoProblem,
    bounds: tuple[float, float], settings: AutoSettings, where: str,
) -> HalfBranch:
    """One run's rows (``fort.7``) and diagnostics (``fort.9``) as a :class:`HalfBranch`.

    Rows outside the bounds are cut, and with ``settings.stop_at_zero_amplitude`` the run
    ends at its first zero amplitude (:func:`_cut_at_zero_amplitude`).

    Raises
    ------
    Auto07pError
        No rows, the two files disagreeing, or missing columns (``where`` names the run).
    """
    if not diagram:
        raise Auto07pError(f"AUTO wrote no branch point to {where}/fort.7")
    if len(diagnostics) != len(diagram) or any(
        abs(d.point) != abs(r.point) for d, r in zip(diagnostics, diagram)
    ):
        raise Auto07pError(
            f"fort.9 ({len(diagnostics)} steps) does not match fort.7 ({len(diagram)} rows) in {where}"
        )
    monitors = [f"PAR({m})" for m in problem.monitor_indices]
    missing = [m for m in ["PAR(1)", *monitors] if m not in diagram[0].columns]
    if missing:
        raise Auto07pError(f"fort.7 lacks the columns {missing} in {where}")
    # A start on a bound that steps outward never crosses the UZSTOP value (it starts on
    # it): AUTO then stops at the window RL0/RL1 one step outside. Such rows are cut.
    slack = 1e-8 * (1.0 + max(abs(bounds[0]), abs(bounds[1])))
    inside = [bounds[0] - slack <= r.columns["PAR(1)"] <= bounds[1] + slack for r in diagram]
    if not all(inside):
        keep = max(1, inside.index(False))
        diagram, diagnostics = diagram[:keep], diagnostics[:keep]
    half = HalfBranch(
        values=np.array([r.columns["PAR(1)"] for r in diagram]),
        states=np.array([[r.columns[m] for m in monitors] for r in diagram]),
        stable=np.array([r.stable for r in diagram]),
        eigenvalues=[d.eigenvalues for d in diagnostics],
        kinds=[r.kind for r in diagram],
        located=[d.located for d in diagnostics],
        points=[abs(r.point) for r in diagram],
    )
    return _cut_at_zero_amplitude(half, problem.size) if settings.stop_at_zero_amplitude else half


def _cut_at_zero_amplitude(half: HalfBranch, size: int) -> HalfBranch:
    """End the run at the first zero amplitude.

    The ψ equations divide by R_j, so near R_j = 0 AUTO's Jacobian is nearly singular and
    what it does there depends on rounding: it stops at the UZSTOP value R_j = 0, or
    labels a spurious fold at R_j ≈ 1e-10 and turns, or steps across zero. The first row
    with an amplitude below :data:`ZERO_AMPLITUDE` ends the run; a step across zero is
    cut at the linearly interpolated crossing (not located).
    """
    amplitudes = half.states[:, :size]
    for i in range(1, len(half.values)):
        if np.min(np.abs(amplitudes[i])) < ZERO_AMPLITUDE:
            return truncate(half, i + 1)
        crossed = np.flatnonzero(np.sign(amplitudes[i]) * np.sign(amplitudes[i - 1]) < 0)
        if crossed.size:
            fractions = amplitudes[i - 1, crossed] / (amplitudes[i - 1, crossed] - amplitudes[i, crossed])
            t = float(np.min(fractions))
            kept = truncate(half, i)
            near = i - 1 if t < 0.5 else i
            return HalfBranch(
                values=np.append(kept.values, (1 - t) * half.values[i - 1] + t * half.values[i]),
                states=np.vstack((kept.states, (1 - t) * half.states[i - 1] + t * half.states[i])),
                stable=np.append(kept.stable, half.stable[near]),
                eigenvalues=[*kept.eigenvalues, half.eigenvalues[near]],
                kinds=[*kept.kinds, ""],
                located=[*kept.located, False],
                points=[*kept.points, half.points[i]],
            )
    return half


def _wrapped_difference(a: np.ndarray, b: np.ndarray, size: int) -> np.ndarray:
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., size:] = np.remainder(d[..., size:] + np.pi, 2 * np.pi) - np.pi
    return d


def _segment_distances(point: np.ndarray, path: np.ndarray, size: int) -> np.ndarray:
    """Max-norm distance of ``point`` to each segment of ``path`` (rows (parameter, state)), phases modulo 2π."""
    if len(path) == 1:
        return np.max(np.abs(_wrapped_difference(point, path, size + 1)), axis=1)
    a, b = path[:-1], path[1:]
    offset = _wrapped_difference(point, a, size + 1)  # the point, phase-shifted next to each a
    segment = b - a
    length2 = np.einsum("ij,ij->i", segment, segment)
    t = np.clip(np.einsum("ij,ij->i", offset, segment) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.max(np.abs(offset - t[:, None] * segment), axis=1)


def closure_index(half: HalfBranch, size: int, tolerance: float) -> int | None:
    """Rows to keep when the run comes back to its start (None if it does not).

    The run must first leave the start by 10× the tolerance; then the first segment that
    passes within the tolerance of the start closes the loop (AUTO's steps are up to
    DSMAX long, so the rows themselves may miss a small ball around the start).
    """
    path = np.column_stack((half.values, half.states))
    start = path[0]
    distance = np.max(np.abs(_wrapped_difference(path, start, size + 1)), axis=1)
    left = np.flatnonzero(distance > 10 * tolerance)
    if left.size == 0:
        return None
    first = int(left[0])
    gaps = _segment_distances(start, path[first:], size)
    back = np.flatnonzero(gaps < tolerance)
    return None if back.size == 0 else first + int(back[0]) + 1


def on_branch(point: np.ndarray, branch: Branch, size: int, tolerance: float) -> bool:
    """Whether (parameter, state) lies within ``tolerance`` of a segment of the branch."""
    path = np.column_stack((branch.values, branch.states))
    return bool(np.min(_segment_distances(point, path, size)) < tolerance)


def _sorted_eigenvalues(values: Sequence[complex], dimension: int) -> np.ndarray:
    out = np.full(dimension, complex(np.nan, np.nan))
    ordered = sorted(values, key=lambda z: (-z.real, -z.imag))[:dimension]
    out[: len(ordered)] = ordered
    return out


def _describe(count: int) -> str:
    return "stable" if count == 0 else f"unstable ({count} unstable eigenvalue{'s' if count > 1 else ''})"


def _meaning(kind: PointKind, parameter: str, value: float, lower: int, upper: int, fold_side: str) -> str:
    """A sentence about the stability change; ``lower``/``upper``: unstable counts on either side."""
    if kind is PointKind.FOLD:
        return (
            f"fold at {parameter} = {value:.6g}: a {_describe(lower)} and an {_describe(upper)} locked state "
            f"meet and vanish as {parameter} {fold_side} past it"
        ).replace("an stable", "a stable").replace("a unstable", "an unstable")
    if kind is PointKind.HOPF:
        if lower == 0 < upper:
            change = "loses stability"
        elif upper == 0 < lower:
            change = "regains stability"
        else:
            change = f"goes from {_describe(lower)} to {_describe(upper)}"
        return f"Hopf point at {parameter} = {value:.6g}: the locked state {change} as {parameter} increases"
    return (
        f"branch point at {parameter} = {value:.6g}: another branch of locked states crosses; "
        f"{_describe(lower)} below, {_describe(upper)} above"
    )


def _end_reason(kind: str, value: float, state: np.ndarray, bounds: tuple[float, float], size: int,
                point: int, settings: AutoSettings) -> EndReason:
    """Why AUTO stopped (or labelled a point) here."""
    amplitude = float(np.min(np.abs(state[:size])))
    bound_gap = min(abs(value - bounds[0]), abs(value - bounds[1])) / (1.0 + max(map(abs, bounds)))
    if settings.stop_at_zero_amplitude and amplitude < ZERO_AMPLITUDE:
        return EndReason.ZERO_AMPLITUDE
    if kind == "MX":
        return EndReason.CORRECTOR_FAILED
    if bound_gap < 1e-6:
        return EndReason.PARAMETER_BOUND
    if point >= settings.max_steps:
        return EndReason.MAX_STEPS
    return EndReason.CORRECTOR_FAILED


def _residual(system: AveragedSystem, problem: AutoProblem, value: float, state) -> float:
    """Max-norm of the crystalbox vector field at AUTO's point (inf where it is singular)."""
    f = system.vector_field(np.asarray(state, dtype=float), {**problem.values, **problem.parameter.overrides(value)})
    return float(np.max(np.abs(f))) if np.all(np.isfinite(f)) else math.inf


def _join(backward: HalfBranch | None, forward: HalfBranch) -> HalfBranch:
    """Backward run reversed (without its start row), then the forward run."""
    if backward is None:
        return forward
    r = slice(None, 0, -1)
    return HalfBranch(
        values=np.concatenate((backward.values[r], forward.values)),
        states=np.concatenate((backward.states[r], forward.states)),
        stable=np.concatenate((backward.stable[r], forward.stable)),
        eigenvalues=backward.eigenvalues[r] + forward.eigenvalues,
        kinds=backward.kinds[r] + forward.kinds,
        located=backward.located[r] + forward.located,
        points=backward.points[r] + forward.points,
    )


def assemble_branch(
    system: AveragedSystem, problem: AutoProblem, backward: HalfBranch | None, forward: HalfBranch,
    closed: bool, index: int, bounds: tuple[float, float], settings: AutoSettings,
) -> Branch:
    """One :class:`Branch` from the two runs of a start (``backward`` None for a closed loop).

    Eigenvalues come from ``fort.9``, stability from AUTO's signed point numbers, residuals
    are recomputed with crystalbox's own vector field; the special points are AUTO's labels
    and the two ends, each with a sentence about the stability change.
    """
    size, n = system.size, system.dimension
    run = _join(backward, forward)
    values, states, stable = run.values, run.states, run.stable
    eig_rows, kinds = list(run.eigenvalues), list(run.kinds)
    if closed:  # close the loop on the start row
        values, states = np.append(values, values[0]), np.vstack((states, states[:1]))
        stable = np.append(stable, stable[0])
        eig_rows.append(eig_rows[0])
        kinds.append("")
    eigenvalues = np.array([_sorted_eigenvalues(e, n) for e in eig_rows])
    unstable = np.array([int(np.sum(np.real(np.asarray(e)) > 0)) for e in eig_rows], dtype=int)
    last = len(values) - 1

    def point(row: int, kind: PointKind, meaning: str, located: bool, reason: EndReason | None = None):
        lo, hi = max(row - 1, 0), min(row + 1, last)
        return SpecialPoint(
            kind=kind, parameter=problem.parameter.name, value=float(values[row]),
            state=tuple(float(s) for s in states[row]), located=located,
            bracket=(float(min(values[lo], values[hi])), float(max(values[lo], values[hi]))),
            residual=_residual(system, problem, float(values[row]), states[row]),
            eigenvalues=tuple(complex(z) for z in eigenvalues[row] if np.isfinite(z)),
            branch=index, meaning=meaning, end_reason=reason, engine=ENGINE,
        )

    specials: list[SpecialPoint] = []
    if closed:
        ends = (EndReason.CLOSED, EndReason.CLOSED)
        specials.append(point(0, PointKind.ENDPOINT, EndReason.CLOSED.message, False, EndReason.CLOSED))
    else:
        end_rows = (0, last)
        reasons = tuple(
            _end_reason(kinds[r], float(values[r]), states[r], bounds, size, run.points[r], settings) for r in end_rows
        )
        ends = (reasons[0], reasons[1])
    for row in range(len(kinds)):
        kind = kinds[row]
        if not closed and row in (0, last):
            reason = ends[0] if row == 0 else ends[1]
            # A start placed on a bound is exactly there; AUTO's own end rows carry its
            # location flag.
            on_bound = reason is EndReason.PARAMETER_BOUND and min(abs(values[row] - b) for b in bounds) == 0.0
            specials.append(point(row, PointKind.ENDPOINT, reason.message, run.located[row] or on_bound, reason))
            continue
        mapped = {"LP": PointKind.FOLD, "HB": PointKind.HOPF, "BP": PointKind.BRANCH}.get(kind)
        if mapped is None:
            continue  # regular rows, and AUTO's EP at the start of a run
        # (A fold or branch point at zero amplitude cannot be interior: the run was cut
        # there by _cut_at_zero_amplitude and it is an end point.)
        lo, hi = row - 1, row + 1
        if mapped is PointKind.FOLD:
            side = "increases" if max(values[lo], values[hi]) <= values[row] else "decreases"
            meaning = _meaning(
                mapped, problem.parameter.name, float(values[row]), int(unstable[lo]), int(unstable[hi]), side
            )
        else:
            below, above = (lo, hi) if values[lo] <= values[hi] else (hi, lo)
            meaning = _meaning(mapped, problem.parameter.name, float(values[row]), int(unstable[below]),
                               int(unstable[above]), "increases")
        specials.append(point(row, mapped, meaning, run.located[row]))
    return Branch(
        parameter=problem.parameter.name, values=values, states=states, eigenvalues=eigenvalues, stable=stable,
        unstable_count=unstable, special_points=tuple(specials), ends=ends,
    )


def truncate(half: HalfBranch, cut: int) -> HalfBranch:
    """The run up to (excluding) the row where it came back to its start."""
    return HalfBranch(
        values=half.values[:cut], states=half.states[:cut], stable=half.stable[:cut],
        eigenvalues=half.eigenvalues[:cut], kinds=half.kinds[:cut], located=half.located[:cut],
        points=half.points[:cut],
    )
