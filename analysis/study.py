"""The study of a final front: everything the analysis service computes for each law.

For every law of a front, :func:`study_law` runs, in order:

1. simplification and classification (:func:`analysis.prepare_law`), then averaging;
2. the equilibria of the averaged system and their stability at the nominal parameters;
3. one-parameter continuation in the law's own constant (``k``), or in a gain ``γ`` on
   the law (``u → γ u``) when it has none, and in the coupling ``c``; the first Lyapunov
   coefficient of every Hopf point;
4. the limit cycles of the averaged system born at the Hopf points, continued to where a
   libration turns into a rotation or the period diverges (:mod:`analysis.cycles`), and
   the regime over each range from all attractors (:mod:`analysis.regimes`);
5. the harmonic balance of the full system's locked orbit, its convergence in the
   number of harmonics, and — where first-order averaging does not see the law
   parameter (cos ẋ1) — its continuation to the fold that predicts the critical value;
6. families: continuation in the law parameter at several fixed couplings and in the
   coupling at several fixed law-parameter values (the paper's figures against k and c);
7. two-parameter continuation of the located folds and Hopf points in the (c, law
   parameter) plane, and contour data of the stable locked state on a grid;
8. critical values: every edge of a region, predicted, and the full system's own value
   located by direct simulations next to it (:mod:`analysis.thresholds`); the
   difference is the averaging error;
9. the Floquet multipliers of the full system's periodic orbit at the nominal
   parameters (an independent stability verdict);
10. the Kuramoto order parameter r(t) of the controlled and the uncontrolled system.

A network of more than a few oscillators gets, instead of 1–9, the closed-form averaged
amplitude equations of a linear law and their predicted r against the simulated one.

Simulations go through injected callables (the command passes the compiled kernel or the
worker pool), so this module stays pure: results in, results out, progress through a
callback. Every stage returns a :class:`StageResult` (status, message, value): a stage
that fails for a law (an expression the averaging cannot treat, say) is a FAILED result
carrying the error, the stages that do not depend on it go on, and :class:`LawStudy` is
built once from the results. ``stage_started`` and ``stage_finished`` callbacks follow the
stages as they run: the analysis service studies each law of a published front in a child
process (:mod:`analysis.isolation`) and puts deadlines on them.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Generic, TypeVar

import numpy as np

from crystalbox import ConfigError, ControlLaw, CrystalboxError, Problem, to_infix
from crystalbox.evaluation import UNCONTROLLED
from crystalbox.evaluator import Evaluator
from crystalbox.frequency import kuramoto_order_parameter
from crystalbox.simulation import Trajectory

from .analyze import Analysis, analyze
from .arclength import ContinuationProblem, ContinuationSettings
from .branches import ContinuationResult, Curve, PointKind
from .continuation import Crystalbox
from .cycles import CycleSettings
from .engine import Engine, continue_equilibria
from .floquet import FloquetResult, FloquetSettings, floquet
from .network import OrderParameterComparison, compare_order_parameter
from .orbits import OrbitBranch, OrbitSettings
from .parameter_study import (
    SETTLED_SEARCH,
    BlindStudy,
    CycleFamily,
    HarmonicStudy,
    ThresholdEntry,
    averaging_sees,
    blind_regimes,
    cycles_of,
    harmonic_regimes,
    harmonic_study,
    orbit_torus,
    regimes_of,
    scanned_thresholds,
    thresholds_of,
)
from .parameters import GAIN, continuation_parameters
from .regimes import RegimeMap
from .symbolic import PreparedLaw, prepare_law
from .thresholds import ThresholdSettings
from .two_parameter import ContourData, contour_data, curves_of

logger = logging.getLogger(__name__)

#: Simulates one law on one problem and returns its trajectory (the compiled kernel's).
TrajectoryFunction = Callable[[Problem, ControlLaw], Trajectory]
#: Receives a progress message.
Progress = Callable[[str], None]

COUPLING = "c"
T = TypeVar("T")


class SimulationError(CrystalboxError):
    """A simulation a stage needs stopped early (its status is in the message)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class StudySettings:
    """What :func:`study_law` computes and how finely.

    Parameters
    ----------
    continuation
        Settings of the native kernels: the two-parameter curves, the corrections of the
        contour grid, and the native engine when ``engine`` is not given.
    engine
        The engine of every one-parameter continuation (the law parameter, the coupling,
        the families, the contour grid's rows): :class:`~analysis.engine.Engine`; by
        default the native :class:`~analysis.continuation.Crystalbox` with ``continuation``.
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
    cycles
        Settings of the continuation of the cycles born at the Hopf points; None skips
        them (the regimes then know the equilibria only).
    thresholds
        How the full system's own critical values are located by direct simulations next
        to the predicted ones; None skips them.
    orbits
        How the full system's periodic orbit is continued to the Neimark–Sacker point of an
        edge between a phase-locked state and a libration (both frequency-locked, so
        direct simulations cannot tell them apart by |ΔΩ|); None leaves that edge without
        a full-system value.
    harmonics
        Harmonics of the harmonic balance of the full system's locked orbit (its
        convergence is shown for 1, 3, …, ``harmonics``); it predicts the critical value of
        a law whose first-order average does not depend on the law parameter. 0 skips it.
    floquet
        Settings of the shooting; None skips it.
    symbolic_size_limit
        Networks with more oscillators get the closed-form amplitude equations of
        :mod:`analysis.network` and their predicted r instead (symbolic averaging of
        N = 10 takes minutes).
    """

    continuation: ContinuationSettings = ContinuationSettings()
    engine: Engine | None = None
    law_parameter_span: float = 2.0
    law_parameter_floor: float = 0.2
    zoom_margin: float = 1.5
    coupling_span: float = 5.0
    coupling_floor: float = 0.1
    family_couplings: tuple[float, ...] = (0.0, 1.0, 2.0)
    family_fractions: tuple[float, ...] = (0.5, 1.0, 1.5)
    grid: int = 11
    two_parameter: bool = True
    cycles: CycleSettings | None = CycleSettings()
    thresholds: ThresholdSettings | None = SETTLED_SEARCH
    orbits: OrbitSettings | None = OrbitSettings()
    harmonics: int = 7
    floquet: FloquetSettings | None = FloquetSettings()
    symbolic_size_limit: int = 4

    def __post_init__(self) -> None:
        if not (self.law_parameter_span > 0 and self.law_parameter_floor > 0):
            raise ValueError("law_parameter_span and law_parameter_floor must be > 0")
        if not (self.coupling_span > 0 and self.coupling_floor > 0):
            raise ValueError("coupling_span and coupling_floor must be > 0")
        if self.grid < 0 or self.grid == 1:
            raise ValueError(f"grid must be 0 (off) or >= 2 points per axis, got {self.grid}")
        if isinstance(self.harmonics, bool) or not isinstance(self.harmonics, int) or not 0 <= self.harmonics <= 32:
            raise ValueError(f"harmonics must be in 0..32 (0: no harmonic balance), got {self.harmonics}")
        if self.engine is None:
            object.__setattr__(self, "engine", Crystalbox(self.continuation))
        elif not isinstance(self.engine, Engine):
            raise ValueError(f"engine must have a name and run(problem, starts=...), got {self.engine!r}")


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


