"""Harmonic balance of the full (non-averaged) network: phase-locked states as Fourier series.

The step between first-order averaging (one harmonic, slowly varying amplitudes and
phases) and the full periodic orbit (shooting, :mod:`analysis.floquet`): a phase-locked
state of the controlled network of :mod:`crystalbox.model` is sought as a truncated
Fourier series of one common angular frequency Ω,

    x_j(t) = a_j0 + Σ_{h=1..H} (a_jh cos hΩt + b_jh sin hΩt),      j = 0 … N−1,

with the law closed in. With H = 1 this is first-order averaging's ansatz (up to the
mean a_j0); the higher harmonics carry what averaging drops, e.g. the whole effect of an
even law such as cos ẋ1, whose first-order average vanishes.

Method: the alternating frequency–time scheme (Cameron & Griffin, J. Appl. Mech. 56,
1989; Krack & Gross, *Harmonic Balance for Nonlinear Vibration Problems*, 2019, §3):

1. From the coefficients, sample x, ẋ = Ω x_θ and ẍ = Ω² x_θθ on M equidistant points of
   one period (θ = Ωt).
2. Evaluate the residual r = ẍ − f(x, ẋ, u) of the network's equations, the law ``u`` on
   the sampled sensors by :func:`crystalbox.expression.law_series` (the vectorised twin
   of ``law_function``: a walk of the law's tokens, never ``eval``).
3. Project r back on 1, cos hθ, sin hθ (h ≤ H) by the discrete Fourier sums. The cubic
   van der Pol term x²ẋ has harmonics up to 3H, so M > 4H makes its projection exact;
   the law is not a polynomial in general, so after convergence the residual is
   recomputed on 2M points and, while it changes by more than the tolerance (aliasing),
   M is doubled and Newton continues (up to ``max_samples``).
4. The N(2H+1) projected equations and the phase condition b_s1 = 0 (the time origin at
   the maximum of the first harmonic of oscillator ``s``, the one with the largest first
   harmonic at the start) determine the N(2H+1) coefficients and Ω. Newton's method with
   a central finite-difference Jacobian (the residual is cheap: a Jacobian is 2n residual
   evaluations of M samples each) and step halving on the residual norm, within an
   iteration budget.

Start: a previous result (continuation, or a smaller H: coefficients are padded with
zeros or truncated), else a direct simulation of the full system from the network's
initial state over ``settings.transient`` (DOP853), whose last period (from upward zero
crossings of the largest oscillator) is fitted by a discrete Fourier transform; with
``transient = 0`` the uncontrolled first-order guess x_j = 2/√β_j cos Ωt, Ω = mean ω_j.

A harmonic-balance solution is a periodic solution of the truncated equations; it says
nothing about stability (a saddle and a node cycle are solutions alike; the Floquet
multipliers of :mod:`analysis.floquet` decide), and a pair that does not lock has no
such solution: Newton then fails and the status says so.

Continuation (:func:`continue_harmonic_balance`): Keller pseudo-arclength in a law
constant, the gain ``gamma`` or a coupling (:func:`analysis.parameters.apply_parameter`
gives the full problem at each value); a fold is where the parameter component of the
tangent changes sign, located by bisection in the arclength. For a synchronising law the
first fold met is the harmonic-balance prediction of the locking threshold (u = γ cos ẋ1
on the sync preset: γ* = 0.48943 with H = 7 or 9, 0.48945 with H = 5; the full system
drifts at 0.487 and is locked at 0.4905).

Failure is data: :class:`HarmonicBalanceStatus` says why no solution was found.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from crystalbox import ControlLaw, Problem
from crystalbox.expression import law_function, law_series
from crystalbox.model import sensor_readout, sensor_weights, vector_field, vector_field_coefficients
from crystalbox.records import json_number

from .parameters import apply_parameter, nominal_value


class HarmonicBalanceStatus(enum.Enum):
    """How a harmonic-balance solve ended. ``value`` is the code, ``message`` says more."""

    CONVERGED = ("converged", "Newton converged on a periodic solution of the truncated Fourier series")
    NOT_CONVERGED = (
        "not_converged",
        "Newton did not converge within max_iterations or could not reduce the residual: there is no "
        "phase-locked solution near the start (an unlocked pair has none), or the start is too far",
    )
    NO_OSCILLATION = (
        "no_oscillation",
        "the solution collapsed onto an equilibrium (every first-harmonic amplitude below amplitude_floor)",
    )
    UNRESOLVED = (
        "unresolved",
        "the residual still changes when the time samples are doubled at max_samples: the law's spectrum "
        "is not resolved (aliasing)",
    )
    DIVERGED = ("diverged", "the law or the state left the floats (non-finite residual or simulation)")

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True, kw_only=True)
class HarmonicBalanceSettings:
    """Settings of :func:`harmonic_balance`.

    Parameters
    ----------
    oversampling
        M = oversampling · (H + 1) time samples per period to start with; at least 4,
        so that M > 4H and the cubic van der Pol term is projected without aliasing.
    max_samples
        Largest M the aliasing check may double to.
    tolerance
        Newton stops when ‖projected residual‖∞ ≤ tolerance · max(1, Ω² · max|a_jh|)
        (the residual is an acceleration), and aliasing counts when the residual on 2M
        samples exceeds that bound.
    max_iterations
        Newton iterations (over all sample counts).
    min_damping
        Smallest step fraction tried before Newton gives up on a step.
    amplitude_floor
        A solution whose first-harmonic amplitudes are all below this is the equilibrium.
    transient
        Time simulated for the start when no start is given; 0 uses the uncontrolled
        first-order guess instead.
    start_rtol, start_atol
        DOP853 tolerances of that simulation.
    max_abs_state
        Bound on |state| in the simulation and on the coefficients in Newton.
    """

    oversampling: int = 8
    max_samples: int = 2048
    tolerance: float = 1e-10
    max_iterations: int = 60
    min_damping: float = 1.0 / 256.0
    amplitude_floor: float = 1e-6
    transient: float = 400.0
    start_rtol: float = 1e-7
    start_atol: float = 1e-9
    max_abs_state: float = 1e6

    def __post_init__(self) -> None:
        if self.oversampling < 4:
            raise ValueError(f"HarmonicBalanceSettings.oversampling must be >= 4 (M > 4H), got {self.oversampling}")
        if self.max_iterations < 1:
            raise ValueError(f"HarmonicBalanceSettings.max_iterations must be >= 1, got {self.max_iterations}")
        if self.max_samples < 8:
            raise ValueError(f"HarmonicBalanceSettings.max_samples must be >= 8, got {self.max_samples}")
        if not (math.isfinite(self.transient) and self.transient >= 0):
            raise ValueError(f"HarmonicBalanceSettings.transient must be >= 0, got {self.transient}")
        if not 0 < self.min_damping <= 1:
            raise ValueError(f"HarmonicBalanceSettings.min_damping must be in (0, 1], got {self.min_damping}")
        for name in ("tolerance", "amplitude_floor", "start_rtol", "start_atol", "max_abs_state"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"HarmonicBalanceSettings.{name} must be a positive number, got {value}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class HarmonicBalanceResult:
    """Result of :func:`harmonic_balance`.

    Parameters
    ----------
    status, message
        How the solve ended; ``message`` adds the numbers behind the status.
    harmonics
        H, the number of harmonics.
    frequency
        The common angular frequency Ω (the last iterate when not converged).
    coefficients
        Read-only array (N, 2H+1), row j = ``(a_j0, a_j1, b_j1, a_j2, b_j2, …, a_jH, b_jH)``;
        the time origin is where b_s1 = 0 and a_s1 > 0 (``section``).
    first_harmonic_amplitudes
        R_j = √(a_j1² + b_j1²), the amplitudes averaging predicts.
    peak_amplitudes
        Half of max − min of each x_j(t) over a period (as
        :attr:`analysis.floquet.FloquetResult.orbit_amplitudes`).
    residual
        ‖projected residual‖∞ at the end.
    aliasing
        ‖projected residual‖∞ of the final coefficients on 2M samples (NaN if not checked).
    iterations
        Newton iterations performed.
    samples
        M, the time samples per period at the end.
    section
        The oscillator s of the phase condition b_s1 = 0.
    """

    status: HarmonicBalanceStatus
    message: str
    harmonics: int
    frequency: float
    coefficients: np.ndarray
    first_harmonic_amplitudes: tuple[float, ...]
    peak_amplitudes: tuple[float, ...]
    residual: float
    aliasing: float
    iterations: int
    samples: int
    section: int

    @property
    def converged(self) -> bool:
        return self.status is HarmonicBalanceStatus.CONVERGED

    @property
    def period(self) -> float:
        """2π / Ω."""
        return 2.0 * math.pi / self.frequency if self.frequency > 0 else math.nan

    def positions(self, times: np.ndarray) -> np.ndarray:
        """x_j(t) of the series at the given times, shape (N, len(times))."""
        theta = self.frequency * np.asarray(times, dtype=float)
        return self.coefficients @ _basis(theta, self.harmonics)[0].T

    def state_at(self, time: float = 0.0) -> np.ndarray:
        """The network state ``(x, ẋ)`` of the series at ``time`` (length 2N), e.g. to start shooting from."""
        value, first, _ = _basis(np.array([self.frequency * float(time)]), self.harmonics)
        return np.concatenate((self.coefficients @ value[0], self.frequency * (self.coefficients @ first[0])))

    def to_json(self) -> dict:
        """Plain data (non-finite numbers as in :func:`crystalbox.records.json_number`)."""
        number = json_number
        return {
            "status": self.status.code,
            "message": self.message,
            "harmonics": self.harmonics,
            "frequency": number(self.frequency),
            "coefficients": [[number(v) for v in row] for row in self.coefficients],
            "first_harmonic_amplitudes": [number(v) for v in self.first_harmonic_amplitudes],
            "peak_amplitudes": [number(v) for v in self.peak_amplitudes],
            "residual": number(self.residual),
            "aliasing": number(self.aliasing),
            "iterations": self.iterations,
            "samples": self.samples,
            "section": self.section,
        }


# ------------------------------------------------------------------------ the residual


def _basis(theta: np.ndarray, harmonics: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Columns 1, cos hθ, sin hθ (h = 1 … H) at θ, and their first and second θ-derivatives."""
    h = np.arange(1, harmonics + 1, dtype=float)
    angle = np.outer(theta, h)
    cos, sin = np.cos(angle), np.sin(angle)
    size = 2 * harmonics + 1
    value, first, second = (np.zeros((len(theta), size)) for _ in range(3))
    value[:, 0] = 1.0
    value[:, 1::2], value[:, 2::2] = cos, sin
    first[:, 1::2], first[:, 2::2] = -h * sin, h * cos
    second[:, 1::2], second[:, 2::2] = -h * h * cos, -h * h * sin
    return value, first, second


