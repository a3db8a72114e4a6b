"""Continuation of the full system's periodic orbit in a parameter, with its Floquet multipliers.

:mod:`analysis.floquet` finds the synchronised periodic orbit of the full (non-averaged)
network at one parameter value. This module follows that orbit as the parameter moves,
and locates where it loses or gains stability: the true edges of synchronisation of the
full system, which first-order averaging misses for laws whose average vanishes (cos ẋᵢ)
or whose gains are of order one.

Method (Seydel, *Practical Bifurcation and Stability Analysis*, 3rd ed., §4.2 and §7.4–7.6;
Kuznetsov, *Elements of Applied Bifurcation Theory*, 3rd ed., §10.3):

* Unknowns ``z = (y0, T, p / scale)``: the orbit's point on the Poincaré section
  Σ = {ẋ_s = 0} of :func:`analysis.floquet.floquet`, the period and the parameter scaled
  by the width of the interval (as :mod:`analysis.arclength` scales it), so that one unit
  of arclength crosses the whole interval.
* Equations: ``φ_T(y0; p) − y0 = 0``, the phase condition ``y0[n + s] = 0`` and Keller's
  arclength equation ``τ · (z − z_k) = Δs``; the bordered Jacobian is

      [ M − I   f(φ_T)   scale·∂φ_T/∂p ]
      [ e_sᵀ      0            0       ]

  with the monodromy ``M`` from the variational equations
  (:func:`analysis.floquet.flow_with_monodromy`) and ``∂φ_T/∂p`` by a central difference
  of two plain integrations at ``p ± h`` (the law's derivative in its parameter is not
  compiled anywhere, and two 2N-dimensional integrations cost less than one more
  variational one; with ``h = parameter_step · scale`` and DOP853 at ``rtol`` the
  derivative is accurate to about ``rtol / parameter_step``, plenty for a Newton
  direction and a tangent).
* Predictor along the tangent (the null vector of the bordered Jacobian, from the last
  Newton iteration: its monodromy and ``∂φ_T/∂p`` are those of the converged point, so the
  tangent and the multipliers cost no extra integration); Newton corrector; the step is
  halved on failure (no convergence, a jump larger than ``max_jump`` steps, a tangent
  turning by more than ``max_turn``) down to ``min_step`` and grown after easy
  corrections. The problem and law at each value come from
  :func:`analysis.parameters.apply_parameter` and :func:`analysis.floquet.closed_loop`
  (rebuilt per value: about 2 ms, no cache needed).
* At every point: the multipliers (eigenvalues of ``M``, classified by
  :func:`analysis.floquet.classify_multipliers`), the amplitudes of each ``x_j`` (one
  more plain integration over the period) and the frequency ``2π / T``.
* Test functions between consecutive points (Kuznetsov §10.3.2): the parameter
  component of the tangent (``cycle_fold``: a real multiplier through +1, the branch
  turns), ``det(M + I)`` (``period_doubling``: a real multiplier through −1) and
  ``|μ| − 1`` of the largest non-trivial complex pair (``torus``: Neimark–Sacker). A
  sign change is located by the Illinois variant of regula falsi on the arclength from
  the earlier point, each trial point corrected onto the branch, until the parameter is
  known to ``location_tolerance`` (relative).

Each direction ends at a bound, on the step budget, when the orbit collapses (its
largest amplitude below ``amplitude_floor``), when the period exceeds ``max_period_ratio``
times the start's, or when the corrector fails at ``min_step`` (:class:`OrbitEnd`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from crystalbox import ConfigError, ControlLaw, Problem
from crystalbox.records import json_number

from .arclength import PseudoArclength, check_arclength_steps
from .equilibria import Stability
from .floquet import (
    ClosedLoop,
    FloquetResult,
    FloquetSettings,
    Blowup,
    classify_multipliers,
    closed_loop,
    floquet,
    flow,
    flow_with_monodromy,
)
from .parameters import apply_parameter, nominal_value, parameter_names



class OrbitEnd(enum.StrEnum):
    """Why one direction of an orbit branch ended."""

    BOUNDS = "bounds"
    MAX_STEPS = "max_steps"
    COLLAPSED = "collapsed"
    PERIOD_DIVERGED = "period_diverged"
    CORRECTOR_FAILED = "corrector_failed"
    NO_START = "no_start"


class OrbitPointKind(enum.StrEnum):
    """Kinds of special points on an orbit branch."""

    CYCLE_FOLD = "cycle_fold"
    PERIOD_DOUBLING = "period_doubling"
    TORUS = "torus"


@dataclass(frozen=True, slots=True, kw_only=True)
class OrbitSettings:
    """Settings of :func:`continue_orbit`; immutable and validated.

    Parameters
    ----------
    start
        Settings of the :func:`analysis.floquet.floquet` call that finds the first orbit
        (when no ``start`` is passed), and the state bound of every integration.
    rtol, atol
        DOP853 tolerances of the integrations along the branch.
    newton_tolerance
        A point is on the branch when ``‖φ_T(y0) − y0‖∞ ≤ newton_tolerance · max(1, ‖y0‖∞)``
        and the phase and arclength equations hold to ``newton_tolerance``.
    max_iterations
        Newton iterations per correction.
    easy_iterations
        A correction that converges within this many iterations grows the next step.
    step, min_step, max_step
        Initial, smallest and largest arclength step in the scaled unknowns (the
        parameter interval has width 1 in these units).
    growth
        Factor on the step after an easy correction.
    max_steps
        Accepted steps per direction.
    max_turn
        Largest angle (radians) between successive tangents; a larger turn fails the
        step, which keeps the corrector from jumping to another branch.
    parameter_step
        ``h / scale`` of the central difference for ``∂φ_T/∂p``.
    amplitude_floor
        The orbit has collapsed when its largest amplitude falls below this.
    max_period_ratio
        The period has diverged when it exceeds this times the start's period.
    stability_tolerance
        Multipliers with ``|1 − |μ|| ≤`` this count as neutral.
    locate
        Locate the special points (else they are only bracketed between two points).
    location_tolerance
        Relative accuracy in the parameter of a located point.
    max_location_iterations
        Regula-falsi iterations per special point.
    """

    start: FloquetSettings = FloquetSettings()
    rtol: float = 1e-11
    atol: float = 1e-12
    newton_tolerance: float = 1e-9
    max_iterations: int = 8
    easy_iterations: int = 3
    step: float = 0.05
    min_step: float = 1e-4
    max_step: float = 0.2
    growth: float = 1.5
    max_steps: int = 100
    max_turn: float = 0.5
    parameter_step: float = 1e-4
    amplitude_floor: float = 1e-3
    max_period_ratio: float = 10.0
    stability_tolerance: float = 1e-6
    locate: bool = True
    location_tolerance: float = 1e-6
    max_location_iterations: int = 30

    def __post_init__(self) -> None:
        if not isinstance(self.start, FloquetSettings):
            raise ValueError(f"OrbitSettings.start must be a FloquetSettings, got {type(self.start).__name__}")
        for name in ("rtol", "atol", "newton_tolerance", "parameter_step", "amplitude_floor", "stability_tolerance",
                     "location_tolerance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"OrbitSettings.{name} must be a positive number, got {value}")
        check_arclength_steps(self)
        if not (math.isfinite(self.max_step) and self.max_step <= 1):
            raise ValueError(f"OrbitSettings.max_step must be at most 1 (the whole interval), got {self.max_step}")
        if not (math.isfinite(self.max_period_ratio) and self.max_period_ratio > 1):
            raise ValueError(f"OrbitSettings.max_period_ratio must be > 1, got {self.max_period_ratio}")
        if not self.parameter_step < 0.1:
            raise ValueError(f"OrbitSettings.parameter_step must be below 0.1, got {self.parameter_step}")
        for name, minimum in (("max_iterations", 2), ("easy_iterations", 1), ("max_location_iterations", 1)):
            if getattr(self, name) < minimum:
                raise ValueError(f"OrbitSettings.{name} must be >= {minimum}, got {getattr(self, name)}")

    @property
    def shooting(self) -> FloquetSettings:
        """The integration tolerances of the branch as a FloquetSettings (for flow_with_monodromy)."""
        return FloquetSettings(rtol=self.rtol, atol=self.atol, max_abs_state=self.start.max_abs_state)


@dataclass(frozen=True, slots=True, kw_only=True)
class OrbitPoint:
    """One periodic orbit on a branch.

    Parameters
    ----------
    value
        The parameter value.
    period, frequency
        ``T`` and ``2π / T``.
    multipliers
        Eigenvalues of the monodromy matrix by decreasing modulus.
    trivial_index
        Position of the trivial multiplier (closest to 1) in ``multipliers``.
    stability
        STABLE when every non-trivial ``|μ| < 1 − tol``, UNSTABLE when one is above
        ``1 + tol``, NEUTRAL otherwise.
    amplitudes
        Half of max − min of each ``x_j`` over one period.
    start
        The orbit's point on the section, ``(x, ẋ)``.
    """

    value: float
    period: float
    frequency: float
    multipliers: tuple[complex, ...]
    trivial_index: int
    stability: Stability
    amplitudes: tuple[float, ...]
    start: tuple[float, ...]

    @property
    def stable(self) -> bool:
        return self.stability is Stability.STABLE

    @property
    def nontrivial_multipliers(self) -> tuple[complex, ...]:
        return self.multipliers[: self.trivial_index] + self.multipliers[self.trivial_index + 1 :]

    def to_json(self) -> dict:
        number = json_number
        return {
            "value": number(self.value),
            "period": number(self.period),
            "frequency": number(self.frequency),
            "multipliers": [[number(m.real), number(m.imag)] for m in self.multipliers],
            "moduli": [number(abs(m)) for m in self.multipliers],
            "trivial_index": self.trivial_index,
            "stability": self.stability.value,
            "stable": self.stable,
            "amplitudes": [number(a) for a in self.amplitudes],
            "start": [number(v) for v in self.start],
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class OrbitSpecialPoint:
    """A point where the orbit loses or gains stability.

    Parameters
    ----------
    kind
        ``cycle_fold``, ``period_doubling`` or ``torus``.
    value, period
        Where it is (located, or the nearer end of the bracket when not located).
    multipliers
        The multipliers there, by decreasing modulus.
    rotation
        For a torus, ``arg μ`` of the critical pair in (0, π): the new frequency of the
        modulation is ``rotation / period`` (NaN for the other kinds).
    located
        Whether the test function was driven to the tolerance.
    bracket
        The parameter values of the two branch points around it, in increasing order (at
        a fold of cycles the located value lies beyond both: the parameter turns there).
    meaning
        What changes there, for the report.
    """

    kind: OrbitPointKind
    value: float
    period: float
    multipliers: tuple[complex, ...]
    rotation: float
    located: bool
    bracket: tuple[float, float]
    meaning: str

    @property
    def modulation_frequency(self) -> float:
        """``rotation / period``: the frequency of the torus's slow modulation (NaN unless a torus)."""
        return self.rotation / self.period

    def to_json(self) -> dict:
        number = json_number
        return {
            "kind": self.kind.value,
            "value": number(self.value),
            "period": number(self.period),
            "multipliers": [[number(m.real), number(m.imag)] for m in self.multipliers],
            "moduli": [number(abs(m)) for m in self.multipliers],
            "rotation": number(self.rotation),
            "modulation_frequency": number(self.modulation_frequency),
            "located": self.located,
            "bracket": [number(b) for b in self.bracket],
            "meaning": self.meaning,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class OrbitBranch:
    """A continued branch of periodic orbits of the full system.

    Parameters
    ----------
    parameter, bounds
        The continuation parameter and its interval.
    points
        The orbits in arclength order: the side that leaves the start with decreasing
        parameter (from its far end), the start, the side that leaves it increasing (after
        a fold of cycles a side turns back).
    special_points
        Folds of cycles, period doublings and tori, in arclength order.
    ends
        How those two sides ended (:class:`OrbitEnd` values).
    message
        A sentence for the report (the reason when there are no points).
    section
        The oscillator whose section Σ = {ẋ_s = 0} the orbits start on (−1 without start).
    """

    parameter: str
    bounds: tuple[float, float]
    points: tuple[OrbitPoint, ...]
    special_points: tuple[OrbitSpecialPoint, ...]
    ends: tuple[str, str]
    message: str
    section: int

    def to_json(self) -> dict:
        return {
            "parameter": self.parameter,
            "bounds": [json_number(b) for b in self.bounds],
            "points": [p.to_json() for p in self.points],
            "special_points": [s.to_json() for s in self.special_points],
            "ends": list(self.ends),
            "message": self.message,
            "section": self.section,
        }


# ------------------------------------------------------------------------------ internals


@dataclass(frozen=True, slots=True, eq=False)
class _Family:
    """The closed loop at each value of the parameter (problem and law fixed)."""

    problem: Problem
    law: ControlLaw
    name: str

    def loop(self, value: float) -> ClosedLoop:
        problem, law = apply_parameter(self.problem, self.law, self.name, value)
        return closed_loop(problem, law)


@dataclass(frozen=True, slots=True, eq=False)
class _OnBranch:
    """A corrected point with what the last Newton iteration computed there."""

    z: np.ndarray
    monodromy: np.ndarray
    jacobian: np.ndarray  # the bordered (2N+1) × (2N+2) Jacobian without the arclength row
    iterations: int


@dataclass(frozen=True, slots=True, eq=False)
class _Analysed:
    """A branch point with its tangent, multipliers and test functions."""

    z: np.ndarray
    tangent: np.ndarray
    monodromy: np.ndarray
    multipliers: tuple[complex, ...]
    trivial: int
    stability: Stability

    @property
    def fold_test(self) -> float:
        return float(self.tangent[-1])

    @property
    def doubling_test(self) -> float:
        return float(np.linalg.det(self.monodromy + np.eye(len(self.monodromy))))

    @property
    def torus_pair(self) -> complex | None:
        """The non-trivial complex multiplier with the largest modulus (upper half plane), or None."""
        pairs = [m for i, m in enumerate(self.multipliers) if i != self.trivial and m.imag > 1e-9 * max(1.0, abs(m))]
        return max(pairs, key=abs, default=None)

    @property
    def torus_test(self) -> float | None:
        pair = self.torus_pair
        return None if pair is None else abs(pair) - 1.0


class _Tracer:
    """Newton correction, tangents and test functions of one branch (one problem, law, section)."""

    def __init__(self, family: _Family, section: int, size: int, scale: float, settings: OrbitSettings,
                 period_limit: float) -> None:
        self.family = family
        self.section = section
        self.size = size
        self.scale = scale
        self.settings = settings
        self.shooting = settings.shooting
        self.period_limit = period_limit
        self.border = np.zeros(2 * size + 2)
        self.border[size + section] = 1.0

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, float, float]:
        d = 2 * self.size
        return z[:d], float(z[d]), float(z[d + 1] * self.scale)

    def _flow(self, loop: ClosedLoop, y0: np.ndarray, period: float) -> np.ndarray | None:
        solution = flow(loop, y0, period, rtol=self.settings.rtol, atol=self.settings.atol,
                        limit=self.settings.start.max_abs_state)
        return None if solution is None else solution.y[:, -1]

    def evaluate(self, z: np.ndarray):
        """``(φ_T(y0) − y0, monodromy, bordered Jacobian)`` at z, or None if an integration failed."""
        y0, period, value = self.unpack(z)
        h = self.settings.parameter_step * self.scale
        try:
            loop = self.family.loop(value)
            flowed = flow_with_monodromy(loop, y0, period, self.shooting)
            if flowed is None:
                return None
            end, monodromy = flowed
            plus = self._flow(self.family.loop(value + h), y0, period)
            minus = self._flow(self.family.loop(value - h), y0, period)
            if plus is None or minus is None:
                return None
            field_end = loop.rhs(end)
        except (Blowup, ConfigError):
            return None
        d = 2 * self.size
        jacobian = np.zeros((d + 1, d + 2))
        jacobian[:d, :d] = monodromy - np.eye(d)
        jacobian[:d, d] = field_end
        jacobian[:d, d + 1] = self.scale * (plus - minus) / (2.0 * h)
        jacobian[d] = self.border
        return end - y0, monodromy, jacobian

    def correct(self, start: np.ndarray, row: np.ndarray, target: float, max_change: float) -> _OnBranch | None:
        """Newton on the orbit equations bordered by ``row · z = target``; None on failure."""
        settings = self.settings
        d = 2 * self.size
        z = np.array(start, dtype=float)
        for iteration in range(1, settings.max_iterations + 1):
            y0, period, _ = self.unpack(z)
            if not (np.all(np.isfinite(z)) and 0 < period < 2.0 * self.period_limit):
                return None
            evaluated = self.evaluate(z)
            if evaluated is None:
                return None
            mismatch, monodromy, jacobian = evaluated
            residual = np.concatenate((mismatch, [z[self.size + self.section], row @ z - target]))
            scale = max(1.0, float(np.max(np.abs(y0))))
            if (float(np.max(np.abs(mismatch))) <= settings.newton_tolerance * scale
                    and float(np.max(np.abs(residual[d:]))) <= settings.newton_tolerance):
                return _OnBranch(z=z, monodromy=monodromy, jacobian=jacobian, iterations=iteration)
            try:
                step = np.linalg.solve(np.vstack((jacobian, row)), -residual)
            except np.linalg.LinAlgError:
                return None
            z = z + step
            if float(np.linalg.norm(z - start)) > max_change:
                return None
        return None

    def analyse(self, point: _OnBranch, previous: np.ndarray | None) -> _Analysed:
        tangent = PseudoArclength().tangent(point.jacobian, previous)
        ordered, trivial, _, stability = classify_multipliers(np.linalg.eigvals(point.monodromy),
                                                              self.settings.stability_tolerance)
        return _Analysed(z=point.z, tangent=tangent, monodromy=point.monodromy, multipliers=ordered,
                         trivial=trivial, stability=stability)

    def orbit_point(self, point: _Analysed) -> OrbitPoint | None:
        """The public point, with the amplitudes from one more integration over the period."""
        y0, period, value = self.unpack(point.z)
        n = self.size
        try:
            loop = self.family.loop(value)
            solution = flow(loop, y0, period, rtol=self.settings.rtol, atol=self.settings.atol,
                            limit=self.settings.start.max_abs_state, samples=200)
        except ConfigError:
            return None
        if solution is None:
            return None
        positions = solution.y[:n]
        amplitudes = tuple(float(a) for a in 0.5 * (positions.max(axis=1) - positions.min(axis=1)))
        return OrbitPoint(value=value, period=period, frequency=2.0 * math.pi / period, multipliers=point.multipliers,
                          trivial_index=point.trivial, stability=point.stability, amplitudes=amplitudes,
                          start=tuple(float(v) for v in y0))


