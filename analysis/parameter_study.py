"""One parameter of one law studied end to end: averaging predicts, the full system decides.

:func:`study_parameter` is what ``crystalbox analyze --law … --continue NAME --range LOW:HIGH``
computes, and what the study of a front does for the law parameter and the coupling:

1. the equilibria of the averaged system continued in the parameter (either engine), the
   criticality of every Hopf point (:func:`analysis.engine.with_criticality`);
2. the limit cycle born at every Hopf point, continued (:func:`analysis.cycles.continue_cycle`)
   to where its libration turns into a rotation or its period diverges;
3. the regime at every parameter value from all attractors (:mod:`analysis.regimes`):
   ``phase_locked``, ``libration``, ``drifting``, ``quenched``, with the edges at the
   special points that cause them;
4. for every edge the full system's own value, located by k-section on direct simulations
   (:mod:`analysis.thresholds`) where the two sides differ in what a simulation shows
   (locked, drifting, quenched); an edge between a phase-locked state and a libration
   (both frequency-locked) is a Neimark–Sacker point of the full system's periodic orbit,
   located by continuing that orbit (:mod:`analysis.orbits`).

A parameter first-order averaging does not see (:func:`averaging_sees`: the gain of cos ẋ1,
whose first harmonic vanishes on every orbit) gets its regimes from the full system's
locked orbit instead — the harmonic balance (:mod:`analysis.harmonic_balance`) as the
explainable step, the orbit continued by shooting for its stability — and, where no
orbit decides, from a scan of direct simulations (:func:`scanned_thresholds`).

A part that fails is a note of the result, not an exception: the others still report.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from crystalbox import ConfigError, ControlLaw, CrystalboxError, Problem
from crystalbox.evaluator import Evaluator, evaluate_pairs
from crystalbox.records import json_number

from .arclength import ContinuationProblem
from .averaging import probe_states
from .branches import ContinuationResult, PointKind, SpecialPoint, wrapped
from .cycles import CycleBranch, CycleSettings, continue_cycle
from .engine import Engine, continue_equilibria
from .equilibria import Stability
from .floquet import floquet
from .harmonic_balance import HarmonicBalanceResult, HarmonicBranch, continue_harmonic_balance, harmonic_convergence
from .orbits import OrbitBranch, OrbitSettings, continue_orbit
from .parameters import (
    GAIN,
    ContinuationParameter,
    apply_parameter,
    continuation_parameter,
    gain_law,
    moved_to,
    nominal_value,
    parameter_names,
)
from .regimes import Edge, Regime, RegimeMap, Region, StableSegment, equilibrium_segments, regime_map, trivial_segments
from .thresholds import (
    FullRegime,
    Threshold,
    ThresholdSearch,
    ThresholdSettings,
    full_regime,
    locate_thresholds,
    searched,
)

logger = logging.getLogger(__name__)

#: How the study searches the full system's thresholds: simulations twice the problem's
#: window, scored over their second half, so that the slips of the approach to the
#: attractor do not count as drifting.
SETTLED_SEARCH = ThresholdSettings(window_factor=2.0, settle=0.5)

_FULL = {Regime.PHASE_LOCKED: FullRegime.LOCKED, Regime.LIBRATION: FullRegime.LOCKED,
         Regime.DRIFTING: FullRegime.DRIFTING, Regime.QUENCHED: FullRegime.QUENCHED}
_ERRORS = (CrystalboxError, ValueError, ArithmeticError, np.linalg.LinAlgError)

#: Locates the full system's Neimark–Sacker point next to a predicted value:
#: ``(predicted value, regime below, regime above) -> (value or NaN, method sentence)``.
TorusFunction = Callable[[float, Regime, Regime], tuple[float, str]]


@dataclass(frozen=True, slots=True, kw_only=True)
class ThresholdEntry:
    """One edge of a region: the averaged prediction and the full system's own value.

    ``search`` is the direct-simulation search (None where the edge is not observable by
    simulation, or none was run); ``full_system`` its located value, or the value another
    method found (``method`` says which), or NaN. ``predicted_by`` is what predicted the
    edge (:attr:`~analysis.regimes.RegimeMap.source`, or ``none`` for one a scan of
    simulations found): for a law averaging does not see, ``averaging_error`` is the error
    of that prediction.
    """

    parameter: str
    edge: Edge
    full_system: float
    method: str
    search: Threshold | None = None
    predicted_by: str = "averaged"

    @property
    def predicted(self) -> float:
        return self.edge.value

    def to_json(self) -> dict:
        """``{predicted, full_system, below, above, method, kind, ...}``."""
        search = self.search
        error = self.full_system - self.predicted
        return {
            "parameter": self.parameter,
            "predicted": json_number(self.predicted),
            "predicted_by": self.predicted_by,
            "full_system": json_number(self.full_system),
            "below": str(self.edge.below),
            "above": str(self.edge.above),
            "method": self.method,
            "kind": self.edge.kind,
            "located": self.edge.located,
            "averaging_error": json_number(error),
            "relative_averaging_error": json_number(error / abs(self.predicted) if self.predicted else math.nan),
            "full_system_below": None if search is None or search.below is None else str(search.below),
            "full_system_above": None if search is None or search.above is None else str(search.above),
            "status": None if search is None else str(search.status),
            "search": None if search is None else search.to_json(),
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ParameterStudy:
    """Everything :func:`study_parameter` found for one parameter.

    ``continuation`` is None where first-order averaging does not depend on the parameter
    (a law whose first harmonic vanishes, such as cos ẋ1): ``harmonic`` then holds the
    harmonic balance of the full system continued in it, which gives the regimes.
    """

    parameter: str
    bounds: tuple[float, float]
    continuation: ContinuationResult | None
    cycles: tuple[CycleBranch, ...]
    regimes: RegimeMap | None
    thresholds: tuple[ThresholdEntry, ...]
    harmonic: HarmonicStudy | None = None
    orbit: OrbitBranch | None = None
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """The continuation's keys plus ``cycles, regions, thresholds, harmonic_balance, orbit, warnings, notes``.

        ``special_points`` holds the equilibria's points and the cycles' (``cycle_end``,
        ``cycle_fold``, ``torus``, ``period_doubling``, each with ``cycle``: its index
        into ``cycles``), ordered by parameter value; phases wrapped into (−π, π].
        """
        if self.continuation is not None:
            data = self.continuation.to_json()
            phases = self.continuation.phase_columns
        else:
            data = {"parameter": self.parameter, "bounds": [json_number(b) for b in self.bounds],
                    "state_names": [], "fixed": {}, "engine": "harmonic_balance", "branches": [],
                    "special_points": []}
            phases = ()
        points = [dict(p, system="averaged") for p in data["special_points"]]
        for index, cycle in enumerate(self.cycles):
            for point in cycle.special_points:
                points.append({
                    "kind": str(point.kind), "param": json_number(point.value),
                    "state": [json_number(s) for s in wrapped(point.polar, phases)], "located": bool(point.located),
                    "bracket": [json_number(b) for b in point.bracket], "meaning": point.meaning,
                    "end_reason": point.reason, "engine": "crystalbox", "system": "averaged", "cycle": index,
                    "period": json_number(point.period),
                    "multipliers": [[json_number(m.real), json_number(m.imag)] for m in point.multipliers],
                })
        if self.orbit is not None:
            for point in self.orbit.special_points:
                points.append(dict(point.to_json(), param=json_number(point.value), located=bool(point.located),
                                   engine="crystalbox", system="full"))
        data["special_points"] = sorted(points, key=lambda p: _sort_key(p["param"]))
        data["cycles"] = [cycle.to_json() for cycle in self.cycles]
        data["regions"] = [] if self.regimes is None else self.regimes.to_json()
        data["thresholds"] = [entry.to_json() for entry in self.thresholds]
        data["harmonic_balance"] = None if self.harmonic is None else self.harmonic.to_json()
        data["orbit"] = None if self.orbit is None else self.orbit.to_json()
        data["warnings"] = list(self.warnings)
        data["notes"] = list(self.notes)
        return data


def _sort_key(value) -> float:
    return value if isinstance(value, float) else math.inf


def averaging_sees(problem: Problem, polar: ContinuationProblem, *, tolerance: float = 1e-10) -> bool:
    """Whether the averaged equations depend on the parameter at all (numerically, at probe states).

    A law whose first harmonic vanishes on every orbit (cos ẋ1: cos of a sinusoid has
    even harmonics only) keeps its gain as a symbol of the quadrature integrands, but the
    averages do not change with it: ``|∂F/∂p|`` at the probe states is rounding noise, at
    the nominal value, both bounds and the middle (a law like −k²ẋ0 has ∂F/∂k = 0 at k = 0
    only). Where no probe state gives finite numbers the answer is True (not proven blind).
    """
    low, high = polar.bounds
    judged = False
    for value in (polar.parameter.value, low, 0.5 * (low + high), high):
        for state in probe_states(polar.system, problem):
            derivative, field = polar.derivative(state, value), polar.field(state, value)
            if not (np.all(np.isfinite(derivative)) and np.all(np.isfinite(field))):
                continue
            judged = True
            if np.max(np.abs(derivative)) > tolerance * max(1.0, float(np.max(np.abs(field)))):
                return True
    # Blindness is claimed only on finite evidence.
    return not judged


def quench_amplitudes(problem: Problem) -> np.ndarray:
    """Amplitudes below which an oscillator counts as quenched: the measure's fraction of 2/√β_j."""
    beta = np.asarray(problem.network.beta, dtype=float)
    return problem.measure.quench_fraction * 2.0 / np.sqrt(beta)