class StageStatus(enum.StrEnum):
    """How a stage of :func:`study_law` ended; :attr:`explanation` says what that means."""

    OK = "ok"
    FAILED = "failed"  # it raised a numerical or input error; the message is the error
    SKIPPED = "skipped"  # it does not apply to this law or problem; the message says why

    @property
    def explanation(self) -> str:
        """A readable sentence for reports."""
        return _STATUS_EXPLANATIONS[self]


_STATUS_EXPLANATIONS = {
    StageStatus.OK: "computed",
    StageStatus.FAILED: "failed: the stage raised an error for this law (the message is the error); the others ran",
    StageStatus.SKIPPED: "skipped: the stage does not apply to this law or problem (the message says why)",
}


class Stage(enum.StrEnum):
    """The stages of :func:`study_law` (see the module docstring), and the service's own around them."""

    SIMPLIFICATION = "simplification"  # folding, simplification and classification (sympy)
    ANALYSIS = "analysis"  # averaging and equilibria
    SET_UP = "set_up"  # the averaged system with the continuation parameters
    LAW_CONTINUATION = "law_continuation"
    COUPLING_CONTINUATION = "coupling_continuation"
    LAW_FAMILY = "law_family"  # one per fixed coupling
    COUPLING_FAMILY = "coupling_family"  # one per fixed law-parameter value
    CURVES = "curves"
    CONTOURS = "contours"
    CYCLES = "cycles"  # the averaged system's cycles from its Hopf points
    REGIMES = "regimes"  # locked, libration, drifting, quenched over each parameter's range
    HARMONIC_BALANCE = "harmonic_balance"
    ORBITS = "orbits"  # the full system's periodic orbit continued where averaging does not see the law
    THRESHOLDS = "thresholds"  # the full system's own critical values by direct simulations
    FLOQUET = "floquet"
    KURAMOTO = "kuramoto"
    ORDER_PARAMETER = "order_parameter"
    # The analysis service's steps around a law's study (analysis.service, analysis.isolation):
    ADMISSION = "admission"  # the law against the service's own limits (tree, nodes per front, names, deadline)
    START = "start"  # the isolated process starting and opening its evaluator
    REPORT = "report"  # the law's figures and report section


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StageResult(Generic[T]):
    """What one stage of :func:`study_law` returned: failure is data.

    Attributes
    ----------
    stage
        Which stage.
    title
        What it computed, e.g. ``"continuation in k over [0, 2]"``.
    status
        OK, FAILED or SKIPPED.
    message
        Why it failed or was skipped ("" when OK).
    value
        The stage's result when OK, else None. A family member's value is
        ``(fixed value, ContinuationResult)``.
    seconds
        Wall time of the stage.
    """

    stage: Stage
    title: str
    status: StageStatus
    message: str = ""
    value: T | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status is StageStatus.OK

    def to_json(self) -> dict:
        """``{stage, title, status, message, seconds}`` (the value is recorded by its own key)."""
        return {"stage": str(self.stage), "title": self.title, "status": str(self.status),
                "message": self.message or None, "seconds": self.seconds}

    @classmethod
    def from_json(cls, data: object) -> StageResult:
        """A result without its value from :meth:`to_json` data, every field checked.

        Raises
        ------
        ValueError
            On anything but a map of the five keys with their types (a known stage and status).
        """
        if not isinstance(data, dict) or set(data) != {"stage", "title", "status", "message", "seconds"}:
            raise ValueError("a stage result is a map of stage, title, status, message and seconds")
        title, message, seconds = data["title"], data["message"], data["seconds"]
        if not isinstance(title, str) or not (message is None or isinstance(message, str)):
            raise ValueError("a stage result's title and message are strings")
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
            raise ValueError("a stage result's seconds are a finite number")
        return cls(stage=Stage(data["stage"]), title=title[:_MAX_TITLE], status=StageStatus(data["status"]),
                   message=(message or "")[:_MAX_MESSAGE], seconds=float(seconds))


