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
   located by :mod:`analysis.orbits` when a full-system orbit function is given.

A part that fails is a note of the result, not an exception: the others still report.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox import ConfigError, ControlLaw, CrystalboxError, Problem
from crystalbox.evaluator import Evaluator
from crystalbox.records import json_number

from .arclength import ContinuationProblem
from .branches import ContinuationResult, PointKind, SpecialPoint, wrapped
from .cycles import CycleBranch, CycleSettings, continue_cycle
from .engine import Engine, continue_equilibria
from .orbits import OrbitSettings, continue_orbit
from .parameters import GAIN, ContinuationParameter, apply_parameter, gain_law, moved_to
from .regimes import Edge, Regime, RegimeMap, StableSegment, equilibrium_segments, regime_map, trivial_segments
from .thresholds import FullRegime, Threshold, ThresholdSearch, ThresholdSettings, locate_thresholds

logger = logging.getLogger(__name__)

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
    method found (``method`` says which), or NaN.
    """

    parameter: str
    edge: Edge
    full_system: float
    method: str
    search: Threshold | None = None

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
    """Everything :func:`study_parameter` found for one parameter."""

    continuation: ContinuationResult
    cycles: tuple[CycleBranch, ...]
    regimes: RegimeMap | None
    thresholds: tuple[ThresholdEntry, ...]
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    @property
    def parameter(self) -> str:
        return self.continuation.parameter

    def to_json(self) -> dict:
        """The continuation's keys plus ``cycles, regions, thresholds, warnings, notes``.

        ``special_points`` holds the equilibria's points and the cycles' (``cycle_end``,
        ``cycle_fold``, ``torus``, ``period_doubling``, each with ``cycle``: its index
        into ``cycles``), ordered by parameter value; phases wrapped into (−π, π].
        """
        data = self.continuation.to_json()
        phases = self.continuation.phase_columns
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
        data["special_points"] = sorted(points, key=lambda p: _sort_key(p["param"]))
        data["cycles"] = [cycle.to_json() for cycle in self.cycles]
        data["regions"] = [] if self.regimes is None else self.regimes.to_json()
        data["thresholds"] = [entry.to_json() for entry in self.thresholds]
        data["warnings"] = list(self.warnings)
        data["notes"] = list(self.notes)
        return data


def _sort_key(value) -> float:
    return value if isinstance(value, float) else math.inf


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
                            f"be continued: {error}")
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

    if points and points[0].stability.value == "stable":
        add(cycle.hopf_value, points[0].value, regime(points[0]))
    for a, b in zip(points, points[1:]):
        if not (a.stability.value == "stable" and b.stability.value == "stable"):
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
        return nearest.value, (f"Neimark–Sacker (torus) point of the full system's periodic orbit: shooting with "
                               f"Floquet multipliers, continued from {name} = {start:.4g} (the libration of the "
                               "averaged system is the torus born there)")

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
            entries[index] = ThresholdEntry(parameter=name, edge=edge, full_system=value, method=method)
        elif evaluator is None:
            entries[index] = ThresholdEntry(parameter=name, edge=edge, full_system=math.nan, method="no direct simulations run")
        elif edge.value == 0.0 or not low < edge.value < high:
            entries[index] = ThresholdEntry(parameter=name, edge=edge, full_system=math.nan,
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
                entries[index] = ThresholdEntry(parameter=name, edge=edge, full_system=math.nan, method=failure)
            else:
                entries[index] = ThresholdEntry(parameter=name, edge=edge, full_system=threshold.full_system,
                                                method=threshold.method, search=threshold)
    return tuple(entries[i] for i in range(len(regimes.edges)))


def study_parameter(
    problem: Problem,
    law: ControlLaw,
    polar: ContinuationProblem,
    *,
    engine: Engine,
    evaluator: Evaluator | None = None,
    cycle_settings: CycleSettings = CycleSettings(),
    threshold_settings: ThresholdSettings = ThresholdSettings(),
    orbit_settings: OrbitSettings | None = OrbitSettings(),
    warnings: Sequence[str] = (),
) -> ParameterStudy:
    """Steps 1–4 of the module docstring for one continuation problem.

    Parameters
    ----------
    problem, law
        The full problem and the law as found (for ``gamma`` without the gain: the
        direct simulations multiply it by a literal).
    polar
        The averaged system with the parameter and its bounds.
    engine
        The engine of the equilibria's continuation.
    evaluator
        Runs the direct simulations; None skips the threshold searches.
    orbit_settings
        How the full system's periodic orbit is continued to the Neimark–Sacker point of
        an edge between a phase-locked state and a libration; None skips it.
    warnings
        Validity warnings to carry (e.g. :attr:`analysis.analyze.Analysis.warnings`).
    """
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
    notes.append("averaging predicts, the full system decides: each threshold's full_system value is where "
                 "direct simulations of the full system change regime")
    return ParameterStudy(continuation=result, cycles=cycles, regimes=regimes, thresholds=thresholds,
                          warnings=tuple(warnings), notes=tuple(notes))