@dataclass(frozen=True, slots=True, eq=False)
class _Balance:
    """The projected residual of one problem and law at H harmonics and M samples."""

    problem: Problem
    law: ControlLaw
    harmonics: int
    samples: int
    section: int
    linear: np.ndarray
    alpha: np.ndarray
    alpha_beta: np.ndarray
    actuator: np.ndarray
    value: np.ndarray
    first: np.ndarray
    second: np.ndarray
    projection: np.ndarray

    @property
    def size(self) -> int:
        return self.problem.network.size

    def unknowns(self) -> int:
        return self.size * (2 * self.harmonics + 1) + 1

    def residual(self, z: np.ndarray) -> np.ndarray:
        """The N(2H+1) projected equations and the phase condition at z = (coefficients, Ω)."""
        n, width = self.size, 2 * self.harmonics + 1
        coefficients = z[:-1].reshape(n, width)
        omega = z[-1]
        x = self.value @ coefficients.T  # (M, N)
        v = omega * (self.first @ coefficients.T)
        a = omega * omega * (self.second @ coefficients.T)
        states = np.hstack((x, v))
        sensors = {}
        for name in self.problem.primitives.sensors:
            sensors[name] = sum(w * states[:, i] for i, w in sensor_weights(name, self.problem.network))
        u = law_series(self.law, sensors, self.samples)
        with np.errstate(all="ignore"):
            # crystalbox.model.vector_field's acceleration, over all samples at once
            # (tests check the two agree sample by sample).
            field = states @ self.linear.T + (self.alpha - self.alpha_beta * x * x) * v + u[:, None] * self.actuator
            projected = self.projection @ (a - field)  # (2H+1, N)
        return np.concatenate((projected.T.ravel(), [coefficients[self.section, 2]]))