_MEANINGS = {
    OrbitPointKind.CYCLE_FOLD: (
        "fold of cycles at {name} = {value:.8g}: the orbit turns back in {name} (a real multiplier passes "
        "through +1); {pair} meet and vanish, so on one side of it neither exists"
    ),
    OrbitPointKind.PERIOD_DOUBLING: (
        "period doubling at {name} = {value:.8g}: a real multiplier passes through -1; the orbit {change} "
        "and an orbit of twice the period branches off"
    ),
    OrbitPointKind.TORUS: (
        "Neimark-Sacker (torus) point at {name} = {value:.8g}: a complex pair of multipliers crosses |mu| = 1 "
        "at arg mu = {rotation:.6g}; the orbit {change} and an invariant torus branches off, on which the "
        "amplitudes and the phase difference are modulated at frequency {modulation:.6g}"
    ),
}


def _change(before: _Analysed, after: _Analysed, name: str) -> str:
    """Which way stability changes, in the direction of increasing parameter."""
    low, high = sorted((before, after), key=lambda a: a.z[-1])
    if low.stability is Stability.STABLE and high.stability is not Stability.STABLE:
        return f"loses stability as {name} increases"
    if high.stability is Stability.STABLE and low.stability is not Stability.STABLE:
        return f"loses stability as {name} decreases"
    return "changes its number of unstable multipliers (it stays unstable)"


