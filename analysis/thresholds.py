"""The full system's own critical values, located by k-section on direct simulations.

The averaged equations predict a parameter value ``p*`` where the regime changes (a fold
of the locked state, the end of a libration cycle, Adler's ``c = Δω``). First-order
averaging has an error, and two critical values of the averaged system can lie closer
together than a fixed ±10 % check can tell apart (the Hopf point at k = 0.0312 and the
cycle end near k = 0.028 of the desync preset). :func:`locate_threshold` therefore finds
the value where the *full* system's regime changes, next to ``p*``, to a relative
tolerance (1e-3 by default), and reports the difference as the averaging error.

Regime of one simulation
------------------------
:func:`full_regime` reads one :class:`crystalbox.Evaluation`:

``failed``
    The integration failed (a penalty other than ``no_frequency``).
``quenched``
    An oscillator is flagged ``quenched:j`` or ``no_frequency:j``, or its amplitude is
    below ``measure.quench_fraction`` of the free van der Pol amplitude ``2/√β_j`` (for an
    evaluator that does not flag quenching).
``drifting``
    Phase slips occur over the analysed window: the number of 2π slips of θ1 − θ0 is
    ``|Ω0 − Ω1|·T_window/2π`` (:func:`phase_slips`; for N > 2 the extreme pair), and one
    or more means drifting.
``locked``
    Otherwise. A libration of the averaged system (ψ oscillating without slipping) is
    locked in this sense: the pair shares one observed frequency.

The observed frequencies count zero crossings over the window the measure analyses
(:func:`analysed_window`: the whole sample span for the ``paper`` measure, the part after
``transient_fraction`` for ``robust``), so a difference of ``k`` crossings is ``k/2``
slips. A single crossing's difference (``|ΔΩ| = π/T_window``, the measure's resolution)
comes from where the window cuts a locked pair's phase offset, not from a slip, so the
count is the nearest whole number with a half rounded down.

Search
------
1. Bracket: simulate ``p*`` and ``p*·(1 ± r)`` for growing ``r`` (``bracket_offsets``,
   mirrored for ``p* < 0``, ``p* ± r·absolute_scale`` when a scale is set, which ``p* = 0``
   needs), one offset a round, until two neighbouring values show different regimes
   (``lower_regime`` below and ``upper_regime`` above when they are given). The bracket
   is that neighbouring pair, the tightest found.
2. Refine by k-section: each round simulates ``batch`` equally spaced values inside the
   bracket in one :func:`crystalbox.evaluator.evaluate_pairs` call (a worker pool runs
   them in parallel) and keeps the sub-interval where the regime changes, until the
   bracket is at most ``relative_tolerance·|value|`` wide. A round shrinks it
   ``batch + 1`` times.

A failed simulation is a regime like the others (an edge between ``locked`` and
``failed`` is an edge); give ``lower_regime``/``upper_regime`` to search for a given one.
The search never invents a value: no change within the widest offset is
``not_found``, more than one change inside a bracket (several edges close together) is
``several_edges``, both with ``full_system = NaN``; a search stopped by its budget before
the tolerance is ``budget_exhausted`` and keeps the midpoint of its bracket.

Bias of a finite window
-----------------------
Just past a saddle-node of the locked state the slip period diverges like
``1/√|p − p*|``. A simulation of length ``T`` sees a slip only when the slip period is
shorter than about ``T``, so the located edge is where the slip period equals ~``T``;
it lies on the drifting side of the true one, at a distance that falls like ``1/T²``.
``window_factor`` lengthens every simulation (the sample spacing and step budget scale
with it) to locate such an edge closer. The same holds for a quench edge: an amplitude
that decays slowly is flagged once it falls below the quench fraction within ``T``.

Simulations go through an injected :class:`crystalbox.evaluator.Evaluator`; nothing
here touches the bus, files or the clock. :func:`locate_thresholds` runs several
searches with their rounds merged: one batch per round for all of them.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, replace

from crystalbox import ControlLaw, Evaluation, Problem
from crystalbox.evaluation import NO_FREQUENCY
from crystalbox.evaluator import Evaluator, evaluate_pairs
from crystalbox.frequency import FrequencyMeasure, transient_start
from crystalbox.records import json_number

Apply = Callable[[float], tuple[Problem, ControlLaw]]
"""The full problem and law at a value of the parameter (:func:`analysis.parameters.apply_parameter`)."""

# Slip estimates within this of a half are rounded down (floating-point noise on ΔN/2).
_HALF_SLIP_SLACK = 1e-9


class FullRegime(enum.StrEnum):
    """The full system's regime in one simulation (see the module docstring)."""

    LOCKED = "locked"
    DRIFTING = "drifting"
    QUENCHED = "quenched"
    FAILED = "failed"