_MAX_TITLE = 300
_MAX_MESSAGE = 2000


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LawStudy:
    """Everything computed for one law, built once from its stage results.

    The values (``analysis``, ``law_continuation``, ...) are read off :attr:`stages`:
    None (or empty) where a stage failed, was skipped or was not requested.
    ``regimes`` are the regimes over each parameter's range (from the averaged system, or
    for a law averaging does not see from the full system's orbit or harmonic balance);
    ``critical`` holds one entry per edge of a region of every parameter: the predicted
    value and, when the threshold stage ran, the full system's own.
    """

    index: int
    law: ControlLaw
    law_parameter: str | None
    nominal: dict[str, float]
    stages: tuple[StageResult, ...]
    critical: tuple[ThresholdEntry, ...] = ()
    regimes: tuple[RegimeMap, ...] = ()
    seconds: float = 0.0

    @property
    def infix(self) -> str:
        return to_infix(self.law)

    def _value(self, stage: Stage):
        return next((s.value for s in self.stages if s.stage is stage and s.ok), None)

    def _family(self, stage: Stage) -> tuple[tuple[float, ContinuationResult], ...]:
        return tuple(s.value for s in self.stages if s.stage is stage and s.ok and s.value is not None)

    @property
    def prepared(self) -> PreparedLaw | None:
        return self._value(Stage.SIMPLIFICATION)

    @property
    def analysis(self) -> Analysis | None:
        return self._value(Stage.ANALYSIS)

    @property
    def law_continuation(self) -> ContinuationResult | None:
        return self._value(Stage.LAW_CONTINUATION)

    @property
    def coupling_continuation(self) -> ContinuationResult | None:
        return self._value(Stage.COUPLING_CONTINUATION)

    @property
    def law_family(self) -> tuple[tuple[float, ContinuationResult], ...]:
        return self._family(Stage.LAW_FAMILY)

    @property
    def coupling_family(self) -> tuple[tuple[float, ContinuationResult], ...]:
        return self._family(Stage.COUPLING_FAMILY)

    @property
    def curves(self) -> tuple[Curve, ...]:
        return tuple(self._value(Stage.CURVES) or ())

    @property
    def contours(self) -> ContourData | None:
        return self._value(Stage.CONTOURS)

    @property
    def cycles(self) -> tuple[CycleFamily, ...]:
        """The averaged cycles of each continued parameter."""
        return tuple(self._value(Stage.CYCLES) or ())


    @property
    def harmonic_balance(self) -> HarmonicStudy | None:
        return self._value(Stage.HARMONIC_BALANCE)

    @property
    def blind(self) -> BlindStudy | None:
        """What decides the law parameter where first-order averaging does not see it."""
        return self._value(Stage.ORBITS)

    @property
    def orbit(self) -> OrbitBranch | None:
        """The full system's periodic orbit continued in the law parameter (where averaging is blind to it)."""
        return None if self.blind is None else self.blind.orbit

    @property
    def floquet(self) -> FloquetResult | None:
        return self._value(Stage.FLOQUET)

    @property
    def kuramoto(self) -> KuramotoTrace | None:
        return self._value(Stage.KURAMOTO)

    @property
    def order_parameter(self) -> OrderParameterComparison | None:
        return self._value(Stage.ORDER_PARAMETER)

    @property
    def unsuccessful(self) -> tuple[StageResult, ...]:
        """The stages that failed or were skipped, in the order they ran."""
        return tuple(s for s in self.stages if not s.ok)

    @property
    def notes(self) -> tuple[str, ...]:
        """``"title: status: message"`` of every stage that failed or was skipped."""
        return tuple(f"{s.title}: {s.status}: {s.message}" for s in self.unsuccessful)