def _pair(before: _Analysed, after: _Analysed) -> str:
    """What meets at a fold of cycles."""
    if Stability.STABLE in (before.stability, after.stability):
        return "the stable synchronised orbit and an unstable one"
    return "two unstable orbits"


def _tests(point: _Analysed) -> dict[OrbitPointKind, float | None]:
    return {
        OrbitPointKind.CYCLE_FOLD: point.fold_test,
        OrbitPointKind.PERIOD_DOUBLING: point.doubling_test,
        OrbitPointKind.TORUS: point.torus_test,
    }


def _locate(tracer: _Tracer, kind: OrbitPointKind, before: _Analysed, after: _Analysed, step: float,
            name: str) -> OrbitSpecialPoint:
    """Regula falsi (Illinois) on the arclength from ``before`` for the sign change of ``kind``'s test."""
    settings = tracer.settings
    scale = tracer.scale
    low_s, high_s = 0.0, step
    low_f, high_f = _tests(before)[kind], _tests(after)[kind]
    best, best_f = (before, low_f) if abs(low_f) <= abs(high_f) else (after, high_f)
    located = False
    side = 0
    for _ in range(settings.max_location_iterations if settings.locate else 0):
        s = high_s - high_f * (high_s - low_s) / (high_f - low_f)
        if not low_s < s < high_s:
            s = 0.5 * (low_s + high_s)
        predicted = before.z + s * before.tangent
        corrected = tracer.correct(predicted, before.tangent, float(before.tangent @ predicted), max_change=2.0 * step)
        trial = None if corrected is None else tracer.analyse(corrected, before.tangent)
        value = None if trial is None else _tests(trial)[kind]
        if value is None:
            break
        if abs(value) < abs(best_f):
            best, best_f = trial, value
        if value == 0.0:
            located = True
            break
        if (value > 0) == (low_f > 0):
            low_s, low_f = s, value
            if side == -1:
                high_f *= 0.5
            side = -1
        else:
            high_s, high_f = s, value
            if side == 1:
                low_f *= 0.5
            side = 1
        # |dp/ds| <= 1 (unit tangent), so an arclength bracket of width w bounds the
        # parameter's error by w·scale, also at a fold where p(s) is flat.
        if abs(high_s - low_s) * scale <= settings.location_tolerance * max(abs(float(trial.z[-1]) * scale),
                                                                           1e-3 * scale):
            located = True
            break
    y0, period, value = tracer.unpack(best.z)
    rotation = math.nan
    modulation = math.nan
    if kind is OrbitPointKind.TORUS:
        pair = best.torus_pair
        if pair is not None:
            rotation = math.atan2(pair.imag, pair.real)
            modulation = rotation / period
    meaning = _MEANINGS[kind].format(name=name, value=value, change=_change(before, after, name), pair=_pair(before, after),
                                     rotation=rotation,
                                     modulation=modulation)
    bracket = tuple(sorted((float(before.z[-1] * scale), float(after.z[-1] * scale))))
    return OrbitSpecialPoint(kind=kind, value=value, period=period, multipliers=best.multipliers, rotation=rotation,
                             located=located, bracket=bracket, meaning=meaning)


