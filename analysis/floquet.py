"""Floquet multipliers of the synchronised periodic orbit of the full (non-averaged) system.

The averaged equations predict a locked state and its stability from first-order
averaging; this module checks that verdict on the full network ``ẏ = f(y)`` of
:mod:`crystalbox.model` with the control law closed in, by computing the periodic orbit
and its monodromy matrix directly.

Method (Seydel, *Practical Bifurcation and Stability Analysis*, 3rd ed., §7.3–7.5;
Parker & Chua, *Practical Numerical Algorithms for Chaotic Systems*, §3.2):

1. Integrate from the network's initial state (or a given start) over a transient, then
   record ``returns + 1`` crossings of the Poincaré section Σ = {ẋ_s = 0, ẍ_s < 0} (the
   maxima of the oscillator ``s`` with the largest amplitude). If the last return points
   still move by more than ``closure_tolerance`` (relative to the orbit's size), the
   return map does not close: the motion is quasi-periodic (unlocked) and there is no
   synchronised orbit to analyse. If the section oscillator's amplitude has decayed
   below ``amplitude_floor``, an equilibrium attracts and there is no orbit either.
   A nearly closing map is not proof of an orbit: just past the loss of locking the
   phase difference creeps through the ghost of the vanished locked state for many
   periods between slips. So the mean contraction of successive return steps is kept;
   if shooting then fails and the steps were not contracting (ratio ≥ 1: drifting or
   rotating on an invariant curve), the status is ``NOT_PERIODIC``, otherwise
   ``NEWTON_FAILED``.
2. Single shooting: Newton's method on ``(y0, T)`` for ``φ_T(y0) − y0 = 0`` with the
   phase condition ``ẋ_s(0) = 0`` (y0 stays on Σ), i.e. the bordered system

       [ M − I   f(φ_T(y0)) ] [Δy]     [ φ_T(y0) − y0 ]
       [ e_sᵀ        0      ] [ΔT] = − [    e_sᵀ y0    ],

   where the monodromy ``M = ∂φ_T/∂y0`` comes from the variational equations
   ``Φ̇ = J(y) Φ, Φ(0) = I`` integrated alongside the orbit. Convergence is quadratic.
3. The multipliers are the eigenvalues of ``M`` at the converged orbit. One of them is
   1 (the flow direction, eigenvector ``f(y0)``); it is identified as the eigenvalue
   closest to 1 and its distance from 1 is reported as a check of the computation. The
   orbit is stable when every other multiplier has ``|μ| < 1 − stability_tolerance``.

The Jacobian ``J = ∂f/∂y`` is analytic: the model part from the network's coefficient
arrays, the law part from sympy derivatives of the law with respect to its sensors,
evaluated by walking the expression tape of :mod:`analysis.numeric` (no ``lambdify``,
no ``eval``). Integration is scipy's DOP853 (order 8) at tight tolerances; for N = 2
the augmented system has 4 + 16 components.

Failure is data: :class:`FloquetStatus` says why no multipliers were computed.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import sympy
from scipy.integrate import solve_ivp

from crystalbox import ControlLaw, Problem, to_sympy
from crystalbox.expression import law_function, symbol
from crystalbox.model import VectorFieldCoefficients, sensor_index, vector_field, vector_field_coefficients
from crystalbox.records import json_number

from .equilibria import Stability
from .numeric import Program, compile_expressions

logger = logging.getLogger(__name__)


class FloquetStatus(enum.Enum):
    """How a Floquet computation ended. ``value`` is the code, ``message`` says more."""

    CONVERGED = ("converged", "shooting converged on a periodic orbit; multipliers computed")
    NOT_PERIODIC = (
        "not_periodic",
        "the Poincaré return map does not close after the transient: the motion is quasi-periodic "
        "or unlocked (or still converging: increase transient)",
    )
    NO_OSCILLATION = (
        "no_oscillation",
        "the oscillation dies out (an equilibrium attracts) or the trajectory stops returning to the section",
    )
    NEWTON_FAILED = (
        "newton_failed",
        "the return map nearly closes but shooting did not converge within max_iterations "
        "(a very weakly attracting orbit, or none: increase transient or max_iterations)",
    )
    DIVERGED = ("diverged", "the integration failed: non-finite state or control, or |state| beyond max_abs_state")

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True, kw_only=True)
class FloquetSettings:
    """Settings of :func:`floquet`.

    Parameters
    ----------
    transient
        Time integrated before the return map is examined (at least three periods
        ``2π / min ω_j`` are always integrated, to choose the section oscillator).
    returns
        Section crossings after the transient used to judge whether the map closes.
    closure_tolerance
        The map closes when the last two return points differ by less than this times
        the orbit's size (max |component| over the returns). Shooting converges from far
        closer starts than this; a quasi-periodic motion moves its return point by a
        fraction of the beat phase per return, typically 1e-2 to 1e-1.
    amplitude_floor
        Below this value of x_s at the section (the amplitude of the largest oscillator)
        the oscillation counts as dead.
    max_return_time
        Longest time allowed between two section crossings, in units of ``2π / min ω_j``.
    rtol, atol
        DOP853 tolerances of the shooting and variational integrations.
    transient_rtol, transient_atol
        Looser tolerances for the transient, which only has to reach Newton's basin.
    newton_tolerance
        Shooting stops when ``‖φ_T(y0) − y0‖∞ ≤ newton_tolerance · max(1, ‖y0‖∞)``.
    max_iterations
        Newton iterations.
    stability_tolerance
        Multipliers with ``|1 − |μ|| ≤`` this count as neutral.
    max_abs_state
        Bound on every state component; beyond it the status is ``DIVERGED``.
    """

    transient: float = 1000.0
    returns: int = 20
    closure_tolerance: float = 1e-2
    amplitude_floor: float = 1e-6
    max_return_time: float = 5.0
    rtol: float = 1e-11
    atol: float = 1e-12
    transient_rtol: float = 1e-8
    transient_atol: float = 1e-10
    newton_tolerance: float = 1e-9
    max_iterations: int = 15
    stability_tolerance: float = 1e-6
    max_abs_state: float = 1e6

    def __post_init__(self) -> None:
        if not self.transient >= 0:
            raise ValueError(f"FloquetSettings.transient must be >= 0, got {self.transient}")
        if self.returns < 2:
            raise ValueError(f"FloquetSettings.returns must be >= 2 to compare return points, got {self.returns}")
        for name in (
            "closure_tolerance", "amplitude_floor", "max_return_time", "rtol", "atol", "transient_rtol",
            "transient_atol", "newton_tolerance", "stability_tolerance", "max_abs_state",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"FloquetSettings.{name} must be a positive number, got {value}")
        if self.max_iterations < 1:
            raise ValueError(f"FloquetSettings.max_iterations must be >= 1, got {self.max_iterations}")


@dataclass(frozen=True, slots=True, kw_only=True)
class FloquetResult:
    """Result of :func:`floquet`.

    Parameters
    ----------
    status, message
        How the computation ended; ``message`` adds the numbers behind the status.
    period, frequency
        Period ``T`` of the orbit and its angular frequency ``2π / T`` (NaN unless
        converged).
    multipliers
        Eigenvalues of the monodromy matrix, sorted by decreasing modulus (empty unless
        converged).
    trivial_index
        Position in ``multipliers`` of the trivial multiplier (the one closest to 1).
    trivial_error
        ``|μ_trivial − 1|``, a check of the computation (NaN unless converged).
    stability
        STABLE when every non-trivial ``|μ| < 1 − tol``, UNSTABLE when one is above
        ``1 + tol``, NEUTRAL otherwise; None unless converged.
    orbit_start
        The orbit's point on the section, ``(x, ẋ)`` of length 2N (empty unless converged).
    orbit_amplitudes
        Half of max − min of each ``x_j`` over one period (empty unless converged).
    monodromy
        The monodromy matrix (read-only), None unless converged.
    section
        The oscillator whose maxima define the Poincaré section (−1 if none was chosen).
    closure
        Relative distance of the last two return points after the transient.
    residual
        ``‖φ_T(y0) − y0‖∞`` at the end of shooting (NaN if shooting did not run).
    newton_iterations
        Shooting iterations performed.
    """

    status: FloquetStatus
    message: str
    period: float
    frequency: float
    multipliers: tuple[complex, ...]
    trivial_index: int | None
    trivial_error: float
    stability: Stability | None
    orbit_start: tuple[float, ...]
    orbit_amplitudes: tuple[float, ...]
    monodromy: np.ndarray | None
    section: int
    closure: float
    residual: float
    newton_iterations: int

    @property
    def converged(self) -> bool:
        return self.status is FloquetStatus.CONVERGED

    @property
    def stable(self) -> bool:
        """Whether a periodic orbit was found and it is asymptotically stable."""
        return self.stability is Stability.STABLE

    @property
    def nontrivial_multipliers(self) -> tuple[complex, ...]:
        """The multipliers without the trivial one, by decreasing modulus."""
        if self.trivial_index is None:
            return ()
        return self.multipliers[: self.trivial_index] + self.multipliers[self.trivial_index + 1 :]

    @property
    def exponents(self) -> tuple[float, ...]:
        """Real parts of the Floquet exponents, ``log|μ| / T``, in the order of ``multipliers``."""
        return tuple(math.log(abs(m)) / self.period if abs(m) > 0 else -math.inf for m in self.multipliers)

    def to_json(self) -> dict:
        """Plain data (complex numbers as ``[re, im]``; non-finite numbers as in
        :func:`crystalbox.records.json_number`)."""
        number = json_number
        return {
            "status": self.status.code,
            "message": self.message,
            "period": number(self.period),
            "frequency": number(self.frequency),
            "multipliers": [[number(m.real), number(m.imag)] for m in self.multipliers],
            "moduli": [number(abs(m)) for m in self.multipliers],
            "trivial_index": self.trivial_index,
            "trivial_error": number(self.trivial_error),
            "stability": None if self.stability is None else self.stability.value,
            "orbit_start": [number(v) for v in self.orbit_start],
            "orbit_amplitudes": [number(v) for v in self.orbit_amplitudes],
            "section": self.section,
            "closure": number(self.closure),
            "residual": number(self.residual),
            "newton_iterations": self.newton_iterations,
        }


class Blowup(Exception):
    """Raised by :class:`ClosedLoop` methods when the law or the state leaves the floats."""


@dataclass(frozen=True, slots=True, eq=False)
class ClosedLoop:
    """The controlled network's vector field and its Jacobian, ready for integration.

    Build it with :func:`closed_loop`. Methods take the state ``(x, ẋ)`` of length 2N
    and raise :class:`Blowup` where the law or the state leaves the floats.

    Parameters
    ----------
    size
        Number of oscillators N.
    coefficients
        The network's arrays (:func:`crystalbox.model.vector_field_coefficients`).
    control_function
        ``u(values)`` from :func:`crystalbox.expression.law_function`.
    gradient_constant
        The constant part of ``∂u/∂y`` (derivatives without free symbols), length 2N.
    gradient_program
        Tape of the state-dependent derivatives, or None if there are none.
    gradient_slots
        State index of each output of ``gradient_program``.
    gradient_inputs
        ``(symbol, state index)`` of each input of ``gradient_program``.
    """

    size: int
    coefficients: VectorFieldCoefficients
    control_function: Callable[[Sequence[float]], float]
    gradient_constant: np.ndarray
    gradient_program: Program | None
    gradient_slots: tuple[int, ...]
    gradient_inputs: tuple[tuple[sympy.Symbol, int], ...]

    def control(self, state: np.ndarray) -> float:
        """The law's value ``u`` at a state."""
        try:
            u = self.control_function(state.tolist())
        except (OverflowError, ValueError):
            raise Blowup from None
        if not math.isfinite(u):
            raise Blowup
        return u

    def rhs(self, state: np.ndarray) -> np.ndarray:
        """``f(y)``: the time derivative of the state."""
        if not np.all(np.isfinite(state)):
            raise Blowup
        return vector_field(state, self.control(state), self.coefficients)

    def control_gradient(self, state: np.ndarray) -> np.ndarray:
        """``∂u/∂y``, length 2N (zero for state components the law does not read)."""
        gradient = self.gradient_constant.copy()
        if self.gradient_program is not None:
            outputs = self.gradient_program.run({s: state[i] for s, i in self.gradient_inputs})
            for slot, value in zip(self.gradient_slots, outputs, strict=True):
                gradient[slot] += float(value)
        if not np.all(np.isfinite(gradient)):
            raise Blowup
        return gradient

    def jacobian(self, state: np.ndarray) -> np.ndarray:
        """``J = ∂f/∂y`` (2N × 2N): analytic for the model, sympy derivatives for the law."""
        n = self.size
        c = self.coefficients
        x, v = state[:n], state[n:]
        jac = np.zeros((2 * n, 2 * n))
        jac[:n, n:] = np.eye(n)
        jac[n:, :] = c.linear
        jac[n:, :n] += np.diag(-2.0 * c.alpha_beta * x * v)
        jac[n:, n:] += np.diag(c.alpha - c.alpha_beta * x * x)
        jac[n:, :] += np.outer(c.actuator, self.control_gradient(state))
        return jac