def stopped_study(problem: Problem, law: ControlLaw, *, index: int, stages: Sequence[StageResult],
                  seconds: float) -> LawStudy:
    """The study of a law whose analysis stopped (a deadline, a crash): the stages it reported, no values.

    ``stages`` are the results known (the last one usually the FAILED stage that was
    running); the report shows the failed ones and the record lists them all.
    """
    parameter = law_parameter_of(law)
    nominal = {parameter: law.constant_values.get(parameter, 1.0), COUPLING: float(problem.network.c2)}
    return LawStudy(index=index, law=law, law_parameter=parameter, nominal=nominal,
                    stages=tuple(replace(s, value=None) for s in stages), seconds=seconds)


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


def _kuramoto(problem: Problem, law: ControlLaw, trajectory: TrajectoryFunction) -> KuramotoTrace:
    """r(t) of both simulations; raises :class:`SimulationError` (a FAILED stage) when one stopped early."""
    controlled = trajectory(problem, law)
    uncontrolled = trajectory(problem, UNCONTROLLED)
    for which, simulated in (("controlled", controlled), ("uncontrolled", uncontrolled)):
        if not simulated.status.ok:
            raise SimulationError(f"the {which} simulation stopped: {simulated.status.code}: "
                                  f"{simulated.status.message}")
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
    evaluator: Evaluator | None = None,
    trajectory: TrajectoryFunction | None = None,
    progress: Progress | None = None,
    stage_started: Callable[[Stage, str], None] | None = None,
    stage_finished: Callable[[StageResult], None] | None = None,
) -> LawStudy:
    """Run every stage of the module docstring for one law.

    Parameters
    ----------
    problem
        The problem the law was found on (nominal parameters).
    law
        The law with its constant values.
    settings
        What to compute, and the continuation engine.
    index
        The law's position on its front (for reports).
    evaluator
        Runs the threshold searches' simulations (:class:`crystalbox.evaluator.Evaluator`); None skips them.
    trajectory
        Simulates one law for the Kuramoto traces; None skips them.
    progress
        Receives one message per stage.
    stage_started, stage_finished
        Called with ``(stage, title)`` as a stage starts and with its result (a skipped
        stage's too) as it ends.

    Returns
    -------
    LawStudy
        One :class:`StageResult` per stage run; a stage that fails is a FAILED result
        with the error as its message, and the stages that do not depend on it go on.
    """
    started = time.perf_counter()
    say = progress or (lambda message: None)
    infix = to_infix(law)
    parameter = law_parameter_of(law)
    nominal = {parameter: law.constant_values.get(parameter, 1.0), COUPLING: float(problem.network.c2)}
    stages: list[StageResult] = []

    def stage(which: Stage, title: str, compute: Callable[[], object]) -> StageResult:
        say(f"law {index} ({infix}): {title}")
        if stage_started is not None:
            stage_started(which, title)
        began = time.perf_counter()
        try:
            value = compute()
        except (CrystalboxError, ValueError, ArithmeticError, np.linalg.LinAlgError) as error:
            logger.warning("law %d (%s): %s failed: %s", index, infix, title, error)
            result = StageResult(stage=which, title=title, status=StageStatus.FAILED, message=str(error),
                                 seconds=time.perf_counter() - began)
        else:
            result = StageResult(stage=which, title=title, status=StageStatus.OK, value=value,
                                 seconds=time.perf_counter() - began)
        stages.append(result)
        if stage_finished is not None:
            stage_finished(result)
        return result

    def skipped(which: Stage, title: str, why: str) -> None:
        stages.append(StageResult(stage=which, title=title, status=StageStatus.SKIPPED, message=why))
        if stage_finished is not None:
            stage_finished(stages[-1])

    def done(critical: Sequence[ThresholdEntry] = (), regimes: Sequence[RegimeMap] = ()) -> LawStudy:
        return LawStudy(index=index, law=law, law_parameter=parameter, nominal=nominal, stages=tuple(stages),
                        critical=tuple(critical), regimes=tuple(regimes), seconds=time.perf_counter() - started)

    if problem.network.size > settings.symbolic_size_limit:
        _study_network(problem, law, trajectory, stage, skipped)
        return done()

    # Simplification is a stage of its own: sympy's time grows steeply with the tree, and
    # the service gives it a deadline of its own.
    prepared_law = stage(Stage.SIMPLIFICATION, "simplification and classification",
                         lambda: prepare_law(law, problem))
    if not prepared_law.ok:
        return done()
    analysis = stage(Stage.ANALYSIS, "averaging and equilibria",
                     lambda: analyze(problem, law, prepared=prepared_law.value))
    if not analysis.ok:
        return done()
    names = (parameter, COUPLING) if problem.network.size >= 2 else (parameter,)
    prepared = stage(Stage.SET_UP, "continuation set-up",
                     lambda: _set_up(problem, law, names))
    if not prepared.ok:
        return done()
    system, law_parameter, coupling, unusable = prepared.value
    law_bounds = (_interval(law_parameter.value, settings.law_parameter_span, settings.law_parameter_floor)
                  if law_parameter is not None else (0.0, 1.0))
    c0 = coupling.value if coupling is not None else 0.0
    coupling_bounds = (0.0, max(settings.coupling_span * c0, settings.coupling_floor))

    def run(parameter_object, bounds, fixed=None) -> ContinuationResult:
        continued = ContinuationProblem(system=system, parameter=parameter_object, bounds=bounds, fixed=fixed or {})
        return continue_equilibria(continued, engine=settings.engine)

    law_title = f"continuation in {parameter} over [{law_bounds[0]:.4g}, {law_bounds[1]:.4g}]"
    if law_parameter is not None and not _sees(problem, ContinuationProblem(
            system=system, parameter=law_parameter, bounds=law_bounds)):
        # cos ẋ1: the gain stays a symbol of the quadrature, but the averages do not change with it.
        law_parameter, unusable = None, (f"the averaged equations do not change with {parameter} (the law's "
                                         "first harmonic vanishes on every orbit)")
    if law_parameter is not None:
        law_result = stage(Stage.LAW_CONTINUATION, law_title, lambda: run(law_parameter, law_bounds)).value
    else:
        skipped(Stage.LAW_CONTINUATION, law_title, f"no continuation in {parameter}: {unusable}")
        law_result = None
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
        coupling_result = stage(Stage.COUPLING_CONTINUATION,
                                f"continuation in c over [{coupling_bounds[0]:.4g}, {coupling_bounds[1]:.4g}]",
                                lambda: run(coupling, coupling_bounds)).value

    continued = [(p, bounds, result) for p, bounds, result in ((law_parameter, law_bounds, law_result),
                                                               (coupling, coupling_bounds, coupling_result))
                 if result is not None]

    def polar(parameter_object, bounds) -> ContinuationProblem:
        return ContinuationProblem(system=system, parameter=parameter_object, bounds=bounds)

    families: tuple[CycleFamily, ...] = ()
    if settings.cycles is not None and continued:
        families = stage(Stage.CYCLES, "limit cycles of the averaged system born at its Hopf points",
                         lambda: tuple(cycles_of(problem, law, polar(p, bounds), result, settings.cycles)
                                       for p, bounds, result in continued)).value or ()
    cycles_by_parameter = {family.parameter: family.cycles for family in families}
    maps: list[RegimeMap] = []
    if continued:
        maps += stage(Stage.REGIMES, "regimes from all attractors (phase-locked, libration, drifting, quenched)",
                      lambda: tuple(regimes_of(problem, polar(p, bounds), result,
                                               cycles_by_parameter.get(result.parameter, ()))
                                    for p, bounds, result in continued)).value or ()

    blind = law_parameter is None and problem.network.size >= 2
    if settings.harmonics and problem.network.size >= 2:
        # The cheap step between averaging and the full orbit; where first-order averaging
        # cannot see the law parameter (cos ẋ1) it is continued to its fold.
        title = (f"harmonic balance of the locked orbit (1 to {settings.harmonics} harmonics)"
                 + (f" and its continuation in {parameter}" if blind else ""))
        stage(Stage.HARMONIC_BALANCE, title,
              lambda: harmonic_study(problem, law, parameter, law_bounds, settings.harmonics, blind))
    if blind:
        # The full system's periodic orbit decides stability where averaging is blind.
        balanced = next((s.value for s in stages if s.stage is Stage.HARMONIC_BALANCE and s.ok), None)
        harmonic_branch = None if balanced is None else balanced.branch
        if settings.orbits is not None:
            decided = stage(Stage.ORBITS, f"the full system's periodic orbit continued in {parameter}",
                            lambda: blind_regimes(problem, law, parameter, law_bounds, 0, settings.orbits,
                                                  harmonic=balanced)).value
            if decided is not None and decided.regimes is not None:
                maps.append(decided.regimes)
        elif harmonic_branch is not None:
            # Without the orbit, the harmonic balance's regimes (the locked orbit's existence).
            harmonic_map = harmonic_regimes(parameter, law_bounds, harmonic_branch)
            if harmonic_map is not None:
                maps.append(harmonic_map)

    if coupling is not None and law_parameter is not None:
        coupling_symbol = coupling.symbols[0]
        for fraction in settings.family_couplings:
            c_value = fraction * c0 if c0 else fraction * settings.coupling_floor / 2
            stage(Stage.LAW_FAMILY, f"continuation in {parameter} at c = {c_value:.4g}",
                  lambda c_value=c_value: (c_value, run(law_parameter, zoom, {coupling_symbol: c_value})))
        first = next((edge.value for m in maps if m.parameter == law_parameter.name for edge in m.edges
                      if edge.value != 0), None)
        scale = abs(first) if first else abs(law_parameter.value)
        sign = -1.0 if law_parameter.value < 0 else 1.0
        for fraction in settings.family_fractions:
            p_value = sign * fraction * scale
            fixed = law_parameter.overrides(p_value)
            stage(Stage.COUPLING_FAMILY, f"continuation in c at {parameter} = {p_value:.4g}",
                  lambda p_value=p_value, fixed=fixed: (p_value, run(coupling, coupling_bounds, fixed)))

    if coupling is not None and law_result is not None:
        if settings.two_parameter:
            stage(Stage.CURVES, f"two-parameter continuation of the folds and Hopf points in (c, {parameter})",
                  lambda: _curves(system, law_parameter, zoom, law_result, coupling, coupling_bounds,
                                  [(law_parameter.value, coupling_result)] + [
                                      s.value for s in stages if s.stage is Stage.COUPLING_FAMILY and s.ok],
                                  settings.continuation))
        if settings.grid:
            stage(Stage.CONTOURS, f"contours over the (c, {parameter}) plane",
                  lambda: contour_data(problem, law, (COUPLING, np.linspace(*coupling_bounds, settings.grid)),
                                       (parameter, np.linspace(*zoom, settings.grid)), settings.continuation,
                                       engine=settings.engine))

    critical: tuple[ThresholdEntry, ...] = tuple(
        entry for m in maps for entry in thresholds_of(problem, law, m, None))
    if evaluator is not None and settings.thresholds is not None and any(m.edges for m in maps):
        located = stage(Stage.THRESHOLDS,
                        f"the full system's own values of {sum(len(m.edges) for m in maps)} critical value(s) "
                        "by direct simulations",
                        lambda: tuple(entry for m in maps
                                      for entry in thresholds_of(problem, law, m, evaluator, settings.thresholds,
                                                                 torus=None if settings.orbits is None else
                                                                 orbit_torus(problem, law, m, settings.orbits))))
        if located.ok:
            critical = located.value
    if (blind and evaluator is not None and settings.thresholds is not None
            and not any(m.parameter == parameter for m in maps)):
        scanned = stage(Stage.THRESHOLDS, f"a scan of direct simulations in {parameter} (nothing predicts its "
                        "critical values)",
                        lambda: scanned_thresholds(problem, law, parameter, law_bounds, evaluator, settings.thresholds,
                                                   why="neither averaging nor the full system's periodic orbit "
                                                       "decides it"))
        if scanned.ok:
            critical = critical + scanned.value

    if settings.floquet is not None:
        stage(Stage.FLOQUET, "Floquet multipliers of the full system by shooting",
              lambda: floquet(problem, law, settings.floquet))
    if trajectory is not None:
        stage(Stage.KURAMOTO, "Kuramoto order parameter, controlled and uncontrolled",
              lambda: _kuramoto(problem, law, trajectory))
    return done(critical, maps)