def _detect(tracer: _Tracer, before: _Analysed, after: _Analysed, step: float, name: str) -> list[OrbitSpecialPoint]:
    found = []
    old, new = _tests(before), _tests(after)
    for kind in OrbitPointKind:
        a, b = old[kind], new[kind]
        if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)):
            continue
        if (a > 0) != (b > 0) and a != 0:
            found.append(_locate(tracer, kind, before, after, step, name))
    return found


def _to_bound(tracer: _Tracer, before: _Analysed, after: _Analysed, bound: float) -> _Analysed | None:
    """The branch point at the parameter value ``bound`` between two points (natural parameter)."""
    q = bound / tracer.scale
    weight = (q - before.z[-1]) / (after.z[-1] - before.z[-1])
    guess = before.z + weight * (after.z - before.z)
    row = np.zeros_like(guess)
    row[-1] = 1.0
    corrected = tracer.correct(guess, row, q, max_change=2.0 * float(np.linalg.norm(after.z - before.z)) + 1e-12)
    return None if corrected is None else tracer.analyse(corrected, before.tangent)


def _side(tracer: _Tracer, first: _Analysed, bounds: tuple[float, float], period_limit: float, name: str):
    """Continue from ``first`` along its tangent; ``(points, special points, end)``."""
    settings = tracer.settings
    low, high = bounds
    points: list[OrbitPoint] = []
    specials: list[OrbitSpecialPoint] = []
    current = first
    step = settings.step
    value = float(first.z[-1] * tracer.scale)
    if (value <= low and first.tangent[-1] < 0) or (value >= high and first.tangent[-1] > 0):
        return points, specials, OrbitEnd.BOUNDS  # the start is on the bound this side leaves by
    for _ in range(settings.max_steps):
        while True:
            predicted = current.z + step * current.tangent
            corrected = tracer.correct(predicted, current.tangent, float(current.tangent @ predicted),
                                       max_change=3.0 * step)
            candidate = None if corrected is None else tracer.analyse(corrected, current.tangent)
            if candidate is not None and float(np.clip(candidate.tangent @ current.tangent, -1, 1)) >= \
                    math.cos(settings.max_turn):
                break
            step *= 0.5
            if step < settings.min_step:
                return points, specials, OrbitEnd.CORRECTOR_FAILED
        value = float(candidate.z[-1] * tracer.scale)
        outside = value < low or value > high
        if outside:
            bounded = _to_bound(tracer, current, candidate, low if value < low else high)
            if bounded is None:  # no orbit corrected onto the bound: end at the last point inside
                return points, specials, OrbitEnd.BOUNDS
            candidate = bounded
        taken = float(current.tangent @ (candidate.z - current.z))
        specials.extend(_detect(tracer, current, candidate, taken, name))
        point = tracer.orbit_point(candidate)
        if point is None:
            return points, specials, OrbitEnd.CORRECTOR_FAILED
        points.append(point)
        if outside:
            return points, specials, OrbitEnd.BOUNDS
        if max(point.amplitudes) < settings.amplitude_floor:
            return points, specials, OrbitEnd.COLLAPSED
        if point.period > period_limit:
            return points, specials, OrbitEnd.PERIOD_DIVERGED
        if corrected.iterations <= settings.easy_iterations:
            step = min(step * settings.growth, settings.max_step)
        current = candidate
    return points, specials, OrbitEnd.MAX_STEPS