def closed_loop(problem: Problem, law: ControlLaw) -> ClosedLoop:
    """The vector field of ``problem.network`` with ``law`` closed in, and its Jacobian.

    The law's constants are substituted; its derivatives with respect to the sensors
    are taken by sympy once here and compiled to a numpy tape.

    Raises
    ------
    ExpressionError
        If a derivative contains a node the tape cannot evaluate.
    """
    network = problem.network
    size = network.size
    positions = {name: sensor_index(name, size) for name in problem.primitives.sensors}
    expression = to_sympy(law, substitute_constants=True)
    constant = np.zeros(2 * size)
    varying: list[sympy.Expr] = []
    slots: list[int] = []
    for name, index in positions.items():
        derivative = sympy.diff(expression, symbol(name))
        if derivative.free_symbols:
            varying.append(derivative)
            slots.append(index)
        elif derivative != 0:
            constant[index] += float(derivative)
    program = compile_expressions(varying) if varying else None
    inputs = () if program is None else tuple((s, positions[s.name]) for s in program.inputs)
    return ClosedLoop(
        size=size,
        coefficients=vector_field_coefficients(network),
        control_function=law_function(law, positions),
        gradient_constant=constant,
        gradient_program=program,
        gradient_slots=tuple(slots),
        gradient_inputs=inputs,
    )