def averaged_law(law: ControlLaw, parameter: ContinuationParameter) -> ControlLaw:
    """The law the averaged system of ``parameter`` was made from (``γ·u`` for the added gain)."""
    return gain_law(law) if parameter.name == GAIN and GAIN not in law.constant_values else law


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CycleFamily:
    """The cycles born at the Hopf points of one continuation, and why any could not be followed."""

    parameter: str
    cycles: tuple[CycleBranch, ...]
    failures: tuple[str, ...] = ()

    @property
    def notes(self) -> tuple[str, ...]:
        """The failures, then each branch's ending."""
        return self.failures + tuple(f"cycle from the Hopf point at {c.parameter} = {c.hopf_value:.6g}: {c.message}"
                                     for c in self.cycles)


def cycles_of(problem: Problem, law: ControlLaw, polar: ContinuationProblem, result: ContinuationResult,
              settings: CycleSettings = CycleSettings()) -> CycleFamily:
    """The cycle born at every located Hopf point inside the bounds (a failure is a note, not an error)."""
    low, high = result.bounds
    cycles, failures = [], []
    for point in result.special_points:
        if point.kind is not PointKind.HOPF or not point.located or not low < point.value < high:
            continue
        try:
            cycles.append(continue_cycle(problem, averaged_law(law, polar.parameter), polar, point, settings))
        except _ERRORS as error:
            failures.append(f"the cycle born at the Hopf point {result.parameter} = {point.value:.6g} could not "
                            f"be continued ({error}): the regions next to it are decided without it, so one "
                            "called drifting there may be a libration")
    return CycleFamily(parameter=result.parameter, cycles=tuple(cycles), failures=tuple(failures))