class ThresholdStatus(enum.StrEnum):
    """How a search ended.

    ``located``
        The bracket is within the tolerance; ``full_system`` is its midpoint.
    ``not_found``
        No regime change (of the requested kind) within the widest offset.
    ``several_edges``
        The regime changes more than once between neighbouring brackets' values: which
        edge is meant cannot be told.
    ``budget_exhausted``
        ``max_rounds`` or ``max_simulations`` stopped the refinement; the bracket is
        real but wider than the tolerance.
    """

    LOCATED = "located"
    NOT_FOUND = "not_found"
    SEVERAL_EDGES = "several_edges"
    BUDGET_EXHAUSTED = "budget_exhausted"


@dataclass(frozen=True, slots=True, kw_only=True)
class ThresholdSettings:
    """How to bracket and refine a threshold.

    Parameters
    ----------
    relative_tolerance
        Stop when the bracket is at most this times ``|value|`` wide (``value`` the
        bracket's midpoint; with ``absolute_scale`` set, ``max(|value|, absolute_scale)``).
    batch
        Values simulated inside the bracket per refinement round (one batch).
    bracket_offsets
        Growing offsets ``r``: values ``p* ± r·|p*|`` (or ``p* ± r·absolute_scale``).
        Offsets below 1 keep the sign of ``p*``.
    absolute_scale
        If set, offsets are ``r·absolute_scale`` instead of ``r·|p*|``; needed for ``p* = 0``.
    max_rounds
        Most refinement rounds per threshold.
    max_simulations
        Most simulations per threshold (bracketing included).
    window_factor
        Lengthen every simulation's window ``t_end − t_start`` by this factor (≥ 1).
    settle
        If set, score every simulation with the ``robust`` measure over its trailing
        ``1 − settle`` (its ``transient_fraction`` = ``settle``): the slips of the approach
        to the attractor are then not counted, only those of the regime itself (a pair
        that locks after a few slips is locked). None keeps the problem's own measure.
        With ``window_factor = 2`` and ``settle = 0.5`` the analysed window keeps its length.

    Raises
    ------
    ValueError
        Naming the setting and what it must be.
    """

    relative_tolerance: float = 1e-3
    batch: int = 7
    bracket_offsets: tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.4)
    absolute_scale: float | None = None
    max_rounds: int = 20
    max_simulations: int = 200
    window_factor: float = 1.0
    settle: float | None = None

    def __post_init__(self) -> None:
        if not (_is_real(self.relative_tolerance) and 0 < self.relative_tolerance < 1):
            raise ValueError(f"ThresholdSettings.relative_tolerance must be in (0, 1), got {self.relative_tolerance!r}")
        for name, minimum in (("batch", 1), ("max_rounds", 1), ("max_simulations", 3)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"ThresholdSettings.{name} must be an integer >= {minimum}, got {value!r}")
        offsets = self.bracket_offsets
        if (not isinstance(offsets, tuple) or not offsets
                or not all(_is_real(r) and r > 0 for r in offsets)
                or any(b <= a for a, b in zip(offsets, offsets[1:]))):
            raise ValueError("ThresholdSettings.bracket_offsets must be a non-empty tuple of finite, positive, "
                             f"strictly increasing numbers, got {offsets!r}")
        if self.absolute_scale is not None and not (_is_real(self.absolute_scale) and self.absolute_scale > 0):
            raise ValueError(f"ThresholdSettings.absolute_scale must be > 0 or None, got {self.absolute_scale!r}")
        if self.settle is not None and not (_is_real(self.settle) and 0 <= self.settle < 0.95):
            raise ValueError(f"ThresholdSettings.settle must be in [0, 0.95) or None, got {self.settle!r}")
        if not (_is_real(self.window_factor) and self.window_factor >= 1):
            raise ValueError(f"ThresholdSettings.window_factor must be a finite number >= 1, got {self.window_factor!r}")
        # Bracketing alone simulates p* and two values per offset.
        if self.max_simulations < 1 + 2 * len(offsets):
            raise ValueError(f"ThresholdSettings.max_simulations = {self.max_simulations} cannot cover the "
                             f"{1 + 2 * len(offsets)} bracketing simulations of {len(offsets)} offsets")

    def scale(self, predicted: float) -> float:
        """The unit of the offsets around ``predicted``.

        Raises
        ------
        ValueError
            For a non-finite ``predicted``, or ``predicted = 0`` without ``absolute_scale``.
        """
        if not math.isfinite(predicted):
            raise ValueError(f"the predicted value must be finite, got {predicted}")
        if self.absolute_scale is not None:
            return self.absolute_scale
        if predicted == 0:
            raise ValueError("relative offsets around p* = 0 are empty: set ThresholdSettings.absolute_scale")
        return abs(predicted)

    def tolerance(self, value: float) -> float:
        """The bracket width accepted at ``value``."""
        size = abs(value) if self.absolute_scale is None else max(abs(value), self.absolute_scale)
        return self.relative_tolerance * size


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True, slots=True, kw_only=True)
class ThresholdSearch:
    """One threshold to locate: next to ``predicted``, optionally of a given kind.

    ``lower_regime``/``upper_regime`` are the regimes expected just below/above it
    (None: any change).
    """

    predicted: float
    lower_regime: FullRegime | None = None
    upper_regime: FullRegime | None = None

    def __post_init__(self) -> None:
        if not _is_real(self.predicted):
            raise ValueError(f"ThresholdSearch.predicted must be a finite number, got {self.predicted!r}")
        if self.lower_regime is not None and self.lower_regime == self.upper_regime:
            raise ValueError(f"ThresholdSearch: lower and upper regime are both {self.lower_regime.value}: "
                             "no edge separates a regime from itself")

    def matches(self, below: FullRegime, above: FullRegime) -> bool:
        """Whether a change from ``below`` to ``above`` is the one searched for."""
        return (below is not above
                and (self.lower_regime is None or below is self.lower_regime)
                and (self.upper_regime is None or above is self.upper_regime))