# ------------------------------------------------------------------------- integration


def _bound_event(limit: float):
    def bound(t: float, y: np.ndarray) -> float:
        return limit - float(np.max(np.abs(y)))

    bound.terminal = True
    return bound


def _solve(fun, span, y0, *, rtol, atol, limit, events=(), **options):
    """solve_ivp with DOP853, the state bound as a terminal event, failures as None."""
    bound = _bound_event(limit)
    try:
        # Overflow is the candidate's doing: it shows up as a non-finite state, which the
        # right-hand side turns into Blowup, not as a warning to the operator.
        with np.errstate(over="ignore", invalid="ignore"):
            solution = solve_ivp(
                fun, span, y0, method="DOP853", rtol=rtol, atol=atol, events=[bound, *events], **options
            )
    except Blowup:
        return None
    if solution.status < 0 or solution.t_events[0].size or not np.all(np.isfinite(solution.y)):
        return None
    return solution


def flow(loop: ClosedLoop, start: np.ndarray, time: float, *, rtol: float, atol: float, limit: float,
         samples: int | None = None):
    """The orbit from ``start`` over ``time`` (DOP853, ``|state| > limit`` a terminal event).

    Returns scipy's solution (at ``samples`` equally spaced times when given), or None
    where the integration failed, hit the bound or the law left the floats.
    """
    times = None if samples is None else np.linspace(0.0, time, samples)
    return _solve(_autonomous(loop), (0.0, time), start, rtol=rtol, atol=atol, limit=limit, t_eval=times)