def _balance(problem: Problem, law: ControlLaw, harmonics: int, samples: int, section: int) -> _Balance:
    coefficients = vector_field_coefficients(problem.network)
    theta = 2.0 * math.pi * np.arange(samples) / samples
    value, first, second = _basis(theta, harmonics)
    projection = (2.0 / samples) * value.T
    projection[0] *= 0.5
    return _Balance(problem, law, harmonics, samples, section, coefficients.linear, coefficients.alpha,
                    coefficients.alpha_beta, coefficients.actuator, value, first, second, projection)


def _pack(coefficients: np.ndarray, omega: float) -> np.ndarray:
    return np.concatenate((coefficients.ravel(), [omega]))


def _resized(coefficients: np.ndarray, harmonics: int) -> np.ndarray:
    """Coefficients truncated or padded with zeros to H harmonics."""
    width = 2 * harmonics + 1
    out = np.zeros((coefficients.shape[0], width))
    keep = min(width, coefficients.shape[1])
    out[:, :keep] = coefficients[:, :keep]
    return out


def _shifted(coefficients: np.ndarray, section: int) -> np.ndarray:
    """The same series with the time origin moved so that b_s1 = 0 and a_s1 ≥ 0."""
    phi = math.atan2(coefficients[section, 2], coefficients[section, 1])
    out = coefficients.copy()
    for h in range(1, (coefficients.shape[1] - 1) // 2 + 1):
        a, b = coefficients[:, 2 * h - 1], coefficients[:, 2 * h]
        c, s = math.cos(h * phi), math.sin(h * phi)
        out[:, 2 * h - 1], out[:, 2 * h] = a * c + b * s, b * c - a * s
    return out


def _jacobian(fun, z: np.ndarray) -> np.ndarray:
    """Central differences; the residual is smooth in z, so the error is O(step²)."""
    columns = []
    for i in range(len(z)):
        step = 1e-6 * max(1.0, abs(z[i]))
        up, down = z.copy(), z.copy()
        up[i] += step
        down[i] -= step
        columns.append((fun(up) - fun(down)) / (2.0 * step))
    return np.column_stack(columns)


def _scale(z: np.ndarray) -> float:
    return max(1.0, z[-1] ** 2 * float(np.max(np.abs(z[:-1]))))


def _first_harmonics(coefficients: np.ndarray) -> np.ndarray:
    return np.hypot(coefficients[:, 1], coefficients[:, 2])


# ------------------------------------------------------------------------------- Newton


@dataclass(frozen=True, slots=True)
class _Newton:
    z: np.ndarray
    status: HarmonicBalanceStatus
    detail: str
    residual: float
    aliasing: float
    iterations: int
    samples: int


def _newton(problem: Problem, law: ControlLaw, harmonics: int, z: np.ndarray, section: int,
            settings: HarmonicBalanceSettings) -> _Newton:
    """Damped Newton with the aliasing check; every exit names its reason."""
    samples = settings.oversampling * (harmonics + 1)
    balance = _balance(problem, law, harmonics, samples, section)
    status = HarmonicBalanceStatus
    f = balance.residual(z)
    norm = float(np.max(np.abs(f)))
    iterations = 0
    while True:
        while not norm <= settings.tolerance * _scale(z):  # also entered on NaN
            if not math.isfinite(norm):
                return _Newton(z, status.DIVERGED, "non-finite residual", norm, math.nan, iterations, samples)
            if iterations >= settings.max_iterations:
                return _Newton(z, status.NOT_CONVERGED, f"residual {norm:.3g} after {iterations} iterations",
                               norm, math.nan, iterations, samples)
            iterations += 1
            try:
                step = np.linalg.solve(_jacobian(balance.residual, z), -f)
            except np.linalg.LinAlgError:
                return _Newton(z, status.NOT_CONVERGED, f"singular Jacobian at residual {norm:.3g}", norm,
                               math.nan, iterations, samples)
            damping = 1.0
            while True:
                trial = z + damping * step
                f_trial = balance.residual(trial)
                norm_trial = float(np.max(np.abs(f_trial)))
                admissible = trial[-1] > 0 and float(np.max(np.abs(trial))) < settings.max_abs_state
                if admissible and norm_trial < (1.0 - 0.25 * damping) * norm:
                    break
                damping *= 0.5
                if damping < settings.min_damping:
                    return _Newton(z, status.NOT_CONVERGED,
                                   f"no step reduces the residual {norm:.3g} (iteration {iterations})", norm,
                                   math.nan, iterations, samples)
            z, f, norm = trial, f_trial, norm_trial
        if float(np.max(_first_harmonics(z[:-1].reshape(balance.size, -1)))) < settings.amplitude_floor:
            return _Newton(z, status.NO_OSCILLATION, "", norm, math.nan, iterations, samples)
        finer = _balance(problem, law, harmonics, 2 * samples, section)
        aliasing = float(np.max(np.abs(finer.residual(z))))
        if not math.isfinite(aliasing):
            return _Newton(z, status.DIVERGED, f"non-finite residual on {2 * samples} samples", norm, aliasing,
                           iterations, samples)
        if aliasing <= settings.tolerance * _scale(z):
            return _Newton(z, status.CONVERGED, "", norm, aliasing, iterations, samples)
        if 2 * samples > settings.max_samples:
            return _Newton(z, status.UNRESOLVED, f"residual {aliasing:.3g} on {2 * samples} samples", norm,
                           aliasing, iterations, samples)
        samples *= 2
        balance = finer
        f = balance.residual(z)
        norm = float(np.max(np.abs(f)))


def _extremes(coefficients: np.ndarray, harmonics: int, sign: int) -> np.ndarray:
    """max_t sign·x_j(t) of each series: a fine grid, then Newton on dx/dθ = 0 at the best sample."""
    theta = np.linspace(0.0, 2.0 * math.pi, 256 * (harmonics + 1), endpoint=False)
    best = theta[np.argmax(sign * (coefficients @ _basis(theta, harmonics)[0].T), axis=1)]
    for _ in range(4):  # the grid point is within 2π/256 of the extremum: Newton converges at once
        _, first, second = _basis(best, harmonics)
        slope = np.einsum("jk,jk->j", coefficients, first)
        curvature = np.einsum("jk,jk->j", coefficients, second)
        best = best - np.divide(slope, curvature, out=np.zeros_like(slope), where=curvature != 0)
    return sign * np.einsum("jk,jk->j", coefficients, _basis(best, harmonics)[0])


def _result(problem: Problem, outcome: _Newton, harmonics: int, section: int) -> HarmonicBalanceResult:
    n = problem.network.size
    coefficients = outcome.z[:-1].reshape(n, 2 * harmonics + 1).copy()
    coefficients.setflags(write=False)
    omega = float(outcome.z[-1])
    peaks = 0.5 * (_extremes(coefficients, harmonics, +1) + _extremes(coefficients, harmonics, -1))
    first = _first_harmonics(coefficients)
    detail = (f"H = {harmonics}, Ω = {omega:.10g}, R = ({', '.join(f'{r:.6g}' for r in first)}), "
              f"residual {outcome.residual:.2g} on M = {outcome.samples} samples, {outcome.iterations} iterations")
    if outcome.detail:
        detail += f"; {outcome.detail}"
    return HarmonicBalanceResult(
        status=outcome.status, message=f"{outcome.status.message}: {detail}", harmonics=harmonics, frequency=omega,
        coefficients=coefficients, first_harmonic_amplitudes=tuple(float(r) for r in first),
        peak_amplitudes=tuple(float(p) for p in peaks), residual=outcome.residual, aliasing=outcome.aliasing,
        iterations=outcome.iterations, samples=outcome.samples, section=section,
    )


# -------------------------------------------------------------------------------- start


class _Blowup(Exception):
    """Raised in the start simulation's right-hand side when the law leaves the floats."""


def _simulated_start(problem: Problem, law: ControlLaw, harmonics: int,
                     settings: HarmonicBalanceSettings) -> tuple[np.ndarray, float] | None:
    """Coefficients and Ω fitted to the last period of a direct simulation (None: it failed)."""
    network = problem.network
    n = network.size
    readout = sensor_readout(problem.primitives.sensors, network)
    control = law_function(law, readout.positions)
    coefficients = vector_field_coefficients(network)
    limit = settings.max_abs_state

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        values = np.concatenate((y, readout.readings(y))) if readout.reading_count else y
        u = control(values.tolist())
        if not (math.isfinite(u) and np.all(np.isfinite(y))):
            raise _Blowup
        return vector_field(y, u, coefficients)

    def bound(t: float, y: np.ndarray) -> float:
        return limit - float(np.max(np.abs(y)))

    bound.terminal = True
    typical = 2.0 * math.pi / min(network.omega)
    tail = 12.0 * typical
    try:
        with np.errstate(all="ignore"):
            solution = solve_ivp(rhs, (0.0, max(settings.transient, tail)), network.initial_state(), method="DOP853",
                                 rtol=settings.start_rtol, atol=settings.start_atol, dense_output=True,
                                 events=[bound])
    except _Blowup:
        return None
    if solution.status != 0 or solution.t_events[0].size:
        return None
    t_end = float(solution.t[-1])
    times = np.linspace(t_end - tail, t_end, 200 * 12)
    x = solution.sol(times)[:n]
    spread = x.max(axis=1) - x.min(axis=1)
    s = int(np.argmax(spread))
    signal = x[s] - 0.5 * (x[s].max() + x[s].min())
    up = np.flatnonzero((signal[:-1] < 0) & (signal[1:] >= 0))
    if len(up) < 3:
        return None
    crossings = times[up] - signal[up] * (times[up + 1] - times[up]) / (signal[up + 1] - signal[up])
    period = float(np.mean(np.diff(crossings[-4:])))
    samples = settings.oversampling * (harmonics + 1)
    theta = 2.0 * math.pi * np.arange(samples) / samples
    value = _basis(theta, harmonics)[0]
    projection = (2.0 / samples) * value.T
    projection[0] *= 0.5
    window = solution.sol(t_end - period + period * np.arange(samples) / samples)[:n]
    return (projection @ window.T).T, 2.0 * math.pi / period


def _start(problem: Problem, law: ControlLaw, harmonics: int, start: HarmonicBalanceResult | None,
           settings: HarmonicBalanceSettings) -> tuple[np.ndarray, float] | None:
    network = problem.network
    if start is not None:
        if start.coefficients.shape[0] != network.size:
            raise ValueError(f"start has {start.coefficients.shape[0]} oscillators, the problem {network.size}")
        return np.asarray(start.coefficients), float(start.frequency)
    if settings.transient > 0:
        return _simulated_start(problem, law, harmonics, settings)
    coefficients = np.zeros((network.size, 2 * harmonics + 1))
    coefficients[:, 1] = 2.0 / np.sqrt(np.asarray(network.beta, dtype=float))
    return coefficients, float(np.mean(network.omega))


def _failed(problem: Problem, harmonics: int, status: HarmonicBalanceStatus, detail: str) -> HarmonicBalanceResult:
    coefficients = np.full((problem.network.size, 2 * harmonics + 1), math.nan)
    coefficients.setflags(write=False)
    nan = (math.nan,) * problem.network.size
    return HarmonicBalanceResult(
        status=status, message=f"{status.message}: {detail}", harmonics=harmonics, frequency=math.nan,
        coefficients=coefficients, first_harmonic_amplitudes=nan, peak_amplitudes=nan, residual=math.nan,
        aliasing=math.nan, iterations=0, samples=0, section=-1,
    )


def _check_harmonics(harmonics: int) -> int:
    if isinstance(harmonics, bool) or not isinstance(harmonics, (int, np.integer)) or harmonics < 1:
        raise ValueError(f"harmonics must be a positive integer, got {harmonics!r}")
    return int(harmonics)


def harmonic_balance(
    problem: Problem,
    law: ControlLaw,
    harmonics: int,
    *,
    start: HarmonicBalanceResult | None = None,
    settings: HarmonicBalanceSettings = HarmonicBalanceSettings(),
) -> HarmonicBalanceResult:
    """A phase-locked state of the full network as a Fourier series with H harmonics.

    Parameters
    ----------
    problem
        The network and its sensors.
    law
        The control law, closed in through the actuator.
    harmonics
        H ≥ 1.
    start
        A previous result (another H or a nearby parameter value) to start Newton from;
        without it, the last period of a direct simulation (see the module docstring).
    settings
        Samples, tolerance and budgets.

    Returns
    -------
    HarmonicBalanceResult
        Never raises for anything the law does to the dynamics; see ``status``. A
        converged solution is not necessarily stable (harmonic balance does not decide
        stability; :func:`analysis.floquet.floquet` does).

    Raises
    ------
    ValueError
        If ``harmonics`` is not a positive integer or ``start`` has another N.
    """
    harmonics = _check_harmonics(harmonics)
    return _solve(problem, law, harmonics, _start(problem, law, harmonics, start, settings),
                  start.section if start is not None else -1, settings)


def _solve(problem: Problem, law: ControlLaw, harmonics: int, guess: tuple[np.ndarray, float] | None, section: int,
           settings: HarmonicBalanceSettings) -> HarmonicBalanceResult:
    """Newton from a guess (coefficients at any H, Ω); the section chosen from it if −1."""
    if guess is None:
        return _failed(problem, harmonics, HarmonicBalanceStatus.DIVERGED,
                       "the start simulation failed or did not oscillate")
    coefficients, omega = _resized(guess[0], harmonics), guess[1]
    if not (np.all(np.isfinite(coefficients)) and math.isfinite(omega) and omega > 0):
        return _failed(problem, harmonics, HarmonicBalanceStatus.DIVERGED, "non-finite start")
    if section < 0:
        section = int(np.argmax(_first_harmonics(coefficients)))
    coefficients = _shifted(coefficients, section)
    outcome = _newton(problem, law, harmonics, _pack(coefficients, omega), section, settings)
    return _result(problem, outcome, harmonics, section)


def harmonic_convergence(
    problem: Problem,
    law: ControlLaw,
    harmonics: Sequence[int] = (1, 3, 5, 7, 9),
    *,
    start: HarmonicBalanceResult | None = None,
    settings: HarmonicBalanceSettings = HarmonicBalanceSettings(),
) -> tuple[HarmonicBalanceResult, ...]:
    """Harmonic balance at several H, one orbit followed through H, in increasing H.

    The largest H is solved from ``start`` (or the direct simulation's last period),
    then each smaller H from the next larger converged solution (or, if none converged,
    from the same start). Going down in H keeps every row on the orbit the simulation
    settled on: going up from H = 1 would follow the one-harmonic solution, which for a
    law whose effect is of second order (cos ẋ1 on the sync preset: Ω = 1.3884,
    R = (1.43, 0.33) against the orbit's 1.3574, (2.49, 1.94)) is another solution
    altogether. A row that does not converge says so in its status.

    Returns
    -------
    tuple of HarmonicBalanceResult
        One per H, sorted by increasing H.

    Raises
    ------
    ValueError
        If ``harmonics`` is empty or holds a non-positive integer.
    """
    orders = sorted({_check_harmonics(h) for h in harmonics}, reverse=True)
    if not orders:
        raise ValueError("harmonics must name at least one number of harmonics")
    guess = _start(problem, law, orders[0], start, settings)
    section = start.section if start is not None else -1
    results = []
    for h in orders:
        result = _solve(problem, law, h, guess, section, settings)
        results.append(result)
        if result.converged:
            guess, section = (np.asarray(result.coefficients), result.frequency), result.section
    return tuple(reversed(results))


# ------------------------------------------------------------------------- continuation


class HarmonicBranchEnd(enum.Enum):
    """Why a harmonic-balance branch ended. ``value`` is the code, ``message`` says more."""

    PARAMETER_BOUND = ("parameter_bound", "the branch reached a bound of the parameter range")
    NO_OSCILLATION = ("no_oscillation", "the solution collapsed onto an equilibrium")
    STEP_TOO_SMALL = ("step_too_small", "the corrector failed down to min_step")
    POINT_BUDGET = ("point_budget", "max_points branch points computed")
    START_FAILED = ("start_failed", "no harmonic-balance solution at the start value")

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True, kw_only=True)
class HarmonicContinuationSettings:
    """Settings of :func:`continue_harmonic_balance`.

    Parameters
    ----------
    step, min_step, max_step
        Arclength steps (in the joint space of coefficients, Ω and the parameter).
    max_points
        Branch points computed at most.
    corrector_iterations
        Newton iterations of one corrector.
    fold_tolerance
        A fold is located when |dp/ds| of the unit tangent is below this.
    fold_iterations
        Bisection steps in the arclength to locate a fold.
    """

    step: float = 0.02
    min_step: float = 1e-6
    max_step: float = 0.1
    max_points: int = 300
    corrector_iterations: int = 8
    fold_tolerance: float = 1e-7
    fold_iterations: int = 60

    def __post_init__(self) -> None:
        if not 0 < self.min_step <= self.step <= self.max_step:
            raise ValueError("HarmonicContinuationSettings needs 0 < min_step <= step <= max_step, got "
                             f"{self.min_step}, {self.step}, {self.max_step}")
        for name in ("max_points", "corrector_iterations", "fold_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"HarmonicContinuationSettings.{name} must be >= 1, got {getattr(self, name)}")
        if not (math.isfinite(self.fold_tolerance) and self.fold_tolerance > 0):
            raise ValueError(f"HarmonicContinuationSettings.fold_tolerance must be positive, got {self.fold_tolerance}")


@dataclass(frozen=True, slots=True, kw_only=True)
class HarmonicFold:
    """A fold of the harmonic-balance branch: the parameter turns, two solutions merge.

    Parameters
    ----------
    value
        The parameter at the fold.
    frequency
        Ω at the fold.
    first_harmonic_amplitudes
        R_j at the fold.
    located
        Whether |dp/ds| fell below ``fold_tolerance`` (else only bracketed).
    bracket
        Parameter values of the branch points on either side.
    index
        The fold lies between branch points ``index`` and ``index + 1``.
    """

    value: float
    frequency: float
    first_harmonic_amplitudes: tuple[float, ...]
    located: bool
    bracket: tuple[float, float]
    index: int

    def to_json(self) -> dict:
        number = json_number
        return {"value": number(self.value), "frequency": number(self.frequency),
                "first_harmonic_amplitudes": [number(r) for r in self.first_harmonic_amplitudes],
                "located": self.located, "bracket": [number(b) for b in self.bracket], "index": self.index}


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class HarmonicBranch:
    """A branch of harmonic-balance solutions in one parameter.

    Stability is not decided here: a branch through a fold has a stable and an unstable
    side, which only the Floquet multipliers of the full orbit tell apart.

    Parameters
    ----------
    parameter, bounds, harmonics
        What was continued, over which range, with how many harmonics.
    values, frequencies
        Parameter and Ω at each point, shape (K,).
    coefficients
        Shape (K, N, 2H+1), as :attr:`HarmonicBalanceResult.coefficients`.
    first_harmonic_amplitudes
        Shape (K, N).
    residuals
        ‖projected residual‖∞ at each point.
    folds
        The folds met, in branch order.
    end, message
        Why the branch ended.
    start
        The harmonic-balance solution at the start value.
    """

    parameter: str
    bounds: tuple[float, float]
    harmonics: int
    values: np.ndarray
    frequencies: np.ndarray
    coefficients: np.ndarray
    first_harmonic_amplitudes: np.ndarray
    residuals: np.ndarray
    folds: tuple[HarmonicFold, ...]
    end: HarmonicBranchEnd
    message: str
    start: HarmonicBalanceResult

    @property
    def threshold(self) -> float | None:
        """The first fold's parameter value (the locking threshold for a synchronising law)."""
        return self.folds[0].value if self.folds else None

    def to_json(self) -> dict:
        number = json_number
        return {
            "parameter": self.parameter, "bounds": [number(b) for b in self.bounds], "harmonics": self.harmonics,
            "values": [number(v) for v in self.values], "frequencies": [number(v) for v in self.frequencies],
            "first_harmonic_amplitudes": [[number(r) for r in row] for row in self.first_harmonic_amplitudes],
            "residuals": [number(v) for v in self.residuals], "folds": [f.to_json() for f in self.folds],
            "end": self.end.code, "message": self.message, "start": self.start.to_json(),
        }


@dataclass(frozen=True, slots=True, eq=False)
class _Family:
    """The residual as a function of (coefficients, Ω, parameter) at fixed H, M and section."""

    problem: Problem
    law: ControlLaw
    name: str
    harmonics: int
    samples: int
    section: int

    def at(self, value: float) -> _Balance:
        problem, law = apply_parameter(self.problem, self.law, self.name, value)
        return _balance(problem, law, self.harmonics, self.samples, self.section)

    def residual(self, w: np.ndarray) -> np.ndarray:
        return self.at(float(w[-1])).residual(w[:-1])

    def jacobian(self, w: np.ndarray) -> np.ndarray:
        """[F_z | F_p], central differences (F_p through apply_parameter at p ± δ)."""
        balance = self.at(float(w[-1]))
        z = w[:-1]
        fz = _jacobian(balance.residual, z)
        step = 1e-6 * max(1.0, abs(float(w[-1])))
        fp = (self.at(float(w[-1]) + step).residual(z) - self.at(float(w[-1]) - step).residual(z)) / (2.0 * step)
        return np.column_stack((fz, fp))


def _tangent(jacobian: np.ndarray, previous: np.ndarray) -> np.ndarray | None:
    """The unit null vector of [F_z | F_p], oriented along ``previous``."""
    try:
        t = np.linalg.solve(np.vstack((jacobian, previous[None, :])), np.eye(len(previous))[-1])
    except np.linalg.LinAlgError:
        return None
    t /= np.linalg.norm(t)
    return t if t @ previous >= 0 else -t


def _correct(family: _Family, predicted: np.ndarray, tangent: np.ndarray, iterations: int,
             tolerance: float) -> np.ndarray | None:
    """Newton on [F(w); tᵀ(w − w_pred)] = 0; None if it does not converge."""
    w = predicted.copy()
    for _ in range(iterations):
        f = family.residual(w)
        norm = float(np.max(np.abs(f)))
        if not math.isfinite(norm):
            return None
        if norm <= tolerance * _scale(w[:-1]):
            return w
        try:
            step = np.linalg.solve(np.vstack((family.jacobian(w), tangent[None, :])),
                                   -np.concatenate((f, [tangent @ (w - predicted)])))
        except np.linalg.LinAlgError:
            return None
        w = w + step
        if not (w[-2] > 0 and np.all(np.isfinite(w))):
            return None
    f = family.residual(w)
    return w if float(np.max(np.abs(f))) <= tolerance * _scale(w[:-1]) else None


def continue_harmonic_balance(
    problem: Problem,
    law: ControlLaw,
    parameter: str,
    bounds: tuple[float, float],
    harmonics: int,
    *,
    start_value: float | None = None,
    direction: int = -1,
    start: HarmonicBalanceResult | None = None,
    settings: HarmonicBalanceSettings = HarmonicBalanceSettings(),
    continuation: HarmonicContinuationSettings = HarmonicContinuationSettings(),
) -> HarmonicBranch:
    """Pseudo-arclength continuation of a harmonic-balance solution in one parameter.

    Parameters
    ----------
    problem, law
        As for :func:`harmonic_balance`.
    parameter
        A law constant, ``gamma`` (a gain on the law), ``c``, ``c1`` or ``delta_omega``
        (:func:`analysis.parameters.apply_parameter`).
    bounds
        (lower, upper) range of the parameter; the branch stops at either bound.
    harmonics
        H.
    start_value
        Where to start (default: the parameter's value for the problem and law as given,
        γ = 1 for the gain).
    direction
        −1 to start towards the lower bound, +1 towards the upper.
    start
        A solution at ``start_value`` to start from (else :func:`harmonic_balance`).
    settings, continuation
        Harmonic balance and continuation settings.

    Returns
    -------
    HarmonicBranch
        The branch with its folds. The sample count M is the start's (after its
        aliasing check) and is kept along the branch. A fold is where two solutions (in the locking
        problem: the stable and the unstable locked orbit) merge and the locked solution
        ceases to exist; the first fold of a synchronising law is the harmonic-balance
        prediction of the locking threshold. Stability along the branch is not decided
        by harmonic balance (use :func:`analysis.floquet.floquet`).

    Raises
    ------
    ConfigError
        On an unknown parameter.
    ValueError
        On bounds that are not increasing and finite, a start value outside them, or a
        direction other than ±1.
    """
    harmonics = _check_harmonics(harmonics)
    lower, upper = (float(b) for b in bounds)
    if not (math.isfinite(lower) and math.isfinite(upper) and lower < upper):
        raise ValueError(f"bounds must be finite and increasing, got {bounds}")
    if direction not in (-1, 1):
        raise ValueError(f"direction must be -1 or +1, got {direction}")
    value = nominal_value(problem, law, parameter) if start_value is None else float(start_value)
    if not lower <= value <= upper:
        raise ValueError(f"start value {parameter} = {value} lies outside the bounds ({lower}, {upper})")
    first_problem, first_law = apply_parameter(problem, law, parameter, value)
    initial = harmonic_balance(first_problem, first_law, harmonics, start=start, settings=settings)

    def branch(points: list[np.ndarray], folds: list[HarmonicFold], end: HarmonicBranchEnd,
               detail: str = "") -> HarmonicBranch:
        w = np.array(points) if points else np.zeros((0, initial.coefficients.size + 2))
        n = problem.network.size
        coefficients = w[:, :-2].reshape(len(w), n, 2 * harmonics + 1)
        arrays = dict(values=w[:, -1].copy(), frequencies=w[:, -2].copy(), coefficients=coefficients.copy(),
                      first_harmonic_amplitudes=np.hypot(coefficients[:, :, 1], coefficients[:, :, 2]),
                      residuals=np.array([float(np.max(np.abs(family.residual(p)))) for p in points])
                      if points else np.zeros(0))
        for array in arrays.values():
            array.setflags(write=False)
        folded = "; ".join(f"fold at {parameter} = {f.value:.8g} (Ω = {f.frequency:.8g})" for f in folds)
        message = "; ".join(part for part in (end.message, detail, folded) if part)
        return HarmonicBranch(parameter=parameter, bounds=(lower, upper), harmonics=harmonics, folds=tuple(folds),
                              end=end, message=message, start=initial, **arrays)

    family = _Family(problem, law, parameter, harmonics, initial.samples, initial.section)
    if not initial.converged:
        return branch([], [], HarmonicBranchEnd.START_FAILED, initial.message)
    w = np.concatenate((np.asarray(initial.coefficients).ravel(), [initial.frequency, value]))
    orientation = np.zeros(len(w))
    orientation[-1] = float(direction)
    tangent = _tangent(family.jacobian(w), orientation)
    if tangent is None:
        return branch([w], [], HarmonicBranchEnd.STEP_TOO_SMALL, "singular Jacobian at the start")
    points, folds = [w], []
    step = continuation.step
    tolerance = settings.tolerance
    while len(points) < continuation.max_points:
        corrected = _correct(family, w + step * tangent, tangent, continuation.corrector_iterations, tolerance)
        following = None if corrected is None else _tangent(family.jacobian(corrected), tangent)
        if corrected is None or following is None:
            step *= 0.5
            if step < continuation.min_step:
                return branch(points, folds, HarmonicBranchEnd.STEP_TOO_SMALL, f"at {parameter} = {w[-1]:.8g}")
            continue
        if not lower <= corrected[-1] <= upper:
            edge = upper if corrected[-1] > upper else lower
            at_edge = _newton(*apply_parameter(problem, law, parameter, edge), harmonics, corrected[:-1],
                              family.section, settings)
            if at_edge.status is HarmonicBalanceStatus.CONVERGED and at_edge.samples == family.samples:
                points.append(np.concatenate((at_edge.z, [edge])))
            return branch(points, folds, HarmonicBranchEnd.PARAMETER_BOUND)
        if following[-1] * tangent[-1] < 0:
            folds.append(_locate_fold(family, w, tangent, step, corrected, len(points) - 1, tolerance, continuation))
        if float(np.max(_first_harmonics(corrected[:-2].reshape(problem.network.size, -1)))) < settings.amplitude_floor:
            points.append(corrected)
            return branch(points, folds, HarmonicBranchEnd.NO_OSCILLATION)
        points.append(corrected)
        w, tangent = corrected, following
        step = min(continuation.max_step, 1.5 * step)
    return branch(points, folds, HarmonicBranchEnd.POINT_BUDGET)


def _locate_fold(family: _Family, w: np.ndarray, tangent: np.ndarray, step: float, beyond: np.ndarray, index: int,
                 tolerance: float, settings: HarmonicContinuationSettings) -> HarmonicFold:
    """Bisection in the arclength σ ∈ (0, step) from w for the zero of dp/ds."""
    low, high = 0.0, step
    low_sign = tangent[-1]
    best = beyond
    best_slope = math.inf
    located = False
    for _ in range(settings.fold_iterations):
        middle = 0.5 * (low + high)
        point = _correct(family, w + middle * tangent, tangent, settings.corrector_iterations, tolerance)
        slope = None if point is None else _tangent(family.jacobian(point), tangent)
        if slope is None:
            break
        if abs(slope[-1]) < best_slope:
            best, best_slope = point, abs(slope[-1])
        if best_slope < settings.fold_tolerance:
            located = True
            break
        if slope[-1] * low_sign > 0:
            low = middle
        else:
            high = middle
        if high - low < 1e-14 * max(1.0, step):
            break
    n = family.problem.network.size
    coefficients = best[:-2].reshape(n, -1)
    return HarmonicFold(value=float(best[-1]), frequency=float(best[-2]),
                        first_harmonic_amplitudes=tuple(float(r) for r in _first_harmonics(coefficients)),
                        located=located, bracket=(float(w[-1]), float(beyond[-1])), index=index)
