"""Result types of the continuation engine: branches, special points, two-parameter curves.

These types are shared by the continuation engine (:mod:`analysis.continuation`), the
bifurcation detector (:mod:`analysis.bifurcation`), the two-parameter continuation
(:mod:`analysis.two_parameter`), a second engine (AUTO-07p) and the report writer; they
hold plain arrays and numbers only, so a result can be serialised with :meth:`to_json`
(non-finite numbers as the strings of :func:`crystalbox.records.json_number`).

State vectors are ordered ``(R0, ..., R_{N-1}, psi1, ..., psi_{N-1})`` as in
:class:`analysis.averaging.AveragedSystem`; phases along a branch are continuous (not
wrapped), so a branch that closes modulo 2π may end at a phase shifted by 2π.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox.records import json_number


def wrap_phase(phase):
    """A phase, or an array of phases, in (−π, π] (within 1e-12 of −π counts as π)."""
    wrapped = np.remainder(np.asarray(phase, dtype=float) + math.pi, 2.0 * math.pi) - math.pi
    wrapped = np.where(wrapped <= -math.pi + 1e-12, math.pi, wrapped)
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def wrapped(state: Sequence[float], phases: Sequence[int]) -> list[float]:
    """``state`` with the components at ``phases`` wrapped into (−π, π] (non-finite ones kept)."""
    out = [float(s) for s in state]
    for i in phases:
        if math.isfinite(out[i]):
            out[i] = wrap_phase(out[i])
    return out


class PointKind(enum.StrEnum):
    """Kind of a special point on a branch."""

    FOLD = "fold"  # limit point: the parameter turns along the branch, det(F_x) = 0
    HOPF = "hopf"  # a complex-conjugate pair crosses the imaginary axis
    BRANCH = "branch"  # det(F_x) = 0 without a parameter turn: several branches cross
    ENDPOINT = "endpoint"  # where a branch stops; the reason is in SpecialPoint.end_reason
    # Points of periodic orbits (analysis.cycles for the averaged system, analysis.orbits
    # for the full one), reported beside those of the equilibria:
    CYCLE_END = "cycle_end"  # a libration cycle turns into a rotation (an amplitude reaches 0) or its period diverges
    CYCLE_FOLD = "cycle_fold"  # a fold of cycles: a Floquet multiplier through +1
    TORUS = "torus"  # Neimark–Sacker: a complex pair of multipliers through the unit circle
    PERIOD_DOUBLING = "period_doubling"  # a multiplier through −1


class EndReason(enum.StrEnum):
    """Why a branch stops."""

    PARAMETER_BOUND = "parameter_bound"
    CLOSED = "closed"  # the branch returned to its start (isola / closed loop)
    # An amplitude reached 0: polar coordinates are singular there; the locked state is
    # born from / dies into the trivial state. Not a fold.
    ZERO_AMPLITUDE = "zero_amplitude"
    MAX_STEPS = "max_steps"
    CORRECTOR_FAILED = "corrector_failed"  # Newton failed at the minimum step

    @property
    def message(self) -> str:
        """A readable sentence for reports."""
        return _END_MESSAGES[self]


_END_MESSAGES = {
    EndReason.PARAMETER_BOUND: "parameter bound reached",
    EndReason.CLOSED: "the branch closed on itself (closed loop / isola)",
    EndReason.ZERO_AMPLITUDE: (
        "an amplitude reached zero: the locked state is born from (or dies into) the trivial state"
    ),
    EndReason.MAX_STEPS: "step budget exhausted: increase max_steps",
    EndReason.CORRECTOR_FAILED: "Newton corrector failed at the minimum step: decrease min_step or loosen tolerance",
}


@dataclass(frozen=True, slots=True, kw_only=True)
class SpecialPoint:
    """A detected bifurcation or end point on a branch.

    Attributes
    ----------
    kind
        Fold, Hopf, branch point or end point.
    parameter
        Name of the continuation parameter (``"k"``, ``"c2"``, ``"gamma"``, ...).
    value
        The parameter's value at the point.
    state
        ``(R0..R_{N-1}, psi1..psi_{N-1})`` at the point.
    located
        True when located by bisection / Newton on the augmented system to 1e-8 in the
        parameter; False when only bracketed.
    bracket
        Parameter values of the two branch points around it.
    residual
        Max-norm of F (and of the augmented system's extra equation) at the point.
    eigenvalues
        Eigenvalues of the Jacobian at the point, by decreasing real part.
    branch
        Index into :attr:`ContinuationResult.branches`.
    meaning
        A sentence in terms of stability change.
    end_reason
        For end points only.
    engine
        ``"crystalbox"`` or ``"auto07p"``.
    lyapunov, criticality
        For Hopf points: the first Lyapunov coefficient l1 (:mod:`analysis.lyapunov`) and
        ``"super"`` (l1 < 0: a stable cycle is born on the side where the equilibrium is
        unstable), ``"sub"`` (l1 > 0: an unstable cycle on the stable side) or
        ``"degenerate"``; None elsewhere or where it was not computed.
    """

    kind: PointKind
    parameter: str
    value: float
    state: tuple[float, ...]
    located: bool
    bracket: tuple[float, float]
    residual: float
    eigenvalues: tuple[complex, ...]
    branch: int
    meaning: str
    end_reason: EndReason | None = None
    engine: str = "crystalbox"
    lyapunov: float | None = None
    criticality: str | None = None

    def to_json(self, phases: Sequence[int] = ()) -> dict:
        """Plain-JSON form (keys ``kind``, ``param``, ``state``, ``located`` are a fixed contract).

        The state components at the indices ``phases`` are wrapped into (−π, π].
        """
        return {
            "kind": str(self.kind),
            "param": json_number(self.value),
            "state": [json_number(s) for s in wrapped(self.state, phases)],
            "located": bool(self.located),
            "bracket": [json_number(b) for b in self.bracket],
            "residual": json_number(self.residual),
            "eigenvalues": [[json_number(complex(e).real), json_number(complex(e).imag)] for e in self.eigenvalues],
            "branch": int(self.branch),
            "meaning": self.meaning,
            "end_reason": None if self.end_reason is None else str(self.end_reason),
            "engine": self.engine,
            "lyapunov": None if self.lyapunov is None else json_number(self.lyapunov),
            "criticality": self.criticality,
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Branch:
    """One continued branch of equilibria, stored as arrays ordered along the branch.

    Attributes
    ----------
    parameter
        Name of the continuation parameter.
    values
        ``(n,)`` parameter along the branch.
    states
        ``(n, d)`` states along the branch.
    eigenvalues
        ``(n, d)`` complex, each row sorted by decreasing real part.
    stable
        ``(n,)`` bool: every real part negative.
    unstable_count
        ``(n,)`` int: eigenvalues with positive real part.
    special_points
        Detected points on this branch, in branch order (end points included).
    ends
        Why the branch stops at its first and at its last point.
    """

    parameter: str
    values: np.ndarray
    states: np.ndarray
    eigenvalues: np.ndarray
    stable: np.ndarray
    unstable_count: np.ndarray
    special_points: tuple[SpecialPoint, ...]
    ends: tuple[EndReason, EndReason]

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def to_json(self, phases: Sequence[int] = ()) -> dict:
        """Plain-JSON form (keys ``param``, ``states``, ``stable`` are a fixed contract).

        The state columns at the indices ``phases`` are wrapped into (−π, π].
        """
        return {
            "parameter": self.parameter,
            "param": [json_number(v) for v in self.values],
            "states": [[json_number(s) for s in wrapped(row, phases)] for row in self.states],
            "stable": [bool(s) for s in self.stable],
            "unstable_count": [int(u) for u in self.unstable_count],
            "ends": [str(e) for e in self.ends],
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ContinuationResult:
    """All branches found in one parameter, with their special points.

    Attributes
    ----------
    parameter
        Name of the continuation parameter.
    bounds
        ``(low, high)`` parameter interval.
    state_names
        Names of the state components, e.g. ``("R0", "R1", "psi1")``.
    fixed
        The other parameter values used.
    branches
        The branches; :attr:`SpecialPoint.branch` indexes into this.
    engine
        ``"crystalbox"`` or ``"auto07p"``.
    """

    parameter: str
    bounds: tuple[float, float]
    state_names: tuple[str, ...]
    fixed: dict[str, float]
    branches: tuple[Branch, ...]
    engine: str = "crystalbox"

    @property
    def special_points(self) -> tuple[SpecialPoint, ...]:
        """Special points of all branches, ordered by parameter value."""
        points = [p for b in self.branches for p in b.special_points]
        return tuple(sorted(points, key=lambda p: (p.value, p.branch, str(p.kind))))

    @property
    def phase_columns(self) -> tuple[int, ...]:
        """Indices of the phase differences ``psi<j>`` among the state components."""
        return tuple(i for i, name in enumerate(self.state_names) if name.startswith("psi"))

    def to_json(self) -> dict:
        """Plain-JSON form: ``parameter, bounds, state_names, fixed, engine, branches, special_points``.

        Phases are wrapped into (−π, π] (along :attr:`branches` they are continuous).
        """
        phases = self.phase_columns
        return {
            "parameter": self.parameter,
            "bounds": [json_number(self.bounds[0]), json_number(self.bounds[1])],
            "state_names": list(self.state_names),
            "fixed": {k: json_number(v) for k, v in self.fixed.items()},
            "engine": self.engine,
            "branches": [b.to_json(phases) for b in self.branches],
            "special_points": [p.to_json(phases) for p in self.special_points],
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Curve:
    """Two-parameter continuation of a fold or Hopf point.

    Attributes
    ----------
    kind
        FOLD or HOPF.
    parameters
        The two parameter names, e.g. ``("c2", "k")``; columns of :attr:`values`.
    values
        ``(n, 2)`` parameter pairs along the curve.
    states
        ``(n, d)`` states along the curve.
    ends
        Why the curve stops at its first and at its last point.
    """

    kind: PointKind
    parameters: tuple[str, str]
    values: np.ndarray
    states: np.ndarray
    ends: tuple[EndReason, EndReason]

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def to_json(self) -> dict:
        """Plain-JSON form."""
        return {
            "kind": str(self.kind),
            "parameters": list(self.parameters),
            "values": [[json_number(v) for v in row] for row in self.values],
            "states": [[json_number(s) for s in row] for row in self.states],
            "ends": [str(e) for e in self.ends],
        }