def flow_with_monodromy(
    loop: ClosedLoop, start: np.ndarray, period: float, settings: FloquetSettings
) -> tuple[np.ndarray, np.ndarray] | None:
    """Integrate the orbit and the variational equations ``Φ̇ = J Φ, Φ(0) = I`` over ``period``.

    Parameters
    ----------
    loop
        From :func:`closed_loop`.
    start
        Initial state ``(x, ẋ)``.
    period
        Integration time.
    settings
        Tolerances (``rtol``, ``atol``) and the state bound.

    Returns
    -------
    tuple or None
        ``(φ_T(start), ∂φ_T/∂start)``, or None if the integration failed.
    """
    dimension = 2 * loop.size

    def augmented(t: float, z: np.ndarray) -> np.ndarray:
        y = z[:dimension]
        phi = z[dimension:].reshape(dimension, dimension)
        return np.concatenate((loop.rhs(y), (loop.jacobian(y) @ phi).ravel()))

    z0 = np.concatenate((start, np.eye(dimension).ravel()))
    solution = _solve(augmented, (0.0, period), z0, rtol=settings.rtol, atol=settings.atol,
                      limit=settings.max_abs_state)
    if solution is None:
        return None
    end = solution.y[:, -1]
    return end[:dimension], end[dimension:].reshape(dimension, dimension)