@dataclass(frozen=True, slots=True, kw_only=True)
class SimulationRecord:
    """One direct simulation of the search.

    ``frequency_spread`` is ``max Ω − min Ω`` (NaN if a frequency is missing), ``slips``
    the whole 2π phase slips over ``window`` (:func:`phase_slips`), ``amplitude`` the
    oscillators' amplitudes.
    """

    value: float
    regime: FullRegime
    frequency_spread: float
    slips: int
    window: float
    amplitude: tuple[float, ...]
    flags: tuple[str, ...]
    penalty: str | None

    def to_json(self) -> dict:
        return {
            "value": self.value,
            "regime": self.regime.value,
            "frequency_spread": json_number(self.frequency_spread),
            "slips": self.slips,
            "window": self.window,
            "amplitude": [json_number(a) for a in self.amplitude],
            "flags": list(self.flags),
            "penalty": self.penalty,
        }


@dataclass(frozen=True, slots=True, kw_only=True)
class Threshold:
    """Where the full system's regime changes next to a predicted value.

    Attributes
    ----------
    predicted
        The averaged system's value ``p*``.
    full_system
        Midpoint of the final bracket; NaN when ``status`` is ``not_found`` or
        ``several_edges``.
    bracket
        ``(low, high)`` with ``below`` at ``low`` and ``above`` at ``high``; NaNs when
        not found.
    below, above
        The regimes just below and just above (None when not found).
    status
        How the search ended.
    searched
        The widest interval simulated.
    simulations
        Number of direct simulations.
    rounds
        Batches the search asked for (bracketing and refinement).
    records
        Every simulation, by increasing value.
    method
        How the value was found, for the report.
    """

    predicted: float
    full_system: float
    bracket: tuple[float, float]
    below: FullRegime | None
    above: FullRegime | None
    status: ThresholdStatus
    searched: tuple[float, float]
    simulations: int
    rounds: int
    records: tuple[SimulationRecord, ...]
    method: str

    @property
    def averaging_error(self) -> float:
        """``full_system − predicted`` (NaN when not found)."""
        return self.full_system - self.predicted

    @property
    def relative_averaging_error(self) -> float:
        """``(full_system − predicted)/|predicted|`` (NaN for ``predicted = 0`` or not found)."""
        return self.averaging_error / abs(self.predicted) if self.predicted != 0 else math.nan

    def to_json(self) -> dict:
        """Plain data (non-finite numbers as in :func:`crystalbox.records.json_number`)."""
        return {
            "predicted": self.predicted,
            "full_system": json_number(self.full_system),
            "bracket": [json_number(v) for v in self.bracket],
            "below": None if self.below is None else self.below.value,
            "above": None if self.above is None else self.above.value,
            "status": self.status.value,
            "averaging_error": json_number(self.averaging_error),
            "relative_averaging_error": json_number(self.relative_averaging_error),
            "searched": list(self.searched),
            "simulations": self.simulations,
            "rounds": self.rounds,
            "method": self.method,
            "records": [record.to_json() for record in self.records],
        }