def cycle_segments(cycle: CycleBranch) -> list[StableSegment]:
    """The stable stretches of a branch of cycles: libration or rotation (drifting).

    Between two neighbouring stable cycles of the same kind; a stretch reaches the Hopf
    point it starts from, and where the kind changes between two stable neighbours it is
    split at the located cycle end between them.
    """
    points = cycle.points
    segments: list[StableSegment] = []
    ends = [p for p in cycle.special_points if str(p.kind) == "cycle_end" and p.reason == "amplitude_zero"]

    def regime(point) -> Regime:
        return Regime.LIBRATION if point.libration else Regime.DRIFTING

    def add(a: float, b: float, kind: Regime) -> None:
        segments.append(StableSegment(low=min(a, b), high=max(a, b), regime=kind))

    if points and points[0].stability is Stability.STABLE:
        add(cycle.hopf_value, points[0].value, regime(points[0]))
    for a, b in zip(points, points[1:]):
        if not (a.stability is Stability.STABLE and b.stability is Stability.STABLE):
            continue
        if regime(a) is regime(b):
            add(a.value, b.value, regime(a))
            continue
        cut = next((e.value for e in ends if min(a.value, b.value) - 1e-12 <= e.value <= max(a.value, b.value) + 1e-12),
                   0.5 * (a.value + b.value))
        add(a.value, cut, regime(a))
        add(cut, b.value, regime(b))
    return segments


