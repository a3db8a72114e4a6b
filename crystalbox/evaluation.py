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

from .expression import ControlLaw
from .frequency import FrequencyMeasure, amplitudes, observed_frequencies
from .model import OscillatorNetwork
from .problem import CostKind, Problem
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
    """

    law: ControlLaw
    omega: tuple[float, ...]
    amplitude: tuple[float, ...]
    costs: tuple[float, ...]
    flags: tuple[str, ...]
    penalty: str | None
    penalty_message: str | None
    steps: int
    rhs_calls: int


def frequency_spread(omega: np.ndarray) -> float:
    """max Ω − min Ω, which is |Ω0 − Ω1| for two oscillators."""
    return float(np.max(omega) - np.min(omega))


def costs_of(problem: Problem, law: ControlLaw, omega: np.ndarray | None) -> tuple[float, ...]:
    """The problem's costs for a law; ``omega=None`` means penalised."""
    values = []
    for kind in problem.objectives.costs:
        if kind is CostKind.LENGTH:
            values.append(float(law.length))
        elif omega is None:
            values.append(problem.objectives.penalty)
        elif kind is CostKind.ABS_FREQ_DIFF:
            values.append(frequency_spread(omega))
        else:
            values.append(math.exp(-frequency_spread(omega)))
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
) -> Evaluation:
    """Costs, flags and penalty from measured frequencies and amplitudes (pure).

    Every evaluator (the reference here, the workers' compiled kernel) ends in this one
    function, so they cannot disagree on what a measurement scores.
    """
    size = problem.network.size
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
        costs=costs_of(problem, law, None if penalised else omega),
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
    if trajectory.status.ok:
        omega = observed_frequencies(trajectory.t, trajectory.x, problem.measure)
        amplitude = amplitudes(trajectory.x, problem.measure.amplitude_window_fraction)
    else:
        omega = amplitude = np.full(size, np.nan)
    return score_measurements(
        problem, law, trajectory.status, omega, amplitude, uncontrolled_amplitude,
        steps=trajectory.steps, rhs_calls=trajectory.rhs_calls,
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