def frequency_spread(evaluation: Evaluation) -> float:
    """``max Ω − min Ω`` of an evaluation, NaN when a frequency is missing."""
    omega = evaluation.omega
    if not omega or any(math.isnan(w) for w in omega):
        return math.nan
    return max(omega) - min(omega)


def analysed_window(problem: Problem) -> float:
    """The time span over which the problem's frequency measure counts zero crossings.

    ``paper``: the whole sample span; ``robust``: from the first sample after
    ``measure.transient_fraction`` to the end.
    """
    simulation = problem.simulation
    if problem.measure.kind is FrequencyMeasure.PAPER:
        return simulation.t_end - simulation.t_start
    start = transient_start(simulation.n_samples, problem.measure.transient_fraction)
    spacing = (simulation.t_end - simulation.t_start) / (simulation.n_samples - 1)
    return simulation.t_end - (simulation.t_start + start * spacing)


def phase_slips(evaluation: Evaluation, problem: Problem) -> int:
    """Whole 2π slips of θ1 − θ0 over the analysed window: ``|ΔΩ|·T_window/2π``, nearest, halves down.

    0 when a frequency is missing (there is nothing to count).
    """
    spread = frequency_spread(evaluation)
    if math.isnan(spread):
        return 0
    estimate = spread * analysed_window(problem) / (2 * math.pi)
    return max(0, math.ceil(estimate - 0.5 - _HALF_SLIP_SLACK))


def full_regime(evaluation: Evaluation, problem: Problem) -> FullRegime:
    """The regime of one simulation (see the module docstring)."""
    if evaluation.penalty is not None and evaluation.penalty != NO_FREQUENCY:
        return FullRegime.FAILED
    if any(flag.startswith(("quenched:", "no_frequency:")) for flag in evaluation.flags):
        return FullRegime.QUENCHED
    network = problem.network
    fraction = problem.measure.quench_fraction
    for amplitude, alpha, beta in zip(evaluation.amplitude, network.alpha, network.beta, strict=True):
        # The free van der Pol amplitude 2/√β exists for α, β > 0 only.
        if alpha > 0 and beta > 0 and amplitude < fraction * 2 / math.sqrt(beta):
            return FullRegime.QUENCHED
    if math.isnan(frequency_spread(evaluation)):
        return FullRegime.FAILED
    return FullRegime.DRIFTING if phase_slips(evaluation, problem) >= 1 else FullRegime.LOCKED


