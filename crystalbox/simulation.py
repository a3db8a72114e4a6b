"""Reference simulation of the controlled oscillator network (the oracle).

It integrates with scipy's DOP853 (explicit Runge–Kutta of order 8(5,3), Hairer, Nørsett
& Wanner, *Solving ODEs I*, §II.10) at tight tolerances, stepping the solver object by
hand so that the work per candidate is bounded (step budget, minimum step size, a bound
on the state) and the n output samples come from the solver's dense output. It is slow
(a Python right-hand side, about 10 µs a call, 0.5–3 million calls per evaluation); the
workers' compiled kernel is checked against it.

Failure is data: :class:`IntegrationStatus` says why a run stopped, and nothing a
candidate does raises out of :func:`simulate`.
"""

from __future__ import annotations

import enum
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import DOP853, RK45

from .expression import ControlLaw, law_function
from .model import OscillatorNetwork, sensor_readout, vector_field, vector_field_coefficients


class IntegrationStatus(enum.Enum):
    """Why an integration stopped. ``value`` is the reason code, ``message`` says more."""

    SUCCESS = ("success", "integrated to t_end")
    NON_FINITE = ("non_finite", "the control or the state became NaN or infinite")
    STATE_BOUND = ("state_bound", "|state| exceeded simulation.max_abs_state: the law drives the system to blow up")
    MAX_STEPS = ("max_steps", "the law needs more than simulation.max_steps steps: it makes the system stiff")
    STEP_COLLAPSE = ("step_collapse", "the step size fell below simulation.min_step")

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message

    @property
    def ok(self) -> bool:
        return self is IntegrationStatus.SUCCESS


class Integrator(enum.StrEnum):
    """Which scipy solver the reference uses."""

    DOP853 = "DOP853"
    RK45 = "RK45"


@dataclass(frozen=True, slots=True, kw_only=True)
class SimulationSettings:
    """Time window, sampling, tolerances and the work budget of one simulation.

    Parameters
    ----------
    t_start, t_end
        Integration window; samples are ``linspace(t_start, t_end, n_samples)``.
    n_samples
        Number of output samples.
    integrator, rtol, atol
        The reference's scipy solver and its tolerances.
    max_steps
        Most accepted steps a candidate may take (``max_steps``); one whose pace
        (steps per unit time so far, checked every 1000 steps) projects more steps over
        the window is given up early.
    min_step
        Step size below which the candidate is given up (``step_collapse``).
    max_abs_state
        Bound on every state component (``state_bound``).

    Raises
    ------
    ValueError
        Naming the field: a window that is not finite and increasing, fewer than 2
        samples, tolerances or a minimum step that are not finite and positive (the
        minimum step may be 0), a step budget below 1, a state bound that is not > 0.
    """

    t_start: float = 0.0
    t_end: float
    n_samples: int
    integrator: Integrator = Integrator.DOP853
    rtol: float = 1e-9
    atol: float = 1e-11
    max_steps: int = 500_000
    min_step: float = 1e-6
    max_abs_state: float = 1e6

    def __post_init__(self) -> None:
        for name in ("t_start", "t_end"):
            _check_number(self, name, finite=True)
        if not self.t_end > self.t_start:
            raise ValueError(f"SimulationSettings.t_end must be > t_start = {self.t_start!r}, got {self.t_end!r}")
        _check_integer(self, "n_samples", 2)  # the kernel reads the first and the last sample
        _check_integer(self, "max_steps", 1)
        for name in ("rtol", "atol"):
            _check_number(self, name, finite=True, positive=True)
        _check_number(self, "min_step", finite=True)
        if self.min_step < 0:
            raise ValueError(f"SimulationSettings.min_step must be >= 0, got {self.min_step!r}")
        _check_number(self, "max_abs_state", positive=True)

    def sample_times(self) -> np.ndarray:
        return np.linspace(self.t_start, self.t_end, self.n_samples)


@dataclass(frozen=True, slots=True, kw_only=True)
class KernelSettings:
    """Tolerances of the workers' compiled Dormand–Prince 5(4) kernel.

    rtol 1e-6 / atol 1e-9 is the loosest setting that ranks the paper's laws as a tight
    reference does; window, sampling and work budget are those of
    :class:`SimulationSettings`.
    """

    rtol: float = 1e-6
    atol: float = 1e-9

    def __post_init__(self) -> None:
        for name in ("rtol", "atol"):
            _check_number(self, name, finite=True, positive=True)