def regimes_of(problem: Problem, polar: ContinuationProblem, result: ContinuationResult,
               cycles: Sequence[CycleBranch]) -> RegimeMap:
    """The regimes over the result's bounds from its equilibria, the trivial state and the cycles."""
    segments = equilibrium_segments(result, quench_amplitudes(problem))

    def trivial_stable(value: float) -> bool:
        matrix = polar.system.origin_matrix(polar.values(value))
        return bool(np.all(np.isfinite(matrix))) and bool(np.max(np.linalg.eigvals(matrix).real) < 0)

    segments += trivial_segments(result.bounds, trivial_stable)
    points = list(result.special_points)
    for cycle in cycles:
        segments += cycle_segments(cycle)
        points += [_as_point(cycle, p) for p in cycle.special_points]
    return regime_map(result.parameter, result.bounds, segments, points)


def _as_point(cycle: CycleBranch, point) -> SpecialPoint:
    """A cycle's special point as a :class:`SpecialPoint` (branch −1: it lies on no equilibrium branch)."""
    return SpecialPoint(kind=PointKind(str(point.kind)), parameter=cycle.parameter, value=point.value,
                        state=tuple(float(s) for s in point.polar), located=point.located,
                        bracket=tuple(point.bracket), residual=math.nan, eigenvalues=(), branch=-1,
                        meaning=point.meaning)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class HarmonicStudy:
    """The harmonic balance of the full system's locked orbit at the nominal parameters.

    ``convergence`` holds the solutions for 1, 3, …, H harmonics (the frequency's
    convergence in H); ``branch`` the continuation in the law parameter to the fold where
    the locked orbit ceases to exist (run when first-order averaging cannot see the law
    parameter), else None.
    """

    convergence: tuple[HarmonicBalanceResult, ...]
    branch: HarmonicBranch | None = None

    def to_json(self) -> dict:
        return {"convergence": [r.to_json() for r in self.convergence],
                "branch": None if self.branch is None else self.branch.to_json()}


def harmonic_study(problem: Problem, law: ControlLaw, parameter: str, bounds: tuple[float, float], harmonics: int,
                   continue_it: bool) -> HarmonicStudy:
    """Harmonic balance at 1, 3, …, ``harmonics``; continued in ``parameter`` (downwards from the nominal) if asked.

    The continuation starts at the nominal value (where the locked orbit was found), so
    its interval reaches from there over ``bounds``.
    """
    orders = tuple(range(1, harmonics + 1, 2)) if harmonics % 2 else tuple(range(1, harmonics, 2)) + (harmonics,)
    convergence = harmonic_convergence(problem, law, orders)
    if not continue_it or not convergence[-1].converged:
        return HarmonicStudy(convergence=convergence)
    nominal = nominal_value(problem, law, parameter)
    reach = (min(bounds[0], nominal), max(bounds[1], nominal))
    branch = continue_harmonic_balance(problem, law, parameter, reach, convergence[-1].harmonics,
                                       start=convergence[-1])
    return HarmonicStudy(convergence=convergence, branch=branch)


def harmonic_regimes(parameter: str, bounds: tuple[float, float], branch: HarmonicBranch) -> RegimeMap | None:
    """The regimes harmonic balance predicts: locked on the branch's side of its first fold, drifting beyond.

    Harmonic balance does not decide stability, so the prediction is that of the locked
    orbit's existence; the threshold stage checks it on the full system.
    """
    fold = branch.threshold
    if fold is None or not bounds[0] < fold < bounds[1]:
        return None
    locked_above = float(branch.values[0]) > fold
    below, above = (Regime.DRIFTING, Regime.PHASE_LOCKED) if locked_above else (Regime.PHASE_LOCKED, Regime.DRIFTING)
    edge = Edge(value=fold, below=below, above=above, point=None, located=True, cause="harmonic_balance_fold")
    regions = (Region(low=bounds[0], high=fold, regime=below, attractors=(below,)),
               Region(low=fold, high=bounds[1], regime=above, attractors=(above,)))
    return RegimeMap(parameter=parameter, bounds=bounds, regions=regions, edges=(edge,), source="harmonic_balance")


