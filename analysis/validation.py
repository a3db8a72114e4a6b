"""Validation of the averaged prediction against direct simulation of the full network.

At each parameter point (a mapping of overrides, see :mod:`analysis.overrides`) the
averaged analysis predicts

* whether the oscillators synchronise (a stable phase-locked equilibrium exists), and
* the amplitudes the full simulation will show: the averaged system is integrated from
  the network's initial condition over the same window, and the largest ``R_j`` over
  the trailing ``amplitude_window_fraction`` of the window is taken. For a locked point
  this is the stationary amplitude; for a drifting one it is the top of the beating
  envelope, which is what half of max − min of ``x_j`` measures.

The full network is integrated by the reference evaluator (:func:`crystalbox.simulate`,
DOP853 at rtol 1e-9), its amplitudes measured by :func:`crystalbox.frequency.amplitudes`
over the same trailing window and its observed frequencies by the ``robust`` crossing
measure over the second half of the window: it counts as synchronised when
``max Ω − min Ω`` is below ``frequency_tolerance``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.integrate import solve_ivp

from crystalbox import ControlLaw, MeasureSettings, Problem, simulate
from crystalbox.frequency import FrequencyMeasure, amplitudes, observed_frequencies

from .analyze import analyze
from .averaging import AveragedSystem, reduced_trajectory_start
from .equilibria import EquilibriumSettings

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class ValidationSettings:
    """Window and thresholds of :func:`validate`.

    Parameters
    ----------
    periods
        Length of the window in periods of oscillator 0 (the presets use 2000; 400 is
        enough for the transients at α = 0.1, whose slow time scale is 2/α = 20).
    samples_per_period
        Output samples per period; 40 bounds the sampling error of a peak by
        1 − cos(π/40) ≈ 0.3 %.
    amplitude_window_fraction
        Trailing fraction of the window in which amplitudes are measured.
    frequency_tolerance
        The full system counts as synchronised when ``max Ω − min Ω`` is below this.
    """

    periods: float = 400.0
    samples_per_period: int = 40
    amplitude_window_fraction: float = 0.1
    frequency_tolerance: float = 2e-3

    def __post_init__(self) -> None:
        if not self.periods > 0 or self.samples_per_period < 4:
            raise ValueError("periods must be > 0 and samples_per_period >= 4")
        if not 0 < self.amplitude_window_fraction < 1:
            raise ValueError(f"amplitude_window_fraction must be in (0, 1), got {self.amplitude_window_fraction}")


@dataclass(frozen=True, slots=True, kw_only=True)
class PointComparison:
    """Averaged prediction and full simulation at one parameter point.

    ``status`` is the reference simulation's status code; when it is not ``success`` the
    simulated values are NaN and the point does not count as agreeing.
    """

    overrides: tuple[tuple[str, float], ...]
    predicted_synchronised: bool
    simulated_synchronised: bool
    predicted_amplitudes: tuple[float, ...]
    stationary_amplitudes: tuple[float, ...] | None
    simulated_amplitudes: tuple[float, ...]
    simulated_frequencies: tuple[float, ...]
    status: str

    @property
    def amplitude_error(self) -> float:
        """Largest relative difference of predicted and simulated amplitudes."""
        predicted = np.asarray(self.predicted_amplitudes)
        simulated = np.asarray(self.simulated_amplitudes)
        return float(np.max(np.abs(predicted - simulated) / np.abs(simulated)))

    @property
    def agrees(self) -> bool:
        return self.status == "success" and self.predicted_synchronised == self.simulated_synchronised


@dataclass(frozen=True, slots=True, kw_only=True)
class ValidationReport:
    """All comparisons and their summary."""

    law: ControlLaw
    comparisons: tuple[PointComparison, ...]

    @property
    def sync_agreement(self) -> float:
        """Fraction of points where the sync predictions agree."""
        return sum(c.agrees for c in self.comparisons) / len(self.comparisons)

    @property
    def max_amplitude_error(self) -> float:
        return max(c.amplitude_error for c in self.comparisons)

    def format_text(self) -> str:
        """A table: overrides, sync predicted / simulated, amplitudes and their error."""
        lines = [f"law {self.law}: sync agreement {self.sync_agreement:.0%}, "
                 f"max amplitude error {self.max_amplitude_error:.2%}"]
        for c in self.comparisons:
            where = ", ".join(f"{n}={v:g}" for n, v in c.overrides) or "(preset)"
            lines.append(
                f"  {where:<34} sync {str(c.predicted_synchronised):<5}/{str(c.simulated_synchronised):<5} "
                f"R {np.round(c.predicted_amplitudes, 4).tolist()} vs {np.round(c.simulated_amplitudes, 4).tolist()} "
                f"({c.amplitude_error:.2%}) dOmega {np.ptp(c.simulated_frequencies):.2e}"
            )
        return "\n".join(lines)


def averaged_amplitudes(
    system: AveragedSystem, start: np.ndarray, t_end: float, window_fraction: float
) -> tuple[float, ...]:
    """Largest ``R_j`` over the trailing window of the averaged trajectory from ``start``."""

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        value = system.vector_field(y)
        return np.where(np.isfinite(value), value, 0.0)

    t_window = np.linspace((1.0 - window_fraction) * t_end, t_end, 2001)
    solution = solve_ivp(
        rhs, (0.0, t_end), start, method="LSODA", jac=lambda t, y: np.nan_to_num(system.jacobian(y)),
        t_eval=t_window, rtol=1e-9, atol=1e-11,
    )
    if not solution.success:
        logger.warning("averaged integration failed: %s", solution.message)
        return (math.nan,) * system.size
    return tuple(float(v) for v in np.max(np.abs(solution.y[: system.size]), axis=1))


def compare_point(
    problem: Problem,
    law: ControlLaw,
    overrides: Mapping[str, float],
    settings: ValidationSettings = ValidationSettings(),
    equilibrium_settings: EquilibriumSettings = EquilibriumSettings(),
) -> PointComparison:
    """Averaged prediction versus reference simulation at one parameter point."""
    analysis = analyze(problem, law, overrides, settings=equilibrium_settings)
    network = analysis.problem.network
    t_end = settings.periods * 2.0 * math.pi / network.omega[0]
    window = replace(
        analysis.problem.simulation,
        t_start=0.0,
        t_end=t_end,
        n_samples=int(settings.periods * settings.samples_per_period) + 1,
    )
    start = reduced_trajectory_start(analysis.problem)
    predicted = averaged_amplitudes(analysis.system, start, t_end, settings.amplitude_window_fraction)
    stationary = None
    if analysis.synchronised:
        locked = [e for e in analysis.search.equilibria if e.stable and not e.trivial]
        closest = min(locked, key=lambda e: float(np.max(np.abs(np.asarray(e.state[: network.size]) - predicted))))
        stationary = tuple(float(r) for r in closest.state[: network.size])
    trajectory = simulate(network, law, analysis.problem.primitives.sensors, window)
    if trajectory.status.ok:
        simulated = amplitudes(trajectory.x, settings.amplitude_window_fraction)
        measure = MeasureSettings(kind=FrequencyMeasure.ROBUST, transient_fraction=0.5)
        omega = observed_frequencies(trajectory.t, trajectory.x, measure)
        synchronised = bool(np.all(np.isfinite(omega)) and np.ptp(omega) < settings.frequency_tolerance)
    else:
        simulated = omega = np.full(network.size, np.nan)
        synchronised = False
    return PointComparison(
        overrides=tuple(sorted((str(n), float(v)) for n, v in overrides.items())),
        predicted_synchronised=analysis.synchronised,
        simulated_synchronised=synchronised,
        predicted_amplitudes=predicted,
        stationary_amplitudes=stationary,
        simulated_amplitudes=tuple(float(a) for a in simulated),
        simulated_frequencies=tuple(float(w) for w in omega),
        status=trajectory.status.code,
    )


def validate(
    problem: Problem,
    law: ControlLaw,
    points: Sequence[Mapping[str, float]],
    settings: ValidationSettings = ValidationSettings(),
    equilibrium_settings: EquilibriumSettings = EquilibriumSettings(),
) -> ValidationReport:
    """Compare the averaged prediction with the full simulation at a grid of points.

    Parameters
    ----------
    problem
        The problem; each point's overrides are applied to it.
    law
        The control law.
    points
        Override mappings, e.g. ``[{"c": 0.01}, {"c": 0.03, "omega1": 1.40}]``; ``{}``
        is the problem as given.
    settings, equilibrium_settings
        Window, thresholds, equilibrium search.

    Returns
    -------
    ValidationReport
        One :class:`PointComparison` per point, in order.

    Raises
    ------
    ValueError
        If ``points`` is empty.
    crystalbox.ConfigError
        On a bad override.
    """
    if not points:
        raise ValueError("validate needs at least one parameter point")
    comparisons = tuple(compare_point(problem, law, p, settings, equilibrium_settings) for p in points)
    return ValidationReport(law=law, comparisons=comparisons)