def _check_number(settings: object, name: str, *, finite: bool = False, positive: bool = False) -> None:
    """Raise ValueError naming ``settings.name`` unless it is a number (finite, > 0 as asked)."""
    value = getattr(settings, name)
    where = f"{type(settings).__name__}.{name}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{where} must be a number, got {type(value).__name__}")
    if math.isnan(value) or (finite and math.isinf(value)):
        raise ValueError(f"{where} must be finite, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"{where} must be > 0, got {value!r}")


def _check_integer(settings: object, name: str, minimum: int) -> None:
    value = getattr(settings, name)
    where = f"{type(settings).__name__}.{name}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{where} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{where} must be >= {minimum}, got {value}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Trajectory:
    """Result of :func:`simulate`.

    ``states`` has shape ``(n_samples, 2N)`` with columns ``x_0 … x_{N-1}, ẋ_0 … ẋ_{N-1}``;
    when the integration failed, samples after ``t_reached`` are NaN.
    """

    t: np.ndarray
    states: np.ndarray
    status: IntegrationStatus
    t_reached: float
    steps: int
    rhs_calls: int

    @property
    def size(self) -> int:
        return self.states.shape[1] // 2

    @property
    def x(self) -> np.ndarray:
        return self.states[:, : self.size]

    @property
    def xdot(self) -> np.ndarray:
        return self.states[:, self.size :]


class _Stop(Exception):
    """Raised inside the right-hand side to end a candidate's integration."""

    def __init__(self, status: IntegrationStatus) -> None:
        super().__init__(status.message)
        self.status = status


def controlled_rhs(network: OscillatorNetwork, law: ControlLaw, sensors: Sequence[str]):
    """The right-hand side ``f(t, y)`` of the controlled network as a Python function.

    It raises the private ``_Stop`` on a non-finite state or control (NaN would poison
    the solver's step-size control); :func:`simulate` catches it.
    """
    coefficients = vector_field_coefficients(network)
    readout = sensor_readout(sensors, network)
    control = law_function(law, readout.positions)
    with_readings = readout.reading_count > 0

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        values = y.tolist()
        if with_readings:  # mean fields after the state, where readout.positions points
            values += readout.readings(y).tolist()
        if not all(map(math.isfinite, values)):
            raise _Stop(IntegrationStatus.NON_FINITE)
        try:
            u = control(values)
        except (OverflowError, ValueError):
            raise _Stop(IntegrationStatus.NON_FINITE) from None
        if not math.isfinite(u):
            raise _Stop(IntegrationStatus.NON_FINITE)
        # An overflowing derivative needs no check here: it makes the next stage's state
        # non-finite, and DOP853/RK45 evaluate f at the new state of every step (FSAL).
        return vector_field(y, u, coefficients)

    return rhs


_SOLVERS = {Integrator.DOP853: DOP853, Integrator.RK45: RK45}
_PACE_CHECK = 1000  # steps between checks of the projected step count


def simulate(
    network: OscillatorNetwork,
    law: ControlLaw,
    sensors: Sequence[str],
    settings: SimulationSettings,
) -> Trajectory:
    """Integrate the controlled network and sample it at ``settings.sample_times()``.

    Parameters
    ----------
    network
        The oscillators, their coupling, actuator and initial state.
    law
        The control law; it reads the state components named in ``sensors``.
    sensors
        Sensor names: ``x<i>``, ``xdot<i>`` or mean fields (``X``, ``Xdot``, ``Xdot_c<k>``).
    settings
        Window, sampling, tolerances and work budget.

    Returns
    -------
    Trajectory
        Never raises for anything the law does; see ``Trajectory.status``.
    """
    rhs = controlled_rhs(network, law, sensors)
    # Overflow inside the vector field is a property of the candidate, reported through
    # the status, not a warning to the operator.
    with np.errstate(over="ignore", invalid="ignore"):
        return _integrate(rhs, network, settings)


def _integrate(rhs, network: OscillatorNetwork, settings: SimulationSettings) -> Trajectory:
    t_samples = settings.sample_times()
    states = np.full((len(t_samples), 2 * network.size), np.nan)
    states[0] = network.initial_state()
    next_sample = 1
    steps = 0
    status = IntegrationStatus.SUCCESS
    span = settings.t_end - settings.t_start
    solver = None
    try:
        solver = _SOLVERS[settings.integrator](
            rhs, settings.t_start, network.initial_state(), settings.t_end, rtol=settings.rtol, atol=settings.atol
        )
        while solver.status == "running":
            solver.step()
            steps += 1
            if solver.status == "failed":
                status = IntegrationStatus.STEP_COLLAPSE
                break
            end = int(np.searchsorted(t_samples, solver.t, side="right"))
            if end > next_sample:
                states[next_sample:end] = solver.dense_output()(t_samples[next_sample:end]).T
                next_sample = end
            # The bound is checked on accepted states only: the stages of a step that the
            # error control rejects may stray far without meaning anything.
            if np.max(np.abs(solver.y)) > settings.max_abs_state:
                status = IntegrationStatus.STATE_BOUND
                break
            if solver.status != "running":
                break
            # Stop a stiff candidate as soon as its pace shows it would need more than
            # max_steps, not after max_steps: that bounds its cost by the pace check.
            if steps >= settings.max_steps or (
                steps % _PACE_CHECK == 0 and steps * span > settings.max_steps * (solver.t - settings.t_start)
            ):
                status = IntegrationStatus.MAX_STEPS
                break
            if solver.step_size < settings.min_step:
                status = IntegrationStatus.STEP_COLLAPSE
                break
    except _Stop as stop:
        status = stop.status
    if status.ok and not np.all(np.isfinite(states)):
        status = IntegrationStatus.NON_FINITE
    return Trajectory(
        t=t_samples,
        states=states,
        status=status,
        t_reached=float(solver.t) if solver is not None else settings.t_start,
        steps=steps,
        rhs_calls=int(solver.nfev) if solver is not None else 0,
    )