def orbit_regimes(name: str, bounds: tuple[float, float], branch: OrbitBranch) -> RegimeMap | None:
    """The regimes the full system's periodic orbit decides: phase-locked where it is stable.

    Where the continued orbit is unstable or absent the pair is taken to drift (an unstable
    orbit leaves a torus or a rotation, which the threshold search on direct simulations
    then tells apart); the edges are the orbit's folds, tori and period doublings. None
    when the orbit is nowhere stable.
    """
    if not any(point.stable for point in branch.points):
        return None  # an unstable orbit says what does not attract, not what does
    points = [SpecialPoint(kind=PointKind(str(p.kind)), parameter=name, value=p.value, state=(), located=p.located,
                           bracket=tuple(p.bracket), residual=math.nan, eigenvalues=(), branch=-1, meaning=p.meaning)
              for p in branch.special_points]
    segments: list[StableSegment] = []
    for a, b in zip(branch.points, branch.points[1:]):
        if a.stable and b.stable:
            segments.append(StableSegment(low=min(a.value, b.value), high=max(a.value, b.value),
                                          regime=Regime.PHASE_LOCKED))
        elif a.stable or b.stable:
            kept = a.value if a.stable else b.value
            gap = abs(b.value - a.value)
            # The point located between these two orbits: its bracket is their two values
            # (at a fold of cycles the point itself lies beyond both: the parameter turns).
            pair = sorted((a.value, b.value))
            near = next((p for p in points if np.allclose(p.bracket, pair, rtol=1e-12, atol=1e-15)), None)
            if near is None:
                near = min(points, default=None, key=lambda p: abs(p.value - kept))
            if near is not None and (np.allclose(near.bracket, pair, rtol=1e-12, atol=1e-15)
                                     or abs(near.value - kept) <= 2.0 * gap + 1e-12):
                segments.append(StableSegment(low=min(kept, near.value), high=max(kept, near.value),
                                              regime=Regime.PHASE_LOCKED))
    return replace(regime_map(name, bounds, segments, points), source="full_orbit")


def scanned_thresholds(problem: Problem, law: ControlLaw, name: str, bounds: tuple[float, float],
                       evaluator: Evaluator, settings: ThresholdSettings, *, samples: int = 11,
                       why: str = "") -> tuple[ThresholdEntry, ...]:
    """The full system's critical values of a parameter nothing predicts: a scan, then k-section.

    ``samples`` direct simulations equally spaced over ``bounds`` (one batch); each change of
    regime between neighbours is then located as :func:`thresholds_of` does, next to their
    midpoint. The entries' ``predicted`` is NaN: no method predicted them (``why`` says why).
    """
    grid = np.linspace(bounds[0], bounds[1], samples)
    pairs = [searched(apply_parameter(problem, law, name, float(v))[0], settings) for v in grid]
    laws = [apply_parameter(problem, law, name, float(v))[1] for v in grid]
    evaluations = evaluate_pairs(evaluator, list(zip(pairs, laws, strict=True)))
    regimes = [full_regime(e, p) for e, p in zip(evaluations, pairs, strict=True)]
    searches = []
    for (a, b), (ra, rb) in zip(zip(grid, grid[1:]), zip(regimes, regimes[1:])):
        if ra is not rb and FullRegime.FAILED not in (ra, rb):
            searches.append((ra, rb, ThresholdSearch(predicted=0.5 * (a + b), lower_regime=ra, upper_regime=rb)))
    if not searches:
        return ()
    found = locate_thresholds([s for *_, s in searches], lambda v: apply_parameter(problem, law, name, v),
                              evaluator, replace(settings, absolute_scale=1.25 * float(grid[1] - grid[0])))
    seen = {FullRegime.LOCKED: Regime.PHASE_LOCKED, FullRegime.DRIFTING: Regime.DRIFTING,
            FullRegime.QUENCHED: Regime.QUENCHED}
    method = (f"no prediction{f' ({why})' if why else ''}: direct simulations at {samples} values over "
              f"[{bounds[0]:.4g}, {bounds[1]:.4g}], then ")
    return tuple(
        ThresholdEntry(parameter=name, predicted_by="none", edge=Edge(value=math.nan, below=seen[ra], above=seen[rb], point=None,
                                                 located=False, cause="direct_scan"),
                       full_system=threshold.full_system, method=method + threshold.method, search=threshold)
        for (ra, rb, _), threshold in zip(searches, found, strict=True))


