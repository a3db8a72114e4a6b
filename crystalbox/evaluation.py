"""Scoring a control law on a problem with the reference simulation.

:func:`evaluate` simulates, measures the observed frequencies and amplitudes, computes
the costs and flags what a user must know about how a law "works":

``quenched:j``
    Oscillator j's amplitude over the last part of the window is below
    ``measure.quench_fraction`` of its uncontrolled amplitude. The paper's best
    de-synchronising law −ẋ0·exp(exp(k)+cos(k)) scores Γ1 = 0.248 only because it quenches
    oscillator 0 to an amplitude of about 1e-3.
``oscillation_killed``
    Every oscillator is quenched.
``no_frequency:j``
    The ``robust`` measure found no frequency for oscillator j (the candidate is
    penalised with reason ``no_frequency``).

Penalty reasons are the :class:`~crystalbox.simulation.IntegrationStatus` codes and
``no_frequency``; a penalised candidate's frequency costs equal ``objectives.penalty``.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from .expression import ControlLaw, law_series
from .frequency import FrequencyMeasure, amplitudes, kuramoto_order_parameter, observed_frequencies, transient_start
from .model import OscillatorNetwork, sensor_readout
from .problem import TRAJECTORY_COSTS, CostKind, Problem
from .records import Array, FittedConstants, Integer, Nullable, Number, Text, record_field
from .simulation import IntegrationStatus, SimulationSettings, Trajectory, simulate

logger = logging.getLogger(__name__)

NO_FREQUENCY = "no_frequency"
NO_FREQUENCY_MESSAGE = "an oscillator has no measurable frequency (amplitude below measure.amplitude_threshold)"

UNCONTROLLED = ControlLaw((0.0,))


@dataclass(frozen=True, slots=True, kw_only=True)
class Evaluation:
    """The score of one law on one problem.

    ``omega`` is NaN and ``amplitude`` NaN where they could not be measured; ``penalty``
    is None for a regular result, else a reason code with ``penalty_message``.

    The field declarations are the record's one definition (:mod:`crystalbox.records`):
    the bus (:class:`crystalbox.io.protocol.CandidateResult`), the run log's /evaluation
    and its JSON Schema, and ``crystalbox evaluate --json`` are derived from them. The
    order is the order on the bus (a positional array); ``law`` travels as its
    constants, since the receiver sent the tree. A new field goes here, and only here.
    """

    costs: tuple[float, ...] = record_field(Array(Number()), description="the problem's costs, in order")
    omega: tuple[float, ...] = record_field(Array(Number()), description="observed frequency per oscillator")
    amplitude: tuple[float, ...] = record_field(Array(Number()), description="amplitude per oscillator")
    flags: tuple[str, ...] = record_field(Array(Text(name=True)), description="quenched:j, no_frequency:j, ...")
    penalty: str | None = record_field(Nullable(Text(name=True)), description="penalty reason code, or null")
    penalty_message: str | None = record_field(Nullable(Text()))
    steps: int = record_field(Integer(minimum=0), description="integrator steps")
    rhs_calls: int = record_field(Integer(minimum=0), description="right-hand side evaluations")
    law: ControlLaw = record_field(FittedConstants(), key="constants",
                                   description="the law's constants as returned (fitted)")


@dataclass(frozen=True, slots=True, kw_only=True)
class PopulationMeasures:
    """What the trajectory costs read: ⟨r⟩ and ⟨u²⟩ over the window after the transient."""

    mean_r: float
    effort: float


def population_measures(problem: Problem, law: ControlLaw, states: np.ndarray) -> PopulationMeasures | None:
    """⟨r⟩ and ⟨u²⟩ from the samples of the whole state (pure, vectorised).

    r(t) is :func:`~crystalbox.frequency.kuramoto_order_parameter` of the positions over
    the samples from ``transient_start(n, measure.transient_fraction)`` on (the Hilbert
    transform sees that window only, so the transient's drift does not bend the phases);
    u is the law evaluated on the same samples (:func:`~crystalbox.expression.law_series`).
    Both evaluators call this on their own samples, so they differ only in integration.

    Returns
    -------
    PopulationMeasures or None
        None if u is not finite along the samples (scored as ``non_finite``).
    """
    network = problem.network
    size = network.size
    start = transient_start(len(states), problem.measure.transient_fraction)
    window = states[start:]
    mean_r = float(np.mean(kuramoto_order_parameter(window[:, :size])))
    readout = sensor_readout(problem.primitives.sensors, network)
    readings = readout.readings(window)
    columns = {
        name: window[:, i] if i < readout.state_size else readings[:, i - readout.state_size]
        for name, i in readout.positions.items()
    }
    u = law_series(law, columns, len(window))
    with np.errstate(over="ignore", invalid="ignore"):
        effort = float(np.mean(u * u))
    if not math.isfinite(effort):
        return None
    return PopulationMeasures(mean_r=mean_r, effort=effort)


def frequency_spread(omega: np.ndarray) -> float:
    """max Ω − min Ω, which is |Ω0 − Ω1| for two oscillators."""
    return float(np.max(omega) - np.min(omega))


def costs_of(
    problem: Problem, law: ControlLaw, omega: np.ndarray | None, population: PopulationMeasures | None = None
) -> tuple[float, ...]:
    """The problem's costs for a law; ``omega=None`` means penalised.

    The trajectory costs (``mean_r``, ``one_minus_mean_r``, ``effort``) read
    ``population``; without it they are penalised too.
    """
    values = []
    for kind in problem.objectives.costs:
        if kind is CostKind.LENGTH:
            values.append(float(law.length))
        elif omega is None or (kind in TRAJECTORY_COSTS and population is None):
            values.append(problem.objectives.penalty)
        elif kind is CostKind.ABS_FREQ_DIFF:
            values.append(frequency_spread(omega))
        elif kind is CostKind.EXP_NEG_ABS_FREQ_DIFF:
            values.append(math.exp(-frequency_spread(omega)))
        elif kind is CostKind.MEAN_R:
            values.append(population.mean_r)
        elif kind is CostKind.ONE_MINUS_MEAN_R:
            values.append(1.0 - population.mean_r)
        else:
            values.append(population.effort)
    return tuple(values)


def score_measurements(
    problem: Problem,
    law: ControlLaw,
    status: IntegrationStatus,
    omega: np.ndarray,
    amplitude: np.ndarray,
    uncontrolled_amplitude: np.ndarray | None,
    *,
    steps: int,
    rhs_calls: int,
    population: PopulationMeasures | None = None,
) -> Evaluation:
    """Costs, flags and penalty from measured frequencies and amplitudes (pure).

    Every evaluator (the reference here, the workers' compiled kernel) ends in this one
    function, so they cannot disagree on what a measurement scores. ``population`` is
    :func:`population_measures` of the samples when the problem has trajectory costs;
    None there means u left the floats along the samples (``non_finite``).
    """
    size = problem.network.size
    if status.ok and problem.objectives.needs_trajectory and population is None:
        status = IntegrationStatus.NON_FINITE
    if not status.ok:
        nan = (math.nan,) * size
        return Evaluation(
            law=law, omega=nan, amplitude=nan, costs=costs_of(problem, law, None), flags=(),
            penalty=status.code, penalty_message=status.message, steps=steps, rhs_calls=rhs_calls,
        )
    flags: list[str] = []
    if uncontrolled_amplitude is not None:
        quenched = amplitude < problem.measure.quench_fraction * uncontrolled_amplitude
        flags += [f"quenched:{j}" for j in np.flatnonzero(quenched)]
        if quenched.all():
            flags.append("oscillation_killed")
    missing = np.flatnonzero(np.isnan(omega))
    flags += [f"no_frequency:{j}" for j in missing]
    penalised = problem.measure.kind is FrequencyMeasure.ROBUST and len(missing) > 0
    return Evaluation(
        law=law,
        omega=tuple(float(w) for w in omega),
        amplitude=tuple(float(a) for a in amplitude),
        costs=costs_of(problem, law, None if penalised else omega, population),
        flags=tuple(flags),
        penalty=NO_FREQUENCY if penalised else None,
        penalty_message=NO_FREQUENCY_MESSAGE if penalised else None,
        steps=steps,
        rhs_calls=rhs_calls,
    )


def score_trajectory(
    problem: Problem, law: ControlLaw, trajectory: Trajectory, uncontrolled_amplitude: np.ndarray | None
) -> Evaluation:
    """Measure a simulated trajectory and score it (pure; no simulation)."""
    size = problem.network.size
    population = None
    if trajectory.status.ok:
        omega = observed_frequencies(trajectory.t, trajectory.x, problem.measure)
        amplitude = amplitudes(trajectory.x, problem.measure.amplitude_window_fraction)
        if problem.objectives.needs_trajectory:
            population = population_measures(problem, law, trajectory.states)
    else:
        omega = amplitude = np.full(size, np.nan)
    return score_measurements(
        problem, law, trajectory.status, omega, amplitude, uncontrolled_amplitude,
        steps=trajectory.steps, rhs_calls=trajectory.rhs_calls, population=population,
    )


def uncontrolled_amplitudes(problem: Problem) -> np.ndarray | None:
    """Amplitudes of the uncontrolled system (u = 0), the yardstick for quenching.

    Cached on what they depend on (not on the frequency measure). None, and a warning in
    the log, if the uncontrolled system itself fails to integrate.
    """
    return _uncontrolled_amplitudes(problem.network, problem.simulation, problem.measure.amplitude_window_fraction)


@functools.lru_cache(maxsize=32)
def _uncontrolled_amplitudes(
    network: OscillatorNetwork, simulation: SimulationSettings, window_fraction: float
) -> np.ndarray | None:
    trajectory = simulate(network, UNCONTROLLED, (), simulation)
    if not trajectory.status.ok:
        logger.warning("the uncontrolled system fails (%s): no quenching flags", trajectory.status.message)
        return None
    result = amplitudes(trajectory.x, window_fraction)
    result.setflags(write=False)
    return result


def evaluate(problem: Problem, law: ControlLaw, *, flag_quenching: bool = True) -> Evaluation:
    """Simulate a law with the reference integrator and score it.

    Parameters
    ----------
    problem
        Network, sensors, simulation, measure and objectives.
    law
        A validated control law.
    flag_quenching
        Compare amplitudes with the uncontrolled system's (one extra simulation per
        problem, cached).

    Returns
    -------
    Evaluation
        Never raises for anything the law does to the dynamics.
    """
    trajectory = simulate(problem.network, law, problem.primitives.sensors, problem.simulation)
    reference = uncontrolled_amplitudes(problem) if flag_quenching else None
    return score_trajectory(problem, law, trajectory, reference)


def with_measure(problem: Problem, kind: FrequencyMeasure) -> Problem:
    """The same problem scored with another frequency measure."""
    return replace(problem, measure=replace(problem.measure, kind=kind))