def _sees(problem: Problem, polar: ContinuationProblem) -> bool:
    """:func:`~analysis.parameter_study.averaging_sees`, True where it cannot tell (a numerical error)."""
    try:
        return averaging_sees(problem, polar)
    except (CrystalboxError, ValueError, ArithmeticError, np.linalg.LinAlgError):
        return True


def _curves(system, law_parameter, zoom, law_result: ContinuationResult, coupling, coupling_bounds,
            coupling_results: Sequence[tuple[float, ContinuationResult | None]],
            settings: ContinuationSettings) -> tuple[Curve, ...]:
    """Fold and Hopf curves in the (c, law parameter) plane from the points of every continuation.

    The law parameter's own points seed curves first; then each fold or Hopf point of a
    continuation in c (at the nominal law parameter and at each family value) that no
    curve passes through (within a thousandth of the plane) seeds one of its own, so that a
    fold met only at another value of the law parameter is drawn too.
    """
    one = ContinuationProblem(system=system, parameter=law_parameter, bounds=zoom)
    curves = list(curves_of(one, [p for p in law_result.special_points if zoom[0] <= p.value <= zoom[1]],
                            coupling, coupling_bounds, settings))
    width = np.array([coupling_bounds[1] - coupling_bounds[0], zoom[1] - zoom[0]])

    def passes(curve: Curve, here: np.ndarray) -> bool:
        """Whether the curve's polyline (in the plane scaled to unit width) passes within 1e-2 of ``here``."""
        columns = [curve.parameters.index(coupling.name), curve.parameters.index(law_parameter.name)]
        line = curve.values[:, columns] / width
        if len(line) < 2:
            return bool(len(line)) and float(np.max(np.abs(line[0] - here))) < 1e-2
        a, b = line[:-1], line[1:]
        span = b - a
        share = np.clip(np.sum((here - a) * span, axis=1) / np.maximum(np.sum(span * span, axis=1), 1e-300), 0, 1)
        return float(np.min(np.linalg.norm(a + share[:, None] * span - here, axis=1))) < 1e-2

    if zoom[0] <= 0.0 <= zoom[1]:
        # Without the law (its parameter at 0) the coupled pair has its own folds (Adler's
        # c = Δν): their curves show where the law's locking region meets them.
        bare = ContinuationProblem(system=system, parameter=coupling, bounds=coupling_bounds,
                                   fixed=law_parameter.overrides(0.0))
        coupling_results = [*coupling_results, (0.0, continue_equilibria(bare, engine=Crystalbox(settings)))]
    for value, result in coupling_results:
        if result is None or not zoom[0] <= value <= zoom[1]:
            continue
        # The law parameter at this family's value, so that the curve starts where the point was found.
        shifted = replace(law_parameter, value=value,
                          base=tuple((name, law_parameter.overrides(value)[name]) for name, _ in law_parameter.base))
        other = ContinuationProblem(system=system, parameter=coupling, bounds=coupling_bounds, fixed=result.fixed)
        for point in result.special_points:
            if point.kind not in (PointKind.FOLD, PointKind.HOPF) or not point.located:
                continue
            here = np.array([point.value, value]) / width
            if not any(curve.kind is point.kind and passes(curve, here) for curve in curves):
                curves += curves_of(other, [point], shifted, zoom, settings)
    return tuple(curves)


