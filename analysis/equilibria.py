"""Stationary solutions of the averaged system, their stability, and the sync prediction.

Method
------
1. Newton's method (damped: the step is halved until ‖F‖ decreases) from a fixed set of
   starts: amplitudes ``s · 2/√β_j`` for several scales ``s`` (also one oscillator nearly
   quenched), phase differences on a grid (N = 2) or seeded random (N > 2).
2. Integration of the averaged system to steady state (scipy LSODA with the analytic
   Jacobian) from the state matching the network's initial condition and from the
   uncontrolled limit cycle; an end point at rest is polished by Newton. An amplitude
   that collapses to zero stops the integration and is reported, and so does an
   integration that has not reached its end after ``integration_max_steps`` steps (the
   step size collapses on some nonpolynomial laws: ``xdot0*exp(-xdot1)`` from the
   uncontrolled limit cycle takes 10⁵ steps for t = 0.1 of 4000).
3. Duplicates (phases compared modulo 2π, an amplitude sign flip folded into the phase)
   are merged; each equilibrium is classified by the eigenvalues of the analytic
   Jacobian (Strogatz, *Nonlinear Dynamics and Chaos*, §6.3): stable if every real part
   is below ``-stability_tolerance``, unstable if one is above ``+stability_tolerance``,
   neutral otherwise.
4. The trivial state (all amplitudes zero) is always an equilibrium of the averaged
   equations; polar coordinates are singular there, so it is classified with the
   Cartesian linearisation (:meth:`AveragedSystem.origin_matrix`); its phases are None.

A parameter point is predicted *synchronised* when a stable equilibrium with every
``R_j > amplitude_threshold`` exists: the phase differences are locked and all
oscillators oscillate at one frequency ``omega_ref + θ̇_0``.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import LSODA
from scipy.optimize import brentq

from .averaging import AMPLITUDE_FLOOR, AveragedSystem
from .branches import wrap_phase

logger = logging.getLogger(__name__)

_EPS = np.finfo(float).eps


class Stability(enum.StrEnum):
    """Linear stability of an equilibrium."""

    STABLE = "stable"
    UNSTABLE = "unstable"
    NEUTRAL = "neutral"


class NewtonStatus(enum.Enum):
    """How one Newton run ended. ``value`` is the code, ``message`` says more."""

    CONVERGED = ("converged", "the residual fell below the tolerance")
    MAX_ITERATIONS = ("max_iterations", "no convergence within the iteration budget")
    AMPLITUDE_COLLAPSE = ("amplitude_collapse", "an amplitude went to zero, where the phase is undefined")
    SINGULAR_JACOBIAN = ("singular_jacobian", "the Jacobian is singular or not finite")

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message


@dataclass(frozen=True, slots=True, kw_only=True)
class EquilibriumSettings:
    """Settings of :func:`find_equilibria`.

    Parameters
    ----------
    tolerance
        Newton stops when the max-norm of the vector field is below this.
    max_iterations
        Newton iterations per start.
    amplitude_scales
        Start amplitudes as multiples of each oscillator's uncontrolled ``2/√β_j``.
    phase_starts
        Number of start phase differences per phase (a grid over (−π, π]).
    integration_time
        Length of the integrations to steady state, in units of the slow time.
    integration_max_steps
        Steps an integration may take before it is given up (reported as a note): the
        paper's laws need 3 000–9 000 steps for ``integration_time = 4000``.
    stability_tolerance
        Real parts within ± this count as zero (neutral).
    amplitude_threshold
        Amplitudes at or below this count as quenched for the sync prediction.
    seed
        Seeds the random phase starts for N > 2 oscillators.
    """

    tolerance: float = 1e-11
    max_iterations: int = 60
    amplitude_scales: tuple[float, ...] = (0.5, 1.0, 1.5)
    phase_starts: int = 6
    integration_time: float = 4000.0
    integration_max_steps: int = 40_000
    stability_tolerance: float = 1e-9
    amplitude_threshold: float = 1e-6
    seed: int = 20261212

    def __post_init__(self) -> None:
        if not self.tolerance > 0:
            raise ValueError(f"tolerance must be > 0, got {self.tolerance}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if not self.amplitude_scales or min(self.amplitude_scales) <= 0:
            raise ValueError(f"amplitude_scales must be positive numbers, got {self.amplitude_scales}")
        if self.phase_starts < 1:
            raise ValueError(f"phase_starts must be >= 1, got {self.phase_starts}")
        if not self.integration_time > 0:
            raise ValueError(f"integration_time must be > 0, got {self.integration_time}")
        if self.integration_max_steps < 1:
            raise ValueError(f"integration_max_steps must be >= 1, got {self.integration_max_steps}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Equilibrium:
    """A stationary solution of the averaged system.

    ``state`` has None for the phase differences of the trivial state (undefined);
    ``eigenvalues`` are those of the Jacobian (2N − 1 of them), or of the Cartesian
    linearisation for the trivial state (2N), sorted by decreasing real part.
    ``frequency`` is the common oscillation frequency ``omega_ref + θ̇_0`` (NaN for the
    trivial state).
    """

    state: tuple[float | None, ...]
    eigenvalues: tuple[complex, ...]
    stability: Stability
    residual: float
    frequency: float
    trivial: bool = False

    @property
    def stable(self) -> bool:
        return self.stability is Stability.STABLE


@dataclass(frozen=True, slots=True, kw_only=True)
class EquilibriumSearch:
    """Result of :func:`find_equilibria`: the equilibria and what else was observed."""

    state_names: tuple[str, ...]
    equilibria: tuple[Equilibrium, ...]
    notes: tuple[str, ...]
    newton_runs: int
    newton_converged: int


def normalise(state: np.ndarray, size: int) -> np.ndarray:
    """Fold negative amplitudes into the phases and wrap the phases into (−π, π].

    ``(−R_j, θ_j)`` and ``(R_j, θ_j + π)`` are the same oscillation; ψ_j = θ_j − θ_0.
    """
    out = np.array(state, dtype=float)
    if out[0] < 0:
        out[0] = -out[0]
        out[size:] -= math.pi
    for j in range(1, size):
        if out[j] < 0:
            out[j] = -out[j]
            out[size + j - 1] += math.pi
    out[size:] = wrap_phase(out[size:])
    return out


def newton(system: AveragedSystem, start: np.ndarray, settings: EquilibriumSettings) -> tuple[np.ndarray, NewtonStatus]:
    """Damped Newton iteration for ``F(state) = 0`` from ``start``.

    Quadratically convergent near a regular root; the step is halved (up to 30 times)
    until the residual's max-norm decreases, which keeps far starts from jumping across
    the R = 0 singularity.
    """
    state = np.array(start, dtype=float)
    value = system.vector_field(state)
    for _ in range(settings.max_iterations):
        if not np.all(np.isfinite(value)):
            return state, NewtonStatus.AMPLITUDE_COLLAPSE
        residual = float(np.max(np.abs(value)))
        if residual < settings.tolerance:
            return _polish(system, state, value), NewtonStatus.CONVERGED
        jacobian = system.jacobian(state)
        if not np.all(np.isfinite(jacobian)):
            return state, NewtonStatus.SINGULAR_JACOBIAN
        try:
            step = np.linalg.solve(jacobian, -value)
        except np.linalg.LinAlgError:
            return state, NewtonStatus.SINGULAR_JACOBIAN
        scale = 1.0
        for _ in range(30):
            trial = state + scale * step
            if np.all(np.abs(trial[: system.size]) > AMPLITUDE_FLOOR):
                trial_value = system.vector_field(trial)
                if np.all(np.isfinite(trial_value)) and np.max(np.abs(trial_value)) < residual:
                    break
            scale *= 0.5
        else:
            # No decrease along the Newton direction: a local minimum of ‖F‖ that is not a root.
            return state, NewtonStatus.MAX_ITERATIONS
        state, value = trial, trial_value
        if np.any(np.abs(state[: system.size]) < 1e3 * AMPLITUDE_FLOOR):
            return state, NewtonStatus.AMPLITUDE_COLLAPSE
    residual = float(np.max(np.abs(value)))
    return state, (NewtonStatus.CONVERGED if residual < settings.tolerance else NewtonStatus.MAX_ITERATIONS)


def _polish(system: AveragedSystem, state: np.ndarray, value: np.ndarray) -> np.ndarray:
    # Two more full steps once the residual is small: near a fold or pitchfork the
    # Jacobian is nearly singular and a residual of 1e-11 still leaves the state off by
    # 1e-11 / |eigenvalue|; quadratic convergence removes that almost for free.
    for _ in range(2):
        try:
            step = np.linalg.solve(system.jacobian(state), -value)
        except np.linalg.LinAlgError:
            break
        trial = state + step
        trial_value = system.vector_field(trial)
        if not (np.all(np.isfinite(trial_value)) and np.max(np.abs(trial_value)) <= np.max(np.abs(value))):
            break
        state, value = trial, trial_value
    return state


def classify(eigenvalues: np.ndarray, tolerance: float) -> Stability:
    """Stability from eigenvalues: all Re < −tol stable, any Re > tol unstable, else neutral."""
    real = np.real(eigenvalues)
    if np.all(real < -tolerance):
        return Stability.STABLE
    if np.any(real > tolerance):
        return Stability.UNSTABLE
    return Stability.NEUTRAL


def _sorted(eigenvalues: np.ndarray) -> tuple[complex, ...]:
    order = np.lexsort((-np.imag(eigenvalues), -np.real(eigenvalues)))
    return tuple(complex(eigenvalues[i]) for i in order)


def _equilibrium(system: AveragedSystem, state: np.ndarray, settings: EquilibriumSettings) -> Equilibrium:
    eigenvalues = np.linalg.eigvals(system.jacobian(state))
    return Equilibrium(
        state=tuple(float(v) for v in state),
        eigenvalues=_sorted(eigenvalues),
        stability=classify(eigenvalues, settings.stability_tolerance),
        residual=float(np.max(np.abs(system.vector_field(state)))),
        frequency=float(system.parameters.get("omega_ref", math.nan) + system.frequency_shift(state)),
    )


def trivial_equilibrium(system: AveragedSystem, settings: EquilibriumSettings) -> Equilibrium:
    """The zero-amplitude state, classified by the Cartesian linearisation."""
    eigenvalues = np.linalg.eigvals(system.origin_matrix())
    return Equilibrium(
        state=(0.0,) * system.size + (None,) * (system.size - 1),
        eigenvalues=_sorted(eigenvalues),
        stability=classify(eigenvalues, settings.stability_tolerance),
        residual=0.0,
        frequency=math.nan,
        trivial=True,
    )


def start_states(system: AveragedSystem, base_amplitudes: np.ndarray, settings: EquilibriumSettings) -> list[np.ndarray]:
    """Newton starts: amplitude patterns × phase patterns (see the module docstring)."""
    size = system.size
    patterns = [scale * base_amplitudes for scale in settings.amplitude_scales]
    for j in range(size if size > 1 else 0):
        nearly_quenched = base_amplitudes.copy()
        nearly_quenched[j] *= 0.01
        patterns.append(nearly_quenched)
    if size == 1:
        return patterns
    grid = -math.pi + 2.0 * math.pi * (np.arange(settings.phase_starts) + 0.5) / settings.phase_starts
    if size == 2:
        phases = [np.array([p]) for p in grid]
    else:
        rng = np.random.default_rng(settings.seed)
        count = settings.phase_starts * (size - 1)
        phases = [np.zeros(size - 1)] + list(rng.uniform(-math.pi, math.pi, size=(count, size - 1)))
    return [np.concatenate((a, p)) for a in patterns for p in phases]


def _same(a: np.ndarray, b: np.ndarray, size: int) -> bool:
    amplitude = np.max(np.abs(a[:size] - b[:size]) / (1e-3 + np.abs(a[:size])))
    phase = max((abs(wrap_phase(x - y)) for x, y in zip(a[size:], b[size:])), default=0.0)
    return amplitude < 1e-6 and phase < 1e-6


def integrate_to_rest(
    system: AveragedSystem, start: np.ndarray, settings: EquilibriumSettings
) -> tuple[np.ndarray, str | None]:
    """Integrate the averaged system from ``start``; the end state and a note (or None).

    The note reports an amplitude collapse (the oscillator is quenched; its phase has no
    meaning), a state still moving at the end (no stationary solution reached: e.g.
    phase drift, unlocked), or an integration given up after
    ``settings.integration_max_steps`` steps.

    Method: scipy's LSODA stepped here rather than through ``solve_ivp``, which has no
    bound on the number of steps; the collapse of an amplitude (``min_j R_j = 1e-8``) is
    located on the step's dense output as ``solve_ivp`` locates a terminal event.
    """

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        value = system.vector_field(y)
        return np.where(np.isfinite(value), value, 0.0)

    def collapse(y: np.ndarray) -> float:
        return float(np.min(np.abs(y[: system.size]))) - 1e-8

    solver = LSODA(rhs, 0.0, np.asarray(start, dtype=float), settings.integration_time,
                   jac=lambda t, y: np.nan_to_num(system.jacobian(y)), rtol=1e-9, atol=1e-11)
    watch = system.size > 1
    previous = collapse(solver.y) if watch else 0.0
    steps = 0
    while solver.status == "running":
        if steps == settings.integration_max_steps:
            return solver.y.copy(), (
                f"integration from {np.round(start, 3).tolist()} given up after {steps} steps at t = "
                f"{solver.t:.3g} of {settings.integration_time:g} (the step size collapsed): no stationary state "
                "reached")
        t_old = solver.t
        message = solver.step()
        steps += 1
        if solver.status == "failed":
            return solver.y.copy(), f"integration from {np.round(start, 3).tolist()} failed: {message}"
        if watch:
            current = collapse(solver.y)
            if (previous <= 0 <= current) or (previous >= 0 >= current):  # solve_ivp's test
                dense = solver.dense_output()
                when = brentq(lambda t: collapse(dense(t)), t_old, solver.t, xtol=4 * _EPS, rtol=4 * _EPS)
                end = dense(when)
                quenched = int(np.argmin(np.abs(end[: system.size])))
                return end, (
                    f"from {np.round(start, 3).tolist()} the amplitude R{quenched} decays to zero "
                    f"(t = {when:.0f}): oscillator {quenched} is quenched; its phase is undefined"
                )
            previous = current
    end = solver.y.copy()
    speed = float(np.max(np.abs(system.vector_field(end))))
    if not speed < 1e-6:
        return end, (
            f"from {np.round(start, 3).tolist()} the averaged system is still moving after t = "
            f"{settings.integration_time:g} (|F| = {speed:.2g}): no stationary state reached (phase drift)"
        )
    return end, None


def find_equilibria(
    system: AveragedSystem,
    base_amplitudes: np.ndarray,
    *,
    integration_starts: tuple[np.ndarray, ...] = (),
    settings: EquilibriumSettings = EquilibriumSettings(),
) -> EquilibriumSearch:
    """Find and classify the stationary solutions of an averaged system.

    Parameters
    ----------
    system
        The averaged amplitude/phase system.
    base_amplitudes
        Typical amplitudes (the uncontrolled ``2/√β_j``) that scale the Newton starts.
    integration_starts
        States from which the system is also integrated to steady state.
    settings
        Tolerances, starts and stability threshold.

    Returns
    -------
    EquilibriumSearch
        Equilibria (the trivial state first, then by decreasing R_0), notes on
        collapses and drifts, and Newton statistics. Never raises for what the dynamics do.
    """
    base = np.asarray(base_amplitudes, dtype=float)
    size = system.size
    found: list[np.ndarray] = []
    notes: list[str] = []
    converged = 0

    def add(state: np.ndarray) -> None:
        state = normalise(state, size)
        if np.any(state[:size] <= settings.amplitude_threshold):
            return
        if not any(_same(state, other, size) for other in found):
            found.append(state)

    starts = start_states(system, base, settings)
    for start in starts:
        state, status = newton(system, start, settings)
        if status is NewtonStatus.CONVERGED:
            converged += 1
            add(state)
    for start in integration_starts:
        end, note = integrate_to_rest(system, np.asarray(start, dtype=float), settings)
        if note:
            notes.append(note)
            continue
        state, status = newton(system, end, settings)
        if status is NewtonStatus.CONVERGED:
            add(state)
        else:
            notes.append(f"the rest state {np.round(end, 4).tolist()} did not polish by Newton: {status.message}")
    found.sort(key=lambda s: -s[0])
    equilibria = [trivial_equilibrium(system, settings)] + [_equilibrium(system, s, settings) for s in found]
    return EquilibriumSearch(
        state_names=system.state_names,
        equilibria=tuple(equilibria),
        notes=tuple(notes),
        newton_runs=len(starts),
        newton_converged=converged,
    )


def is_synchronised(search: EquilibriumSearch, amplitude_threshold: float = 1e-6) -> bool:
    """A stable equilibrium with every amplitude above the threshold exists (phase-locked)."""
    for equilibrium in search.equilibria:
        if equilibrium.trivial or not equilibrium.stable:
            continue
        size = (len(equilibrium.state) + 1) // 2
        if all(r is not None and r > amplitude_threshold for r in equilibrium.state[:size]):
            return True
    return False