def orbit_torus(problem: Problem, law: ControlLaw, regimes: RegimeMap,
                settings: OrbitSettings = OrbitSettings()) -> TorusFunction:
    """A :data:`TorusFunction` that continues the full system's periodic orbit to its Neimark–Sacker point.

    The orbit is started inside the phase-locked region next to the predicted value (15 %
    of the value into it, at most half the region) and continued across the predicted
    value to 30 % beyond it; the torus point of the branch nearest the prediction is the
    full system's value of the edge.
    """
    name = regimes.parameter

    def locate(predicted: float, below: Regime, above: Regime) -> tuple[float, str]:
        side = 1.0 if above is Regime.PHASE_LOCKED else -1.0
        region = next((r for r in regimes.regions if (r.low == predicted if side > 0 else r.high == predicted)), None)
        width = (region.high - region.low) if region is not None else abs(predicted)
        start = predicted + side * min(0.15 * abs(predicted), 0.5 * width)
        far = predicted - side * 0.3 * abs(predicted)
        bounds = (min(start, far), max(start, far))
        try:
            moved_problem, moved_law = moved_to(problem, law, name, start)
            branch = continue_orbit(moved_problem, moved_law, name, bounds, settings)
        except (ConfigError, *_ERRORS) as error:
            return math.nan, f"the full system's periodic orbit could not be continued from {name} = {start:.4g}: {error}"
        tori = [p for p in branch.special_points if str(p.kind) == "torus"]
        if not tori:
            return math.nan, (f"no Neimark–Sacker point of the full system's periodic orbit between {name} = "
                              f"{bounds[0]:.4g} and {bounds[1]:.4g} ({branch.message})")
        nearest = min(tori, key=lambda p: abs(p.value - predicted))
        return nearest.value, (f"Neimark–Sacker (torus) point of the full system's periodic orbit"
                               f"{'' if nearest.located else ' (bracketed only)'}: shooting with Floquet "
                               f"multipliers, continued from {name} = {start:.4g} (the libration of the averaged "
                               "system is the torus born there)")

    return locate


def thresholds_of(
    problem: Problem,
    law: ControlLaw,
    regimes: RegimeMap,
    evaluator: Evaluator | None,
    settings: ThresholdSettings = ThresholdSettings(),
    *,
    torus: TorusFunction | None = None,
) -> tuple[ThresholdEntry, ...]:
    """The full system's value at every edge of ``regimes`` (see the module docstring).

    Edges at 0 or on the bounds are reported without a search (nothing lies beyond them).
    """
    name = regimes.parameter
    low, high = regimes.bounds
    entries: dict[int, ThresholdEntry] = {}
    searches: list[tuple[int, ThresholdSearch]] = []
    for index, edge in enumerate(regimes.edges):
        below, above = _FULL[edge.below], _FULL[edge.above]
        if below is above:
            if torus is not None:
                value, method = torus(edge.value, edge.below, edge.above)
            else:
                value, method = math.nan, ("not observable by |ΔΩ|: both sides are frequency-locked (a libration "
                                           "keeps one mean frequency); the full system's Neimark–Sacker point "
                                           "of its periodic orbit marks it")
            entries[index] = ThresholdEntry(parameter=name, predicted_by=regimes.source, edge=edge, full_system=value, method=method)
        elif evaluator is None:
            entries[index] = ThresholdEntry(parameter=name, predicted_by=regimes.source, edge=edge, full_system=math.nan, method="no direct simulations run")
        elif edge.value == 0.0 or not low < edge.value < high:
            entries[index] = ThresholdEntry(parameter=name, predicted_by=regimes.source, edge=edge, full_system=math.nan,
                                            method="not searched: the edge lies at 0 or on a bound of the range")
        else:
            searches.append((index, ThresholdSearch(predicted=edge.value, lower_regime=below, upper_regime=above)))
    if searches and evaluator is not None:
        def apply(value: float):
            return apply_parameter(problem, law, name, value)

        try:
            found = locate_thresholds([s for _, s in searches], apply, evaluator, settings)
        except (ConfigError, *_ERRORS) as error:
            logger.warning("threshold search in %s failed: %s", name, error)
            found = [None] * len(searches)
            failure = f"direct simulations failed: {error}"
        else:
            failure = ""
        for (index, _), threshold in zip(searches, found, strict=True):
            edge = regimes.edges[index]
            if threshold is None:
                entries[index] = ThresholdEntry(parameter=name, predicted_by=regimes.source, edge=edge, full_system=math.nan, method=failure)
            else:
                entries[index] = ThresholdEntry(parameter=name, predicted_by=regimes.source, edge=edge, full_system=threshold.full_system,
                                                method=threshold.method, search=threshold)
    return tuple(entries[i] for i in range(len(regimes.edges)))