def _study_network(problem: Problem, law: ControlLaw, trajectory: TrajectoryFunction | None, stage: Callable,
                   skipped: Callable) -> None:
    """A large network: the closed-form amplitude equations and their r against the simulation.

    Symbolic averaging, continuation and shooting grow steeply with N; for a law linear
    in the sensors (mean-field feedback) :mod:`analysis.network` has the averaged
    equations in closed form, and the prediction checked is the Kuramoto order parameter.
    """
    skipped(Stage.ANALYSIS, "simplification, averaging, equilibria and continuation",
            f"{problem.network.size} oscillators: continuation, the (c, k) plane and the Floquet shooting are done "
            "for small networks only; a law linear in the sensors gets the closed-form averaged amplitude "
            "equations and their predicted Kuramoto r")
    function = None if trajectory is None else (lambda candidate: trajectory(problem, candidate))
    stage(Stage.ORDER_PARAMETER, "closed-form averaged amplitude equations and the predicted Kuramoto r",
          lambda: compare_order_parameter(problem, law, trajectory_function=function))
    if trajectory is not None:
        stage(Stage.KURAMOTO, "Kuramoto order parameter, controlled and uncontrolled",
              lambda: _kuramoto(problem, law, trajectory))


def _set_up(problem: Problem, law: ControlLaw, names: tuple[str, ...]):
    """The averaged system with the law parameter and the coupling, either of which may be absent.

    Returns ``(system, law parameter or None, coupling or None, why the law parameter is
    unusable or "")``. A law parameter the averaged equations do not depend on (a constant
    law averages out at first order) is left out; the coupling is still continued.
    """
    try:
        system, continued = continuation_parameters(problem, law, names)
        return system, continued[0], (continued[1] if len(continued) > 1 else None), ""
    except ConfigError as error:
        if len(names) < 2:
            raise
        system, (coupling,) = continuation_parameters(problem, law, names[1:])
        return system, None, coupling, str(error)