def _autonomous(loop: ClosedLoop):
    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        return loop.rhs(y)

    return rhs


def _section_event(index: int):
    def section(t: float, y: np.ndarray) -> float:
        return y[index]

    section.direction = -1.0  # ẋ_s from + to −: a maximum of x_s
    return section


# ------------------------------------------------------------------------------ driver


def _result(status: FloquetStatus, detail: str, *, section: int = -1, closure: float = math.nan,
            residual: float = math.nan, iterations: int = 0) -> FloquetResult:
    return FloquetResult(
        status=status, message=f"{status.message}: {detail}" if detail else status.message,
        period=math.nan, frequency=math.nan, multipliers=(), trivial_index=None, trivial_error=math.nan,
        stability=None, orbit_start=(), orbit_amplitudes=(), monodromy=None, section=section, closure=closure,
        residual=residual, newton_iterations=iterations,
    )


def classify_multipliers(
    multipliers: Sequence[complex], tolerance: float
) -> tuple[tuple[complex, ...], int, float, Stability]:
    """Sort multipliers, identify the trivial one and classify the orbit's stability.

    Parameters
    ----------
    multipliers
        Eigenvalues of a monodromy matrix of an autonomous system (one of them ≈ 1).
    tolerance
        Moduli within ± this of 1 count as neutral.

    Returns
    -------
    tuple
        ``(sorted multipliers, index of the trivial one, |μ_trivial − 1|, stability)``;
        the multipliers are sorted by decreasing modulus (ties by argument).
    """
    ordered = tuple(sorted((complex(m) for m in multipliers), key=lambda m: (-abs(m), math.atan2(m.imag, m.real))))
    trivial = int(np.argmin([abs(m - 1.0) for m in ordered]))
    others = [abs(m) for i, m in enumerate(ordered) if i != trivial]
    largest = max(others, default=0.0)
    if largest < 1.0 - tolerance:
        stability = Stability.STABLE
    elif largest > 1.0 + tolerance:
        stability = Stability.UNSTABLE
    else:
        stability = Stability.NEUTRAL
    return ordered, trivial, abs(ordered[trivial] - 1.0), stability