def study_parameter(
    problem: Problem,
    law: ControlLaw,
    name: str,
    bounds: tuple[float, float],
    *,
    engine: Engine,
    evaluator: Evaluator | None = None,
    cycle_settings: CycleSettings = CycleSettings(),
    threshold_settings: ThresholdSettings = SETTLED_SEARCH,
    orbit_settings: OrbitSettings | None = OrbitSettings(),
    harmonics: int = 7,
    warnings: Sequence[str] = (),
) -> ParameterStudy:
    """Steps 1–4 of the module docstring for one parameter of one law.

    Parameters
    ----------
    problem, law
        The full problem (overrides applied) and the law as found (for ``gamma`` without
        the gain: the direct simulations multiply it by a literal).
    name, bounds
        The parameter (:func:`analysis.parameters.parameter_names`) and its interval.
    engine
        The engine of the equilibria's continuation.
    evaluator
        Runs the direct simulations; None skips the threshold searches.
    orbit_settings
        How the full system's periodic orbit is continued to the Neimark–Sacker point of
        an edge between a phase-locked state and a libration; None skips it.
    harmonics
        Harmonics of the harmonic balance used where first-order averaging does not depend
        on the parameter.
    warnings
        Validity warnings to carry (e.g. :attr:`analysis.analyze.Analysis.warnings`).

    Raises
    ------
    ConfigError
        On a parameter name the law and problem do not have.
    """
    if name not in parameter_names(problem, law):
        raise ConfigError(f"cannot continue in {name!r}; this law and problem have: "
                          f"{', '.join(parameter_names(problem, law))}")
    low, high = (float(b) for b in bounds)
    try:
        system, parameter = continuation_parameter(problem, law, name)
    except ConfigError as blind:
        return _blind_study(problem, law, name, (low, high), str(blind), evaluator=evaluator,
                            threshold_settings=threshold_settings, harmonics=harmonics,
                            orbit_settings=orbit_settings, warnings=warnings)
    polar = ContinuationProblem(system=system, parameter=parameter, bounds=(low, high))
    if not averaging_sees(problem, polar):
        return _blind_study(problem, law, name, (low, high),
                            f"the averages do not change with {name} (|∂F/∂{name}| is rounding noise)",
                            evaluator=evaluator, threshold_settings=threshold_settings, harmonics=harmonics,
                            orbit_settings=orbit_settings, warnings=warnings)
    result = continue_equilibria(polar, engine=engine)
    family = cycles_of(problem, law, polar, result, cycle_settings)
    cycles, notes = family.cycles, list(family.notes)
    regimes = None
    thresholds: tuple[ThresholdEntry, ...] = ()
    try:
        regimes = regimes_of(problem, polar, result, cycles)
    except _ERRORS as error:
        notes.append(f"the regimes could not be decided: {error}")
    if regimes is not None:
        torus = None if orbit_settings is None else orbit_torus(problem, law, regimes, orbit_settings)
        thresholds = thresholds_of(problem, law, regimes, evaluator, threshold_settings, torus=torus)
    notes.append(_DECIDES if evaluator is not None else _UNDECIDED)
    return ParameterStudy(parameter=name, bounds=(low, high), continuation=result, cycles=cycles, regimes=regimes,
                          thresholds=thresholds, warnings=tuple(warnings), notes=tuple(notes))


_UNDECIDED = ("averaging predicts, the full system decides: no direct simulations were run here, so every "
              "threshold's full_system value is unknown (NaN)")
_DECIDES = ("averaging predicts, the full system decides: each threshold's full_system value is where direct "
            "simulations of the full system change regime (or, between a phase-locked state and a libration, "
            "where its periodic orbit loses stability)")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class BlindStudy:
    """What decides a parameter first-order averaging does not see (:func:`blind_regimes`)."""

    harmonic: HarmonicStudy | None
    orbit: OrbitBranch | None
    regimes: RegimeMap | None
    notes: tuple[str, ...] = ()


