"""Direct-simulation confirmation of predicted critical parameter values.

Continuation of the averaged equations predicts parameter values ``p*`` where the
behaviour of the full system changes: the synchronised state is lost at ``k*``, an
oscillator is quenched beyond ``k = α``, the uncontrolled pair locks once ``c`` exceeds
the detuning (Adler). :func:`confirm_critical_values` checks each prediction by
simulating the full network just below and just above ``p*`` and asking whether the
predicted observable flips there, and in the predicted direction.

The simulations go through an injected :class:`crystalbox.evaluator.Evaluator`: the
command line passes the in-process kernel (``workers.LocalEvaluator``) or the bus
(``crystalbox.io.dispatch.DispatchedEvaluator``), tests may pass one built on the
reference :func:`crystalbox.evaluate`. All pairs of one call are submitted in one batch
per problem so that a dispatcher can spread them over the worker pool. Nothing here touches the bus,
files or the clock.

Observables
-----------
``synchronised``
    The oscillators share one observed frequency (``max Ω − min Ω`` below
    ``sync_threshold``) and none is quenched: the synchronisation verdict of the GP cost,
    with the paper's quenching caveat (an oscillator quenched to a tiny amplitude also
    gives a small ``|ΔΩ|``, but it is not synchronised).
``quenched``
    At least one oscillator is flagged ``quenched:j`` (its amplitude is below
    ``measure.quench_fraction`` of the uncontrolled one).

Each simulation is also given a :class:`Verdict` (``synchronised``, ``unlocked``,
``quenched`` or ``failed``) for the report.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from crystalbox import ControlLaw, Evaluation, Problem
from crystalbox.evaluation import NO_FREQUENCY
from crystalbox.evaluator import Evaluator, evaluate_pairs
from crystalbox.records import json_number

Apply = Callable[[float], tuple[Problem, ControlLaw]]
"""The full problem and law at a value of the continuation parameter."""


class Observable(enum.StrEnum):
    """What a critical value predicts to change (see the module docstring)."""

    SYNCHRONISED = "synchronised"
    QUENCHED = "quenched"


class Verdict(enum.StrEnum):
    """What one simulation shows.

    ``quenched`` takes precedence over the frequency verdicts: a quenched oscillator's
    observed frequency is an artefact of its decaying transient.
    """

    SYNCHRONISED = "synchronised"
    UNLOCKED = "unlocked"
    QUENCHED = "quenched"
    FAILED = "failed"


@dataclass(frozen=True, slots=True, kw_only=True)
class ConfirmationSettings:
    """Where to simulate around ``p*`` and how to read the simulations.

    Parameters
    ----------
    relative_offset
        Simulate at ``p*·(1 ∓ relative_offset)`` (for ``p* > 0``; mirrored for ``p* < 0``).
    absolute_offset
        If set, simulate at ``p* ∓ absolute_offset`` instead; needed when ``p* = 0``.
    sync_threshold
        ``max Ω − min Ω`` below this counts as one frequency. It must lie above the
        resolution of the frequency measure (``π / T`` for the paper's zero-crossing
        count over a window ``T``: 3.5e-4 on the presets) and below the beat frequency
        expected just outside the locking region (Adler: ``sqrt(Δω² − c²)``, about
        ``0.44 Δω`` at 10 % below the critical coupling).
    """

    relative_offset: float = 0.1
    absolute_offset: float | None = None
    sync_threshold: float = 2e-3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.relative_offset) and 0 < self.relative_offset < 1):
            raise ValueError(f"ConfirmationSettings.relative_offset must be in (0, 1), got {self.relative_offset}")
        if self.absolute_offset is not None and not (math.isfinite(self.absolute_offset) and self.absolute_offset > 0):
            raise ValueError(f"ConfirmationSettings.absolute_offset must be > 0 or None, got {self.absolute_offset}")
        if not (math.isfinite(self.sync_threshold) and self.sync_threshold > 0):
            raise ValueError(f"ConfirmationSettings.sync_threshold must be > 0, got {self.sync_threshold}")

    def bracket(self, value: float) -> tuple[float, float]:
        """The parameter values ``(below, above)`` simulated around ``value``.

        Raises
        ------
        ValueError
            For ``value = 0`` without an ``absolute_offset``, or a non-finite value.
        """
        if not math.isfinite(value):
            raise ValueError(f"critical value must be finite, got {value}")
        if self.absolute_offset is not None:
            return value - self.absolute_offset, value + self.absolute_offset
        if value == 0:
            raise ValueError("a relative offset around p* = 0 is empty: set ConfirmationSettings.absolute_offset")
        delta = abs(value) * self.relative_offset
        return value - delta, value + delta


@dataclass(frozen=True, slots=True, kw_only=True)
class CriticalValue:
    """A predicted critical value of a continuation parameter.

    Parameters
    ----------
    parameter
        Its name, for the report (``"k"``, ``"c"``, ``"gamma"``).
    value
        The predicted ``p*``.
    observable
        What changes there.
    holds_below
        Whether the observable holds just below ``p*``; it is predicted not to hold just
        above. For "synchronisation is lost at k*" this is ``True`` with
        ``Observable.SYNCHRONISED``; for "oscillator 0 is quenched beyond k = α" it is
        ``False`` with ``Observable.QUENCHED``.
    meaning
        A phrase for the report, e.g. ``"synchronisation is lost"``.
    """

    parameter: str
    value: float
    observable: Observable
    holds_below: bool
    meaning: str = ""
    oscillators: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.oscillators and self.observable is not Observable.QUENCHED:
            raise ValueError("CriticalValue.oscillators names the oscillators of a QUENCHED observable only")


@dataclass(frozen=True, slots=True, kw_only=True)
class SideCheck:
    """One simulation next to a critical value.

    ``frequency_spread`` is ``max Ω − min Ω`` (NaN where a frequency is missing or the
    simulation failed); ``holds`` is whether the observable holds (None when the
    simulation failed, so nothing can be said).
    """

    parameter_value: float
    frequency_spread: float
    verdict: Verdict
    holds: bool | None
    flags: tuple[str, ...]
    penalty: str | None


@dataclass(frozen=True, slots=True, kw_only=True)
class Confirmation:
    """The direct-simulation check of one :class:`CriticalValue`.

    ``confirmed`` is true when the observable holds on the predicted side and not on the
    other; ``sentence`` says so for the report.
    """

    critical: CriticalValue
    below: SideCheck
    above: SideCheck
    confirmed: bool
    sentence: str

    def to_json(self) -> dict:
        """Plain data (non-finite numbers as in :func:`crystalbox.records.json_number`)."""

        def side(check: SideCheck) -> dict:
            spread = check.frequency_spread
            return {
                "parameter_value": check.parameter_value,
                "frequency_spread": json_number(spread),
                "verdict": check.verdict.value,
                "holds": check.holds,
                "flags": list(check.flags),
                "penalty": check.penalty,
            }

        return {
            "parameter": self.critical.parameter,
            "value": self.critical.value,
            "observable": self.critical.observable.value,
            "holds_below": self.critical.holds_below,
            "meaning": self.critical.meaning,
            "oscillators": list(self.critical.oscillators),
            "below": side(self.below),
            "above": side(self.above),
            "confirmed": self.confirmed,
            "sentence": self.sentence,
        }


def frequency_spread(evaluation: Evaluation) -> float:
    """``max Ω − min Ω`` of an evaluation, NaN when a frequency is missing."""
    omega = evaluation.omega
    if not omega or any(math.isnan(w) for w in omega):
        return math.nan
    return max(omega) - min(omega)


def verdict(evaluation: Evaluation, sync_threshold: float) -> Verdict:
    """What one simulation shows (see :class:`Verdict`)."""
    if evaluation.penalty is not None and evaluation.penalty != NO_FREQUENCY:
        return Verdict.FAILED
    if any(flag.startswith("quenched:") for flag in evaluation.flags):
        return Verdict.QUENCHED
    spread = frequency_spread(evaluation)
    if math.isnan(spread):
        return Verdict.FAILED
    return Verdict.SYNCHRONISED if spread < sync_threshold else Verdict.UNLOCKED


def observable_holds(observable: Observable, seen: Verdict, flags: Sequence[str] = (),
                     oscillators: Sequence[int] = ()) -> bool | None:
    """Whether the observable holds for a verdict; None for a failed simulation.

    With ``oscillators`` a QUENCHED observable holds when every one of them is flagged
    ``quenched:j`` (others may be quenched too or not).
    """
    if seen is Verdict.FAILED:
        return None
    if observable is Observable.SYNCHRONISED:
        return seen is Verdict.SYNCHRONISED
    if oscillators:
        return all(f"quenched:{j}" in flags for j in oscillators)
    return seen is Verdict.QUENCHED


def _side(value: float, evaluation: Evaluation, critical: CriticalValue, settings: ConfirmationSettings) -> SideCheck:
    seen = verdict(evaluation, settings.sync_threshold)
    return SideCheck(
        parameter_value=value,
        frequency_spread=frequency_spread(evaluation),
        verdict=seen,
        holds=observable_holds(critical.observable, seen, evaluation.flags, critical.oscillators),
        flags=evaluation.flags,
        penalty=evaluation.penalty,
    )


def _describe(check: SideCheck) -> str:
    spread = "n/a" if math.isnan(check.frequency_spread) else f"{check.frequency_spread:.3g}"
    extra = f", {check.penalty}" if check.penalty else ""
    quenched = [flag.split(":", 1)[1] for flag in check.flags if flag.startswith("quenched:")]
    if quenched:
        extra += f", oscillator{'s' if len(quenched) > 1 else ''} {', '.join(quenched)} quenched"
    return f"{check.verdict.value} (|ΔΩ| = {spread}{extra})"


def _sentence(critical: CriticalValue, below: SideCheck, above: SideCheck, confirmed: bool) -> str:
    name = critical.parameter
    what = f" ({critical.meaning})" if critical.meaning else ""
    expected = (
        f"{critical.observable.value} below, not above" if critical.holds_below
        else f"{critical.observable.value} above, not below"
    )
    observed = (
        f"at {name} = {below.parameter_value:.6g} the full system is {_describe(below)}, "
        f"at {name} = {above.parameter_value:.6g} it is {_describe(above)}"
    )
    if confirmed:
        return f"{name}* = {critical.value:.6g}{what} is confirmed by direct simulation: {observed}."
    if below.holds is None or above.holds is None:
        return f"{name}* = {critical.value:.6g}{what} could not be checked (a simulation failed): {observed}."
    return f"{name}* = {critical.value:.6g}{what} is NOT confirmed (predicted {expected}): {observed}."


def confirm_critical_values(
    criticals: Sequence[CriticalValue],
    apply: Apply,
    evaluator: Evaluator,
    settings: ConfirmationSettings = ConfirmationSettings(),
) -> tuple[Confirmation, ...]:
    """Simulate just below and just above each critical value and check the predicted flip.

    Parameters
    ----------
    criticals
        Predicted critical values of one continuation parameter.
    apply
        ``apply(value) -> (problem, law)``: the full problem and law at a parameter value.
    evaluator
        Scores the simulations (reference, fast kernel or the workers); it should flag
        quenching (``quenched:j``), which the ``quenched`` observable and the
        synchronisation verdict rely on.
    settings
        Offsets around ``p*`` and the synchronisation threshold.

    Returns
    -------
    tuple of Confirmation
        One per critical value, in order.

    Raises
    ------
    ValueError
        If a bracket is empty (see :meth:`ConfirmationSettings.bracket`) or the evaluator
        returns the wrong number of results.
    """
    brackets = [settings.bracket(critical.value) for critical in criticals]
    pairs = [apply(value) for bracket in brackets for value in bracket]
    evaluations = evaluate_pairs(evaluator, pairs)
    confirmations = []
    for i, (critical, (low, high)) in enumerate(zip(criticals, brackets, strict=True)):
        below = _side(low, evaluations[2 * i], critical, settings)
        above = _side(high, evaluations[2 * i + 1], critical, settings)
        confirmed = below.holds is critical.holds_below and above.holds is (not critical.holds_below)
        confirmations.append(
            Confirmation(
                critical=critical, below=below, above=above, confirmed=confirmed,
                sentence=_sentence(critical, below, above, confirmed),
            )
        )
    return tuple(confirmations)


def confirm_critical_value(
    critical: CriticalValue,
    apply: Apply,
    evaluator: Evaluator,
    settings: ConfirmationSettings = ConfirmationSettings(),
) -> Confirmation:
    """:func:`confirm_critical_values` for a single critical value."""
    return confirm_critical_values((critical,), apply, evaluator, settings)[0]