def floquet(
    problem: Problem,
    law: ControlLaw,
    settings: FloquetSettings = FloquetSettings(),
    *,
    start: Sequence[float] | None = None,
) -> FloquetResult:
    """Find the periodic orbit the controlled network settles on and its Floquet multipliers.

    Parameters
    ----------
    problem
        The network (parameters, coupling, actuator, initial state) and the sensors.
    law
        The control law, closed in through the actuator.
    settings
        Transient, tolerances and shooting budget.
    start
        State ``(x, ẋ)`` to integrate from instead of the network's initial state (for
        instance a point of an orbit predicted by the averaged equations).

    Returns
    -------
    FloquetResult
        Never raises for anything the law does to the dynamics; see ``status``.

    Raises
    ------
    ValueError
        If ``start`` does not have length 2N.
    ExpressionError
        If the law's derivatives cannot be compiled.
    """
    loop = closed_loop(problem, law)
    network = problem.network
    n = network.size
    y = network.initial_state() if start is None else np.array(start, dtype=float)
    if y.shape != (2 * n,):
        raise ValueError(f"start must have length 2N = {2 * n}, got shape {y.shape}")
    rhs = _autonomous(loop)
    typical_period = 2.0 * math.pi / min(network.omega)
    limit = settings.max_abs_state

    # 1. Transient, then the tail to choose the section oscillator (the largest one, so
    #    that a quenched oscillator does not define the section).
    tail = 3.0 * typical_period
    if settings.transient > tail:
        solution = _solve(rhs, (0.0, settings.transient - tail), y, rtol=settings.transient_rtol,
                          atol=settings.transient_atol, limit=limit)
        if solution is None:
            return _result(FloquetStatus.DIVERGED, "during the transient")
        y = solution.y[:, -1]
    samples = np.linspace(0.0, tail, 200)
    solution = _solve(rhs, (0.0, tail), y, rtol=settings.transient_rtol, atol=settings.transient_atol,
                      limit=limit, t_eval=samples)
    if solution is None:
        return _result(FloquetStatus.DIVERGED, "at the end of the transient")
    positions = solution.y[:n]
    spread = 0.5 * (positions.max(axis=1) - positions.min(axis=1))
    section = int(np.argmax(spread))
    y = solution.y[:, -1]
    if spread[section] < settings.amplitude_floor:
        return _result(FloquetStatus.NO_OSCILLATION, f"largest amplitude {spread[section]:.3g} after the transient",
                       section=section)

    # 2. Return points on Σ = {ẋ_s = 0, ẍ_s < 0}.
    event = _section_event(n + section)
    event.terminal = settings.returns + 1
    window = (settings.returns + 1) * settings.max_return_time * typical_period
    solution = _solve(rhs, (0.0, window), y, rtol=settings.rtol, atol=settings.atol, limit=limit, events=[event])
    if solution is None:
        return _result(FloquetStatus.DIVERGED, "while recording section returns", section=section)
    times, points = solution.t_events[1], solution.y_events[1]
    if len(times) < settings.returns + 1:
        return _result(FloquetStatus.NO_OSCILLATION,
                       f"{len(times)} section crossings in {window:.4g} time units", section=section)
    last = points[-1]
    if last[section] < settings.amplitude_floor:
        return _result(FloquetStatus.NO_OSCILLATION, f"x{section} = {last[section]:.3g} at the section",
                       section=section)
    scale = float(np.max(np.abs(points)))
    closure = float(np.max(np.abs(points[-1] - points[-2]))) / scale
    if closure > settings.closure_tolerance:
        return _result(FloquetStatus.NOT_PERIODIC,
                       f"successive return points differ by {closure:.3g} of the orbit size "
                       f"(closure_tolerance {settings.closure_tolerance:g})", section=section, closure=closure)

    # The mean contraction of the return steps: below 1 the returns close in on a fixed
    # point; at or above 1 they drift (the slow passage near a vanished locked state
    # before a phase slip) or rotate on an invariant curve (a torus).
    gaps = np.max(np.abs(np.diff(points, axis=0)), axis=1)
    contraction = float((gaps[-1] / gaps[0]) ** (1.0 / (len(gaps) - 1))) if gaps[0] > 0 else 0.0

    # 3. Shooting with the phase condition ẋ_s(0) = 0.
    y0 = last.copy()
    y0[n + section] = 0.0
    shot = _shoot(loop, y0, float(times[-1] - times[-2]), section, settings,
                  longest=settings.max_return_time * typical_period)
    if isinstance(shot, _Failure):
        if shot.diverged:
            status = FloquetStatus.DIVERGED
        elif contraction >= 1.0:
            status = FloquetStatus.NOT_PERIODIC
        else:
            status = FloquetStatus.NEWTON_FAILED
        return _result(status, f"{shot.detail}; the return steps contract by {contraction:.4g} per return "
                       f"(closure {closure:.3g})", section=section, closure=closure, residual=shot.residual,
                       iterations=shot.iterations)
    orbit_start, period, monodromy, residual, iterations = shot
    # How far shooting moved the start: small when the orbit is the attractor the
    # simulation settled on; large when it converged to another (e.g. an unstable orbit
    # inside the torus that attracts instead).
    shift = float(np.max(np.abs(orbit_start - y0))) / scale
    return _converged(loop, orbit_start, period, monodromy, settings, section, closure, residual, iterations,
                      shift)