def blind_regimes(problem: Problem, law: ControlLaw, name: str, bounds: tuple[float, float], harmonics: int,
                  orbit_settings: OrbitSettings | None, *, harmonic: HarmonicStudy | None = None) -> BlindStudy:
    """The regimes of a parameter first-order averaging does not see, from the full system's locked orbit.

    The harmonic balance (its convergence in H, its continuation to the fold where the
    orbit ceases to exist) is the cheap, explainable step; the periodic orbit continued by
    shooting decides stability, so its regimes are used where it could be computed. The
    orbit is continued from the nominal value over the part of ``bounds`` below it (and
    above it when the nominal lies below the bounds); ``harmonic``, if given, is a harmonic
    study already made. The harmonic balance's regimes (existence only) are used where the
    orbit could not be computed at all; an orbit that is unstable everywhere decides none.
    """
    notes = []
    if harmonic is None and harmonics:
        harmonic = harmonic_study(problem, law, name, bounds, harmonics, True)
    if harmonic is not None and not harmonic.convergence[-1].converged:
        notes.append(f"harmonic balance: no locked orbit at the nominal {name}: {harmonic.convergence[-1].message}")
    if harmonic is not None and harmonic.branch is not None:
        fold = harmonic.branch.threshold
        notes.append(f"harmonic balance (H = {harmonic.branch.harmonics}): " + (
            f"the locked orbit ceases to exist at a fold at {name} = {fold:.6g}" if fold is not None else
            f"no fold of the locked orbit ({harmonic.branch.message}); harmonic balance does not decide stability"))
    orbit = None
    regimes = None
    if orbit_settings is not None:
        nominal = nominal_value(problem, law, name)
        reach = (min(bounds[0], nominal), nominal) if nominal > bounds[0] else (nominal, max(bounds[1], nominal))
        try:
            # From the harmonic balance's orbit shooting starts next to a weakly attracting
            # orbit that the network's own initial state approaches too slowly.
            start = None
            if harmonic is not None and harmonic.convergence[-1].converged:
                start = floquet(problem, law, orbit_settings.start, start=harmonic.convergence[-1].state_at(0.0))
                start = start if start.converged else None
            orbit = continue_orbit(problem, law, name, reach, orbit_settings, start=start)
        except (ConfigError, *_ERRORS) as error:
            notes.append(f"the full system's periodic orbit could not be continued in {name}: {error}")
        else:
            notes.append(f"the full system's periodic orbit continued in {name} over [{reach[0]:.4g}, "
                         f"{reach[1]:.4g}]: {orbit.message}")
            if orbit.points and not any(point.stable for point in orbit.points):
                notes.append("that orbit is unstable at every point (Floquet multipliers outside the unit circle): "
                             "what attracts is not a periodic orbit (a torus, on which the pair may still share "
                             "one mean frequency, or drifting), so it decides no regime; direct simulations do")
            covered = (max(bounds[0], reach[0]), min(bounds[1], reach[1]))
            if covered[0] < covered[1]:
                regimes = orbit_regimes(name, covered, orbit)
    if (orbit is None or not orbit.points) and harmonic is not None and harmonic.branch is not None:
        regimes = harmonic_regimes(name, bounds, harmonic.branch)
    return BlindStudy(harmonic=harmonic, orbit=orbit, regimes=regimes, notes=tuple(notes))


def _blind_study(problem: Problem, law: ControlLaw, name: str, bounds: tuple[float, float], why: str, *,
                 evaluator: Evaluator | None, threshold_settings: ThresholdSettings, harmonics: int,
                 orbit_settings: OrbitSettings | None, warnings: Sequence[str]) -> ParameterStudy:
    """The parameter the averaged equations do not see: the full system's locked orbit instead."""
    blind = blind_regimes(problem, law, name, bounds, harmonics, orbit_settings)
    harmonic, regimes = blind.harmonic, blind.regimes
    notes = [f"first-order averaging does not depend on {name} ({why}): the regimes come from the full "
             "system's locked orbit (harmonic balance, and its Floquet multipliers by shooting)", *blind.notes]
    if regimes is not None:
        thresholds = thresholds_of(problem, law, regimes, evaluator, threshold_settings)
    elif evaluator is not None:
        thresholds = scanned_thresholds(problem, law, name, bounds, evaluator, threshold_settings,
                                        why="neither averaging nor the full system's periodic orbit decides it")
    else:
        thresholds = ()
    notes.append(_DECIDES if evaluator is not None else _UNDECIDED)
    return ParameterStudy(parameter=name, bounds=bounds, continuation=None, cycles=(), regimes=regimes,
                          thresholds=thresholds, harmonic=harmonic, orbit=blind.orbit, warnings=tuple(warnings),
                          notes=tuple(notes))
