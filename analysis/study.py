"""The study of a final front: everything the analysis service computes for each law.

For every law of a front, :func:`study_law` runs, in order:

1. simplification and classification (:func:`analysis.prepare_law`) and averaging;
2. the equilibria of the averaged system and their stability at the nominal parameters;
3. one-parameter continuation in the law's own constant (``k``), or in a gain ``γ`` on
   the law (``u → γ u``) when it has none, and in the coupling ``c``;
4. families: continuation in the law parameter at several fixed couplings and in the
   coupling at several fixed law-parameter values (the paper's figures against k and c);
5. two-parameter continuation of the located folds and Hopf points in the (c, law
   parameter) plane, and contour data of the stable locked state on a grid;
6. critical values: the parameter values where a stable locked state appears or
   disappears, each confirmed by direct simulations of the full system just below and
   just above it;
7. the Floquet multipliers of the full system's periodic orbit at the nominal
   parameters (an independent stability verdict);
8. the Kuramoto order parameter r(t) of the controlled and the uncontrolled system.

A network of more than a few oscillators gets, instead of 1–7, the closed-form averaged
amplitude equations of a linear law and their predicted r against the simulated one.

Simulations go through injected callables (the command passes the compiled kernel or the
worker pool), so this module stays pure: results in, results out, progress through a
callback. A stage that fails for a law (an expression the averaging cannot treat, say)
is recorded as a note and the other stages go on.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from crystalbox import ConfigError, ControlLaw, CrystalboxError, Problem, to_infix
from crystalbox.evaluation import UNCONTROLLED
from crystalbox.frequency import kuramoto_order_parameter
from crystalbox.simulation import Trajectory

from .analyze import Analysis, analyze
from .branches import ContinuationResult, Curve, EndReason, PointKind, SpecialPoint
from .confirmation import (
    Confirmation,
    ConfirmationSettings,
    CriticalValue,
    Evaluator,
    Observable,
    confirm_critical_values,
)
from .continuation import ContinuationProblem, ContinuationSettings, continuation
from .floquet import FloquetResult, FloquetSettings, floquet
from .network import OrderParameterComparison, compare_order_parameter
from .parameters import GAIN, apply_parameter, continuation_parameters
from .two_parameter import ContourData, contour_data, curves_of

logger = logging.getLogger(__name__)

#: Simulates one law on one problem and returns its trajectory (the compiled kernel's).
TrajectoryFunction = Callable[[Problem, ControlLaw], Trajectory]
#: Receives a progress message.
Progress = Callable[[str], None]

COUPLING = "c"


@dataclass(frozen=True, slots=True, kw_only=True)
class StudySettings:
    """What :func:`study_law` computes and how finely.

    Parameters
    ----------
    continuation
        Settings of every one-parameter continuation.
    law_parameter_span
        The law parameter is continued over ``[0, max(span · |p0|, law_parameter_floor)]``
        (mirrored for a negative nominal value ``p0``).
    law_parameter_floor
        Smallest upper bound of that interval (0.2 is the paper's k range).
    zoom_margin
        The families, the two-parameter curves and the contour grid use
        ``[0, max(zoom_margin · (largest special point), law_parameter_floor)]``.
    coupling_span, coupling_floor
        The coupling is continued over ``[0, max(span · c0, floor)]``.
    family_couplings
        Fixed couplings of the family against the law parameter, as multiples of c0.
    family_fractions
        Fixed law-parameter values of the family against c, as multiples of the first
        critical value found (or of p0 when there is none).
    grid
        Points per axis of the (c, law parameter) contour grid; 0 skips it.
    two_parameter
        Whether to continue folds and Hopf points in the (c, law parameter) plane.
    confirmation
        Offsets and threshold of the direct-simulation checks; None skips them.
    floquet
        Settings of the shooting; None skips it.
    symbolic_size_limit
        Networks with more oscillators get the closed-form amplitude equations of
        :mod:`analysis.network` and their predicted r instead (symbolic averaging of
        N = 10 takes minutes).
    """

    continuation: ContinuationSettings = ContinuationSettings()
    law_parameter_span: float = 2.0
    law_parameter_floor: float = 0.2
    zoom_margin: float = 1.5
    coupling_span: float = 5.0
    coupling_floor: float = 0.1
    family_couplings: tuple[float, ...] = (0.0, 1.0, 2.0)
    family_fractions: tuple[float, ...] = (0.5, 1.0, 1.5)
    grid: int = 11
    two_parameter: bool = True
    confirmation: ConfirmationSettings | None = ConfirmationSettings()
    floquet: FloquetSettings | None = FloquetSettings()
    symbolic_size_limit: int = 4

    def __post_init__(self) -> None:
        if not (self.law_parameter_span > 0 and self.law_parameter_floor > 0):
            raise ValueError("law_parameter_span and law_parameter_floor must be > 0")
        if not (self.coupling_span > 0 and self.coupling_floor > 0):
            raise ValueError("coupling_span and coupling_floor must be > 0")
        if self.grid < 0 or self.grid == 1:
            raise ValueError(f"grid must be 0 (off) or >= 2 points per axis, got {self.grid}")


@dataclass(frozen=True, slots=True, kw_only=True)
class CriticalPoint:
    """A parameter value where a stable locked state appears or disappears.

    ``point`` is the special point of the continuation it comes from; ``locked_below``
    tells on which side the averaged system predicts a stable locked state;
    ``confirmation`` is the direct-simulation check (None when not run).
    """

    parameter: str
    point: SpecialPoint
    locked_below: bool
    sentence: str
    meaning: str
    observable: Observable
    oscillators: tuple[int, ...] = ()
    confirmation: Confirmation | None = None

    @property
    def value(self) -> float:
        return self.point.value

    def to_json(self) -> dict:
        return {
            "parameter": self.parameter,
            "value": self.point.value,
            "kind": str(self.point.kind),
            "located": self.point.located,
            "meaning": self.meaning,
            "sentence": self.sentence,
            "observable": str(self.observable),
            "oscillators": list(self.oscillators),
            "locked_below": self.locked_below,
            "confirmation": None if self.confirmation is None else self.confirmation.to_json(),
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class KuramotoTrace:
    """r(t) of the controlled and the uncontrolled system at the nominal parameters."""

    t: np.ndarray
    controlled: np.ndarray
    uncontrolled: np.ndarray
    transient: float

    def window_mean(self, values: np.ndarray) -> float:
        """Mean of r after the transient (NaN samples ignored)."""
        window = values[self.t >= self.transient]
        return float(np.nanmean(window)) if window.size else math.nan


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LawStudy:
    """Everything computed for one law (see the module docstring); None where a stage was skipped."""

    index: int
    law: ControlLaw
    analysis: Analysis | None
    law_parameter: str | None
    nominal: dict[str, float]
    law_continuation: ContinuationResult | None = None
    coupling_continuation: ContinuationResult | None = None
    law_family: tuple[tuple[float, ContinuationResult], ...] = ()
    coupling_family: tuple[tuple[float, ContinuationResult], ...] = ()
    curves: tuple[Curve, ...] = ()
    contours: ContourData | None = None
    critical: tuple[CriticalPoint, ...] = ()
    floquet: FloquetResult | None = None
    kuramoto: KuramotoTrace | None = None
    order_parameter: OrderParameterComparison | None = None
    notes: tuple[str, ...] = ()
    seconds: float = 0.0

    @property
    def infix(self) -> str:
        return to_infix(self.law)


# ----------------------------------------------------------------------------- helpers


def law_parameter_of(law: ControlLaw) -> str:
    """The parameter a law is continued in: its first constant, else the gain γ."""
    return law.constants[0][0] if law.constants else GAIN


def _interval(nominal: float, span: float, floor: float) -> tuple[float, float]:
    reach = max(span * abs(nominal), floor)
    return (-reach, 0.0) if nominal < 0 else (0.0, reach)


def locked_at(result: ContinuationResult, value: float) -> bool:
    """Whether some branch has a stable point with every amplitude positive at ``value``.

    Read off the computed branches by linear interpolation of the stability flag between
    neighbouring points (a stable segment covers ``value``).
    """
    size = sum(1 for name in result.state_names if name.startswith("R"))
    for branch in result.branches:
        values = branch.values
        for i in range(len(branch) - 1):
            low, high = sorted((values[i], values[i + 1]))
            if low <= value <= high and branch.stable[i] and branch.stable[i + 1]:
                if np.all(branch.states[i, :size] > 0) and np.all(branch.states[i + 1, :size] > 0):
                    return True
    return False


def critical_points(result: ContinuationResult, *, zero: float = 1e-6) -> tuple[CriticalPoint, ...]:
    """Special points across which the existence of a stable locked state changes.

    A fold, Hopf or branch point, or a branch end at zero amplitude, is critical when the
    averaged system has a stable locked state just on one side of it and none just on
    the other ("just": a thousandth of the range, or less where special points crowd);
    points between unstable branches, polar-coordinate artefacts and points on the range
    bounds change nothing observable and are left out. A zero-amplitude end predicts that
    the oscillators whose amplitude vanishes (below ``zero`` there) are quenched on the
    side without the locked state; the others predict the loss (or onset) of
    synchronisation.
    """
    low, high = result.bounds
    width = high - low
    size = sum(1 for name in result.state_names if name.startswith("R"))
    points = [p for p in result.special_points
              if p.kind is not PointKind.ENDPOINT or p.end_reason is EndReason.ZERO_AMPLITUDE]
    found: list[CriticalPoint] = []
    for point in points:
        gaps = [abs(other.value - point.value) for other in points if other is not point]
        gaps = [g for g in gaps if g > 1e-9 * width]
        eps = min([1e-3 * width] + [0.5 * g for g in gaps])
        if point.value - eps < low or point.value + eps > high:
            continue
        below = locked_at(result, point.value - eps)
        above = locked_at(result, point.value + eps)
        if below == above or any(abs(c.value - point.value) <= eps for c in found):
            continue
        name = "c" if result.parameter in ("c", "c2") else result.parameter
        vanishing = tuple(j for j in range(size) if abs(point.state[j]) <= zero)
        if point.kind is PointKind.ENDPOINT and vanishing:
            side = "above" if below else "below"
            who = ", ".join(str(j) for j in vanishing)
            observable, oscillators = Observable.QUENCHED, vanishing
            meaning = f"oscillator{'s' if len(vanishing) > 1 else ''} {who} quenched {side} {name}*"
        else:
            observable, oscillators = Observable.SYNCHRONISED, ()
            meaning = f"synchronisation {'is lost' if below else 'sets in'} at {name}*"
        sentence = (
            f"{meaning} = {point.value:.6g} ({point.kind}{'' if point.located else ', bracketed only'}; "
            f"a stable locked state exists {'below' if below else 'above'} it): {point.meaning}"
        )
        found.append(CriticalPoint(parameter=result.parameter, point=point, locked_below=below, sentence=sentence,
                                   meaning=meaning, observable=observable, oscillators=oscillators))
    return tuple(found)


def _kuramoto(problem: Problem, law: ControlLaw, trajectory: TrajectoryFunction) -> KuramotoTrace | None:
    controlled = trajectory(problem, law)
    uncontrolled = trajectory(problem, UNCONTROLLED)
    if not (controlled.status.ok and uncontrolled.status.ok):
        return None
    transient = problem.simulation.t_start + problem.measure.transient_fraction * (
        problem.simulation.t_end - problem.simulation.t_start
    )
    return KuramotoTrace(
        t=controlled.t,
        controlled=kuramoto_order_parameter(controlled.x),
        uncontrolled=kuramoto_order_parameter(uncontrolled.x),
        transient=transient,
    )


# ------------------------------------------------------------------------------ study


def study_law(
    problem: Problem,
    law: ControlLaw,
    settings: StudySettings = StudySettings(),
    *,
    index: int = 0,
    evaluate: Evaluator | None = None,
    trajectory: TrajectoryFunction | None = None,
    progress: Progress | None = None,
) -> LawStudy:
    """Run every stage of the module docstring for one law.

    Parameters
    ----------
    problem
        The problem the law was found on (nominal parameters).
    law
        The law with its constant values.
    settings
        What to compute.
    index
        The law's position on its front (for reports).
    evaluate
        Scores (problem, law) pairs for the confirmations; None skips them.
    trajectory
        Simulates one law for the Kuramoto traces; None skips them.
    progress
        Receives one message per stage.

    Returns
    -------
    LawStudy
        Stages that could not run leave a note instead of raising.
    """
    started = time.perf_counter()
    say = progress or (lambda message: None)
    notes: list[str] = []
    infix = to_infix(law)
    parameter = law_parameter_of(law)
    nominal = {parameter: law.constant_values.get(parameter, 1.0), COUPLING: float(problem.network.c2)}

    def stage(what: str, compute: Callable[[], object]) -> object | None:
        say(f"law {index} ({infix}): {what}")
        try:
            return compute()
        except (CrystalboxError, ValueError, ArithmeticError, np.linalg.LinAlgError) as error:
            notes.append(f"{what}: {error}")
            logger.warning("law %d (%s): %s failed: %s", index, infix, what, error)
            return None

    if problem.network.size > settings.symbolic_size_limit:
        return _study_network(problem, law, index, nominal, parameter, trajectory, stage, notes, started)

    analysis = stage("simplification, averaging and equilibria", lambda: analyze(problem, law))
    result = LawStudy(index=index, law=law, analysis=analysis, law_parameter=parameter, nominal=nominal)
    if analysis is None:
        return replace(result, notes=tuple(notes), seconds=time.perf_counter() - started)

    names = (parameter, COUPLING) if problem.network.size >= 2 else (parameter,)
    prepared = stage("continuation set-up", lambda: _set_up(problem, law, names, notes))
    if prepared is None:
        return replace(result, notes=tuple(notes), seconds=time.perf_counter() - started)
    system, law_parameter, coupling = prepared
    law_bounds = (_interval(law_parameter.value, settings.law_parameter_span, settings.law_parameter_floor)
                  if law_parameter is not None else (0.0, 1.0))
    c0 = coupling.value if coupling is not None else 0.0
    coupling_bounds = (0.0, max(settings.coupling_span * c0, settings.coupling_floor))

    def run(parameter_object, bounds, fixed=None) -> ContinuationResult:
        return continuation(
            ContinuationProblem(system=system, parameter=parameter_object, bounds=bounds, fixed=fixed or {}),
            settings.continuation,
        )

    law_result = None
    if law_parameter is not None:
        law_result = stage(f"continuation in {parameter} over [{law_bounds[0]:.4g}, {law_bounds[1]:.4g}]",
                           lambda: run(law_parameter, law_bounds))
    # The families and the plane zoom in on where the special points are (the nominal
    # value found by the GP may lie far beyond them, as k = 1 does for the paper's law).
    zoom = law_bounds
    if law_result is not None:
        inner = [abs(p.value) for p in law_result.special_points
                 if law_bounds[0] < p.value < law_bounds[1] and abs(p.value) > 1e-9]
        if inner:
            reach = max(settings.zoom_margin * max(inner), settings.law_parameter_floor)
            reach = min(reach, law_bounds[1] - law_bounds[0])
            zoom = (-reach, 0.0) if law_parameter.value < 0 else (0.0, reach)
    coupling_result = None
    if coupling is not None:
        coupling_result = stage(f"continuation in c over [{coupling_bounds[0]:.4g}, {coupling_bounds[1]:.4g}]",
                                lambda: run(coupling, coupling_bounds))

    critical: list[CriticalPoint] = []
    for continued_result in (law_result, coupling_result):
        if continued_result is not None:
            critical.extend(critical_points(continued_result))

    law_family: list[tuple[float, ContinuationResult]] = []
    coupling_family: list[tuple[float, ContinuationResult]] = []
    if coupling is not None and law_parameter is not None:
        coupling_symbol = coupling.symbols[0]
        for fraction in settings.family_couplings:
            c_value = fraction * c0 if c0 else fraction * settings.coupling_floor / 2
            family = stage(f"continuation in {parameter} at c = {c_value:.4g}",
                           lambda c_value=c_value: run(law_parameter, zoom, {coupling_symbol: c_value}))
            if family is not None:
                law_family.append((c_value, family))
        first = next((c.value for c in critical if c.parameter == law_parameter.name), None)
        scale = abs(first) if first else abs(law_parameter.value)
        sign = -1.0 if law_parameter.value < 0 else 1.0
        for fraction in settings.family_fractions:
            p_value = sign * fraction * scale
            fixed = law_parameter.overrides(p_value)
            family = stage(f"continuation in c at {parameter} = {p_value:.4g}",
                           lambda fixed=fixed: run(coupling, coupling_bounds, fixed))
            if family is not None:
                coupling_family.append((p_value, family))

    curves: tuple[Curve, ...] = ()
    contours = None
    if coupling is not None and law_result is not None:
        if settings.two_parameter:
            one = ContinuationProblem(system=system, parameter=law_parameter, bounds=zoom)
            curves = stage(
                f"two-parameter continuation of the folds and Hopf points in (c, {parameter})",
                lambda: curves_of(one, [p for p in law_result.special_points if zoom[0] <= p.value <= zoom[1]], coupling,
                                  coupling_bounds, settings.continuation),
            ) or ()
        if settings.grid:
            contours = stage(
                f"contours over the (c, {parameter}) plane",
                lambda: contour_data(problem, law, (COUPLING, np.linspace(*coupling_bounds, settings.grid)),
                                     (parameter, np.linspace(*zoom, settings.grid)), settings.continuation),
            )

    if evaluate is not None and settings.confirmation is not None and critical:
        confirmed = stage(
            f"direct simulations around {len(critical)} critical value(s)",
            lambda: _confirm(problem, law, critical, evaluate, settings.confirmation),
        )
        if confirmed is not None:
            critical = confirmed

    floquet_result = None
    if settings.floquet is not None:
        floquet_result = stage("Floquet multipliers of the full system by shooting",
                               lambda: floquet(problem, law, settings.floquet))
    kuramoto = None
    if trajectory is not None:
        kuramoto = stage("Kuramoto order parameter, controlled and uncontrolled",
                         lambda: _kuramoto(problem, law, trajectory))

    return replace(
        result,
        law_continuation=law_result,
        coupling_continuation=coupling_result,
        law_family=tuple(law_family),
        coupling_family=tuple(coupling_family),
        curves=tuple(curves),
        contours=contours,
        critical=tuple(critical),
        floquet=floquet_result,
        kuramoto=kuramoto,
        notes=tuple(notes),
        seconds=time.perf_counter() - started,
    )


def _study_network(problem: Problem, law: ControlLaw, index: int, nominal: dict[str, float], parameter: str,
                   trajectory: TrajectoryFunction | None, stage: Callable, notes: list[str],
                   started: float) -> LawStudy:
    """A large network: the closed-form amplitude equations and their r against the simulation.

    Symbolic averaging, continuation and shooting grow steeply with N; for a law linear
    in the sensors (mean-field feedback) :mod:`analysis.network` has the averaged
    equations in closed form, and the prediction checked is the Kuramoto order parameter.
    """
    notes.append(
        f"{problem.network.size} oscillators: continuation, the (c, k) plane and the Floquet shooting are done for "
        "small networks only; a law linear in the sensors gets the closed-form averaged amplitude equations "
        "and their predicted Kuramoto r"
    )
    function = None if trajectory is None else (lambda candidate: trajectory(problem, candidate))
    comparison = stage("closed-form averaged amplitude equations and the predicted Kuramoto r",
                       lambda: compare_order_parameter(problem, law, trajectory_function=function))
    kuramoto = None
    if trajectory is not None:
        kuramoto = stage("Kuramoto order parameter, controlled and uncontrolled",
                         lambda: _kuramoto(problem, law, trajectory))
    return LawStudy(index=index, law=law, analysis=None, law_parameter=parameter, nominal=nominal,
                    order_parameter=comparison, kuramoto=kuramoto, notes=tuple(notes),
                    seconds=time.perf_counter() - started)


def _set_up(problem: Problem, law: ControlLaw, names: tuple[str, ...], notes: list[str]):
    """The averaged system with the law parameter and the coupling, either of which may be absent.

    A law parameter the averaged equations do not depend on (a constant law averages
    out at first order) is noted and left out; the coupling is still continued.
    """
    try:
        system, continued = continuation_parameters(problem, law, names)
        return system, continued[0], (continued[1] if len(continued) > 1 else None)
    except ConfigError as error:
        if len(names) < 2:
            raise
        notes.append(f"no continuation in {names[0]}: {error}")
        system, (coupling,) = continuation_parameters(problem, law, names[1:])
        return system, None, coupling


def _confirm(problem: Problem, law: ControlLaw, critical: Sequence[CriticalPoint], evaluate: Evaluator,
             settings: ConfirmationSettings) -> list[CriticalPoint]:
    """One batch of simulations for all critical values of all parameters."""
    confirmed: list[CriticalPoint] = []
    by_parameter: dict[str, list[CriticalPoint]] = {}
    for point in critical:
        by_parameter.setdefault(point.parameter, []).append(point)
    for name, points in by_parameter.items():
        values = [CriticalValue(parameter=name, value=p.value, observable=p.observable,
                                holds_below=p.locked_below if p.observable is Observable.SYNCHRONISED
                                else not p.locked_below,
                                meaning=p.meaning, oscillators=p.oscillators) for p in points]
        usable = [(p, v) for p, v in zip(points, values) if p.value != 0.0]
        checks = confirm_critical_values(
            [v for _, v in usable],
            lambda value, name=name: apply_parameter(problem, law, name, value),
            evaluate,
            settings,
        )
        by_point = {id(p): check for (p, _), check in zip(usable, checks)}
        confirmed.extend(replace(p, confirmation=by_point.get(id(p))) for p in points)
    return sorted(confirmed, key=lambda p: (p.parameter, p.value))