def _record(value: float, problem: Problem, evaluation: Evaluation) -> SimulationRecord:
    return SimulationRecord(
        value=value, regime=full_regime(evaluation, problem), frequency_spread=frequency_spread(evaluation),
        slips=phase_slips(evaluation, problem), window=analysed_window(problem),
        amplitude=evaluation.amplitude, flags=evaluation.flags, penalty=evaluation.penalty,
    )


def lengthened(problem: Problem, factor: float) -> Problem:
    """The problem with its window ``t_end − t_start`` times ``factor``, same sample spacing and step pace."""
    if factor == 1:
        return problem
    simulation = problem.simulation
    return replace(problem, simulation=replace(
        simulation,
        t_end=simulation.t_start + factor * (simulation.t_end - simulation.t_start),
        n_samples=math.ceil(factor * (simulation.n_samples - 1)) + 1,
        max_steps=math.ceil(factor * simulation.max_steps),
    ))


def searched(problem: Problem, settings: ThresholdSettings) -> Problem:
    """The problem a search simulates: lengthened by ``window_factor``, scored after ``settle`` if set."""
    problem = lengthened(problem, settings.window_factor)
    if settings.settle is None:
        return problem
    return replace(problem, measure=replace(problem.measure, kind=FrequencyMeasure.ROBUST,
                                            transient_fraction=settings.settle))


def _method(problem: Problem, settings: ThresholdSettings) -> str:
    simulation = problem.simulation
    return (f"bisection on direct simulations (|ΔΩ|, phase slips over t = {simulation.t_start:g}…"
            f"{simulation.t_end:g}, {problem.measure.kind.value} measure over {analysed_window(problem):.6g}; "
            f"{settings.batch} values a round, to {settings.relative_tolerance:g} relative)")


# A search asks for values to simulate (yield) and is told their records (send); it
# returns its Threshold. Values already simulated are never asked for again.
_Search = Generator[list[float], Mapping[float, SimulationRecord], Threshold]


def _search(request: ThresholdSearch, settings: ThresholdSettings, method: str) -> _Search:
    predicted = request.predicted
    scale = settings.scale(predicted)
    records: dict[float, SimulationRecord] = {}
    rounds = 0

    def result(status: ThresholdStatus, bracket: tuple[float, float] | None) -> Threshold:
        ordered = tuple(records[v] for v in sorted(records))
        found = bracket is not None
        low, high = bracket if found else (math.nan, math.nan)
        return Threshold(
            predicted=predicted,
            full_system=0.5 * (low + high) if found else math.nan,
            bracket=(low, high),
            below=records[low].regime if found else None,
            above=records[high].regime if found else None,
            status=status,
            searched=(ordered[0].value, ordered[-1].value),
            simulations=len(records),
            rounds=rounds,
            records=ordered,
            method=method,
        )

    def changes(values: Sequence[float]) -> list[tuple[float, float]]:
        return [(a, b) for a, b in zip(values, values[1:]) if records[a].regime is not records[b].regime]

    bracket = None
    for i, offset in enumerate(settings.bracket_offsets):
        delta = offset * scale
        wanted = [predicted - delta, predicted + delta] + ([predicted] if i == 0 else [])
        records.update((yield [v for v in wanted if v not in records]))
        rounds += 1
        matching = [(a, b) for a, b in changes(sorted(records))
                    if request.matches(records[a].regime, records[b].regime)]
        if len(matching) > 1:
            return result(ThresholdStatus.SEVERAL_EDGES, None)
        if matching:
            (bracket,) = matching
            break
    if bracket is None:
        return result(ThresholdStatus.NOT_FOUND, None)

    parts = settings.batch + 1
    for _round in range(settings.max_rounds):
        low, high = bracket
        if high - low <= settings.tolerance(0.5 * (low + high)):
            return result(ThresholdStatus.LOCATED, bracket)
        inside = [low + (high - low) * i / parts for i in range(1, parts)]
        inside = [v for v in inside if low < v < high and v not in records]
        if not inside or len(records) + len(inside) > settings.max_simulations:
            return result(ThresholdStatus.BUDGET_EXHAUSTED, bracket)
        records.update((yield inside))
        rounds += 1
        found = changes([low, *inside, high])
        if len(found) != 1:
            return result(ThresholdStatus.SEVERAL_EDGES, None)
        (bracket,) = found
    low, high = bracket
    status = (ThresholdStatus.LOCATED if high - low <= settings.tolerance(0.5 * (low + high))
              else ThresholdStatus.BUDGET_EXHAUSTED)
    return result(status, bracket)