@dataclass(frozen=True, slots=True)
class _Failure:
    detail: str
    residual: float
    iterations: int
    diverged: bool = False


def _shoot(loop: ClosedLoop, y0: np.ndarray, period: float, section: int, settings: FloquetSettings, *,
           longest: float):
    """Newton's method on the bordered shooting system; the converged orbit or a _Failure.

    A Newton step to a period beyond ``longest`` (the longest return time allowed), or to a
    start farther than half the orbit's size from the first guess, is a failure: Newton is
    then diverging, and integrating where it leads (a long period, a large and stiff
    oscillation) could take as long as it likes.
    """
    n = loop.size
    border = np.zeros(2 * n)
    border[n + section] = 1.0
    residual = math.nan
    guess = y0.copy()
    reach = 0.5 * max(1.0, float(np.max(np.abs(guess))))
    for iteration in range(1, settings.max_iterations + 1):
        flowed = flow_with_monodromy(loop, y0, period, settings)
        if flowed is None:
            return _Failure("the integration failed during shooting", residual, iteration, diverged=True)
        end, monodromy = flowed
        mismatch = end - y0
        residual = float(np.max(np.abs(mismatch)))
        if residual <= settings.newton_tolerance * max(1.0, float(np.max(np.abs(y0)))):
            return y0, period, monodromy, residual, iteration
        try:
            system = np.block(
                [[monodromy - np.eye(2 * n), loop.rhs(end)[:, None]], [border[None, :], np.zeros((1, 1))]]
            )
            step = np.linalg.solve(system, -np.concatenate((mismatch, [y0[n + section]])))
        except np.linalg.LinAlgError:
            return _Failure("singular shooting matrix", residual, iteration)
        except Blowup:
            return _Failure("the vector field left the floats during shooting", residual, iteration, diverged=True)
        y0 = y0 + step[:-1]
        period = period + float(step[-1])
        if not (np.all(np.isfinite(y0)) and math.isfinite(period) and 0 < period <= longest
                and float(np.max(np.abs(y0 - guess))) <= reach):
            return _Failure(f"Newton left the admissible region (period {period:.4g}, start moved by "
                            f"{float(np.max(np.abs(y0 - guess))):.3g})", residual, iteration)
    return _Failure(f"shooting residual {residual:.3g} after {settings.max_iterations} iterations", residual,
                    settings.max_iterations)


def _converged(loop: ClosedLoop, y0: np.ndarray, period: float, monodromy: np.ndarray, settings: FloquetSettings,
               section: int, closure: float, residual: float, iterations: int, shift: float) -> FloquetResult:
    multipliers = np.linalg.eigvals(monodromy)
    ordered, trivial, error, stability = classify_multipliers(multipliers, settings.stability_tolerance)
    # One more plain integration over the period for the amplitudes (cheap next to shooting).
    rhs = _autonomous(loop)
    samples = np.linspace(0.0, period, 400)
    solution = _solve(rhs, (0.0, period), y0, rtol=settings.rtol, atol=settings.atol,
                      limit=settings.max_abs_state, t_eval=samples)
    n = loop.size
    amplitudes = () if solution is None else tuple(
        float(a) for a in 0.5 * (solution.y[:n].max(axis=1) - solution.y[:n].min(axis=1))
    )
    monodromy = monodromy.copy()
    monodromy.setflags(write=False)
    largest = max((abs(m) for i, m in enumerate(ordered) if i != trivial), default=0.0)
    detail = (f"period {period:.10g}, largest non-trivial |μ| = {largest:.6g} ({stability.value}), "
              f"|μ_trivial − 1| = {error:.2g}, shooting moved the start by {shift:.2g} of the orbit size")
    logger.debug("floquet: %s", detail)
    return FloquetResult(
        status=FloquetStatus.CONVERGED, message=f"{FloquetStatus.CONVERGED.message}: {detail}", period=period,
        frequency=2.0 * math.pi / period, multipliers=ordered, trivial_index=trivial, trivial_error=error,
        stability=stability, orbit_start=tuple(float(v) for v in y0), orbit_amplitudes=amplitudes,
        monodromy=monodromy, section=section, closure=closure, residual=residual, newton_iterations=iterations,
    )
