"""Frequency measures and the order parameter on signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crystalbox import FrequencyMeasure, MeasureSettings, kuramoto_order_parameter, observed_frequencies
from crystalbox.frequency import amplitudes, crossing_times

PAPER = MeasureSettings(kind=FrequencyMeasure.PAPER)
ROBUST = MeasureSettings(kind=FrequencyMeasure.ROBUST)


def test_both_measures_recover_the_frequency_of_sinusoids():
    t = np.linspace(0.0, 2000.0, 40001)
    omegas = np.array([1.3, 1.41, 0.07])
    x = 2.0 * np.cos(omegas * t[:, None] + np.array([0.3, 1.0, 2.0]))
    # the paper's count is exact to within one crossing: |error| <= π / T
    assert np.all(np.abs(observed_frequencies(t, x, PAPER) - omegas) <= math.pi / 2000.0)
    # a few 1e-5 of bias remain where the window mean of a slow signal is not quite zero
    np.testing.assert_allclose(observed_frequencies(t, x, ROBUST), omegas, rtol=1e-4)


def test_crossing_times_are_interpolated_linearly():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([-1.0, 3.0, 1.0, -1.0])
    np.testing.assert_allclose(crossing_times(t, y), [0.25, 2.5])


def test_robust_measure_has_no_frequency_for_a_flat_signal():
    t = np.linspace(0.0, 100.0, 1001)
    x = np.column_stack([np.cos(t), 1e-9 * np.cos(t), np.zeros_like(t)])
    omega = observed_frequencies(t, x, ROBUST)
    assert omega[0] == pytest.approx(1.0, rel=1e-4)
    assert np.isnan(omega[1]) and np.isnan(omega[2])


def test_amplitudes_use_the_trailing_window():
    t = np.linspace(0.0, 100.0, 10001)
    x = np.column_stack([np.where(t < 80, 5.0, 1.0) * np.sin(3 * t)])
    assert amplitudes(x, 0.1)[0] == pytest.approx(1.0, rel=1e-3)


def test_kuramoto_order_parameter_limits():
    t = np.linspace(0.0, 2000.0, 80001)
    locked = np.column_stack([np.cos(t), 3.0 * np.cos(t + 0.2)])
    r = kuramoto_order_parameter(locked)
    inner = slice(2000, -2000)  # the discrete Hilbert transform has edge effects
    np.testing.assert_allclose(r[inner], math.cos(0.1), atol=1e-3)  # |e^{i0} + e^{i0.2}| / 2
    drifting = np.column_stack([np.cos(t), np.cos(1.1 * t)])
    r = kuramoto_order_parameter(drifting)[inner]
    # r = |cos(Δφ / 2)| sweeps the whole range as the phase difference drifts
    assert r.min() < 0.01 and r.max() > 0.99
    assert np.mean(r) == pytest.approx(2 / math.pi, abs=0.01)