def _empty(name: str, bounds: tuple[float, float], message: str, section: int = -1) -> OrbitBranch:
    return OrbitBranch(parameter=name, bounds=bounds, points=(), special_points=(),
                       ends=(OrbitEnd.NO_START, OrbitEnd.NO_START), message=message, section=section)


def continue_orbit(
    problem: Problem,
    law: ControlLaw,
    parameter: str,
    bounds: tuple[float, float],
    settings: OrbitSettings = OrbitSettings(),
    *,
    start: FloquetResult | None = None,
) -> OrbitBranch:
    """Continue the full system's periodic orbit in a parameter and locate its stability changes.

    Parameters
    ----------
    problem, law
        The problem and law at the nominal value of the parameter (the law's constant, γ = 1,
        the problem's coupling or detuning).
    parameter
        One of :func:`analysis.parameters.parameter_names` (``"k"``, ``"gamma"``, ``"c"``, ...).
    bounds
        ``(low, high)`` containing the nominal value; the branch stops there.
    settings
        Steps, tolerances and budgets.
    start
        The orbit at the nominal value, from :func:`analysis.floquet.floquet`; computed
        with ``settings.start`` when None.

    Returns
    -------
    OrbitBranch
        Without points (``ends`` both ``no_start``) when no periodic orbit was found at the
        nominal value; the message says why.

    Raises
    ------
    ConfigError
        On a parameter the problem and law do not have.
    ValueError
        On bounds that are not finite and increasing or do not contain the nominal value,
        or a ``start`` that did not converge on this problem.
    """
    known = parameter_names(problem, law)
    if parameter not in known:
        raise ConfigError(f"cannot continue the orbit in {parameter!r}; this law and problem have: {', '.join(known)}")
    low, high = (float(b) for b in bounds)
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise ValueError(f"bounds must be finite with low < high, got {bounds}")
    bounds = (low, high)
    nominal = nominal_value(problem, law, parameter)
    if not low <= nominal <= high:
        raise ValueError(f"the nominal value {parameter} = {nominal:g} lies outside the bounds {bounds}")
    n = problem.network.size
    if start is None:
        start = floquet(problem, law, settings.start)
    if not start.converged:
        return _empty(parameter, bounds, f"no periodic orbit at {parameter} = {nominal:g}: {start.message}",
                      start.section)
    if len(start.orbit_start) != 2 * n:
        raise ValueError(f"start has a state of length {len(start.orbit_start)}, the problem needs {2 * n}")

    scale = high - low
    period_limit = settings.max_period_ratio * start.period
    tracer = _Tracer(_Family(problem, law, parameter), start.section, n, scale, settings, period_limit)
    z0 = np.concatenate((start.orbit_start, [start.period, nominal / scale]))
    row = np.zeros_like(z0)
    row[-1] = 1.0
    # Re-converge at the branch's tolerances (and get the Jacobian with ∂φ_T/∂p there).
    corrected = tracer.correct(z0, row, nominal / scale, max_change=1.0)
    if corrected is None:
        return _empty(parameter, bounds, f"the orbit found at {parameter} = {nominal:g} does not re-converge at the "
                      "branch's tolerances", start.section)
    first = tracer.analyse(corrected, None)
    first_point = tracer.orbit_point(first)
    if first_point is None:
        return _empty(parameter, bounds, "the integration failed at the start", start.section)
    down_tangent = first.tangent if first.tangent[-1] < 0 else -first.tangent
    sides = []
    for tangent in (down_tangent, -down_tangent):
        origin = _Analysed(z=first.z, tangent=tangent, monodromy=first.monodromy, multipliers=first.multipliers,
                           trivial=first.trivial, stability=first.stability)
        sides.append(_side(tracer, origin, bounds, period_limit, parameter))
    (down_points, down_specials, down_end), (up_points, up_specials, up_end) = sides
    points = (*reversed(down_points), first_point, *up_points)
    specials = (*reversed(down_specials), *up_specials)
    values = [p.value for p in points]
    summary = "; ".join(f"{s.kind.value} at {parameter} = {s.value:.8g}" for s in specials) or "no stability change"
    message = (f"{len(points)} orbits for {parameter} in [{min(values):.6g}, {max(values):.6g}] "
               f"(decreasing side: {down_end.value}, increasing side: {up_end.value}); {summary}")
    return OrbitBranch(parameter=parameter, bounds=bounds, points=points, special_points=specials,
                       ends=(down_end.value, up_end.value), message=message, section=start.section)
