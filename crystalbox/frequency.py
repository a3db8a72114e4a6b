"""Observed frequencies, amplitudes and phase coherence of sampled oscillations.

Two frequency measures:

``paper``
    Zero crossings ``N`` of ``x_j − mean(x_j)`` over the whole sampled window and
    ``Ω_j = π N / (t_last − t_first)``. This is what the paper (and Glyph) did; it
    reproduces the paper's tables, including their artefacts: a quenched oscillator whose
    slowly decaying mean swallows its crossings gets a small Ω.
``robust``
    Discard a transient fraction of the window, locate crossings of ``x_j − mean`` by
    linear interpolation and use ``Ω_j = π (N − 1) / (t_cross,last − t_cross,first)``,
    which has no half-period bias. An oscillator whose amplitude (half of max − min over
    the window) is below a threshold has no frequency (NaN).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import scipy.signal


class FrequencyMeasure(enum.StrEnum):
    """How observed angular frequencies are measured from samples."""

    PAPER = "paper"
    ROBUST = "robust"


@dataclass(frozen=True, slots=True, kw_only=True)
class MeasureSettings:
    """Settings of the frequency and amplitude measures.

    Parameters
    ----------
    kind
        The frequency measure.
    transient_fraction
        Leading fraction of the samples the ``robust`` measure discards.
    amplitude_threshold
        ``robust``: below this amplitude an oscillator has no frequency.
    amplitude_window_fraction
        Amplitudes are measured over this trailing fraction of the samples.
    quench_fraction
        An oscillator whose amplitude is below this fraction of its uncontrolled
        amplitude is flagged as quenched.
    """

    kind: FrequencyMeasure = FrequencyMeasure.PAPER
    transient_fraction: float = 0.1
    amplitude_threshold: float = 1e-6
    amplitude_window_fraction: float = 0.1
    quench_fraction: float = 0.05


def _positive(y: np.ndarray) -> np.ndarray:
    return y > 0.0


def crossing_count(y: np.ndarray) -> int:
    """Number of sign changes in a sampled signal (zero counts as non-positive)."""
    positive = _positive(y)
    return int(np.count_nonzero(positive[1:] != positive[:-1]))


def crossing_times(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Times at which ``y`` changes sign, by linear interpolation between samples."""
    positive = _positive(y)
    i = np.flatnonzero(positive[1:] != positive[:-1])
    y0, y1 = y[i], y[i + 1]
    return t[i] - y0 * (t[i + 1] - t[i]) / (y1 - y0)


def observed_frequencies(t: np.ndarray, x: np.ndarray, settings: MeasureSettings) -> np.ndarray:
    """Observed angular frequency of each oscillator.

    Parameters
    ----------
    t
        Sample times, shape ``(n,)``, increasing.
    x
        Positions, shape ``(n, N)``.
    settings
        Which measure, and its parameters.

    Returns
    -------
    numpy.ndarray
        Shape ``(N,)``; NaN where the ``robust`` measure finds no frequency.
    """
    if settings.kind is FrequencyMeasure.PAPER:
        span = t[-1] - t[0]
        centred = x - x.mean(axis=0)
        return np.array([np.pi * crossing_count(centred[:, j]) / span for j in range(x.shape[1])])
    start = transient_start(len(t), settings.transient_fraction)
    tw, xw = t[start:], x[start:]
    omega = np.full(x.shape[1], np.nan)
    for j in range(x.shape[1]):
        column = xw[:, j]
        if 0.5 * (column.max() - column.min()) < settings.amplitude_threshold:
            continue
        times = crossing_times(tw, column - column.mean())
        if len(times) >= 3:
            omega[j] = np.pi * (len(times) - 1) / (times[-1] - times[0])
    return omega


def transient_start(n_samples: int, transient_fraction: float) -> int:
    """Index of the first sample the ``robust`` measure keeps."""
    return int(transient_fraction * n_samples)


def amplitude_window_start(n_samples: int, window_fraction: float) -> int:
    """Index of the first sample of the trailing amplitude window."""
    return min(n_samples - 1, int((1.0 - window_fraction) * n_samples))


def amplitudes(x: np.ndarray, window_fraction: float = 0.1) -> np.ndarray:
    """Half of max − min of each column over the trailing ``window_fraction`` of samples."""
    start = amplitude_window_start(len(x), window_fraction)
    tail = x[start:]
    return 0.5 * (tail.max(axis=0) - tail.min(axis=0))


def kuramoto_order_parameter(x: np.ndarray) -> np.ndarray:
    """Kuramoto order parameter ``r(t) = |mean_j exp(i φ_j(t))|``.

    The phases ``φ_j`` are those of the analytic signal of ``x_j − mean(x_j)``
    (``scipy.signal.hilbert``), as in the paper. Values near the ends of the window carry
    the usual edge effects of the discrete Hilbert transform.

    Parameters
    ----------
    x
        Positions, shape ``(n, N)``.

    Returns
    -------
    numpy.ndarray
        Shape ``(n,)``, values in [0, 1].
    """
    analytic = scipy.signal.hilbert(x - x.mean(axis=0), axis=0)
    # exp(i φ) is z/|z|: the same unit phasor without computing φ (17× faster for a
    # population); at z = 0, where angle() gives φ = 0, the phasor is 1 as exp(i·0).
    magnitude = np.abs(analytic)
    phasors = np.divide(analytic, magnitude, out=np.ones_like(analytic), where=magnitude > 0)
    return np.abs(phasors.mean(axis=1))