def locate_thresholds(
    items: Sequence[ThresholdSearch],
    apply: Apply,
    evaluator: Evaluator,
    settings: ThresholdSettings = ThresholdSettings(),
) -> tuple[Threshold, ...]:
    """Locate several thresholds of one parameter, their rounds merged into one batch each.

    Parameters
    ----------
    items
        The searches (predicted values and the regimes expected around them).
    apply
        ``apply(value) -> (problem, law)``: the full problem and law at a parameter value.
    evaluator
        Scores the simulations (in-process kernel, the workers, the reference); it should
        flag quenching (``quenched:j``).
    settings
        Offsets, batch, tolerance, budgets and window.

    Returns
    -------
    tuple of Threshold
        One per item, in order; a search that cannot locate its threshold says so in its
        ``status``.

    Raises
    ------
    ValueError
        For ``p* = 0`` without ``absolute_scale``, a non-finite ``p*``, or an evaluator that
        returns the wrong number of results; errors of ``apply`` (e.g. ``ConfigError`` on a
        value the problem rejects) and of the evaluator pass through.
    """
    for item in items:
        settings.scale(item.predicted)  # raises on p* = 0 before any simulation
    problems: dict[float, tuple] = {}

    def pair(value: float) -> tuple:
        if value not in problems:
            problem, law = apply(value)
            problems[value] = (searched(problem, settings), law)
        return problems[value]

    searches: dict[int, _Search] = {}
    asked: dict[int, list[float]] = {}
    results: dict[int, Threshold] = {}
    for index, item in enumerate(items):
        searches[index] = _search(item, settings, _method(pair(item.predicted)[0], settings))
        asked[index] = next(searches[index])
    known: dict[float, SimulationRecord] = {}
    # Each round's searches all shrink or stop: max_rounds and the offsets bound the loop.
    while asked:
        wanted = list(dict.fromkeys(v for values in asked.values() for v in values if v not in known))
        pairs = [pair(v) for v in wanted]
        for value, (problem, _law), evaluation in zip(wanted, pairs, evaluate_pairs(evaluator, pairs), strict=True):
            known[value] = _record(value, problem, evaluation)
        for index in list(asked):
            try:
                asked[index] = searches[index].send({v: known[v] for v in asked[index]})
            except StopIteration as stop:
                results[index] = stop.value
                del asked[index]
    return tuple(results[i] for i in range(len(items)))


def locate_threshold(
    apply: Apply,
    evaluator: Evaluator,
    predicted: float,
    *,
    lower_regime: FullRegime | None = None,
    upper_regime: FullRegime | None = None,
    settings: ThresholdSettings = ThresholdSettings(),
) -> Threshold:
    """The parameter value next to ``predicted`` where the full system's regime changes.

    :func:`locate_thresholds` for one search; see the module docstring for the method.
    """
    search = ThresholdSearch(predicted=predicted, lower_regime=lower_regime, upper_regime=upper_regime)
    return locate_thresholds((search,), apply, evaluator, settings)[0]
