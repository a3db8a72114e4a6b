"""Describing functions on the averaged orbit against Bessel closed forms, adaptive quadrature
(scipy.integrate.quad) and the exact projection of linear laws; validity warnings on the orbit."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import jv

from analysis.describing import (
    closed_form_gain,
    effective_gain_sentence,
    first_harmonic,
    orbit_validity,
    reference_frequency,
)

from .conftest import law

ORBIT = np.array([2.0, 2.0, 0.3])  # R0, R1, ψ1 on the sync preset


def test_sin_of_a_velocity_is_the_bessel_gain_on_the_orbit(sync_problem):
    control = law(sync_problem, "sin(xdot0)")
    omega = float(np.mean(sync_problem.network.omega))
    assert reference_frequency(sync_problem) == omega
    z = omega * ORBIT[0]
    expected = 2 * jv(1, z) / z
    h0, h1 = first_harmonic(sync_problem, control, ORBIT)
    assert h0.velocity_gain == pytest.approx(expected, abs=1e-10)
    assert abs(h0.position_gain) < 1e-12 and h0.converged
    # Power: ⟨sin²(z sin φ)⟩ = (1 − J0(2z))/2, of which (2J1(z))²/2 in the first harmonic.
    assert h0.rms**2 == pytest.approx((1 - jv(0, 2 * z)) / 2, rel=1e-12)
    assert h0.first_harmonic_fraction == pytest.approx(2 * jv(1, z) ** 2 / ((1 - jv(0, 2 * z)) / 2), rel=1e-10)
    assert h0.first_harmonic_fraction + h0.mean_fraction + h0.higher_fraction == pytest.approx(1.0)
    assert h1.first_harmonic_fraction == pytest.approx(h0.first_harmonic_fraction)
    form = closed_form_gain(sync_problem, control, ORBIT)
    assert form is not None and form.function == "sin" and form.sensor == "xdot0"
    assert form.gain == pytest.approx(expected, rel=1e-14)
    sentences = effective_gain_sentence(sync_problem, control, ORBIT)
    assert "2J1(ω̄R0)/(ω̄R0)" in sentences[0] and f"{expected:.6g}" in sentences[0]
    assert len(sentences) == 3  # the closed form, then oscillators 0 and 1
    payload = json.loads(json.dumps(h0.to_json(), allow_nan=False))
    assert payload["velocity_gain"] == pytest.approx(expected, abs=1e-10)


def test_cos_of_a_velocity_has_no_first_harmonic_and_is_flagged_as_second_order(sync_problem):
    control = law(sync_problem, "cos(xdot1)")
    for h in first_harmonic(sync_problem, control, ORBIT):
        assert abs(h.cosine) <= 1e-12 and abs(h.sine) <= 1e-12
        assert h.mean == pytest.approx(jv(0, reference_frequency(sync_problem) * ORBIT[1]), abs=1e-12)
    form = closed_form_gain(sync_problem, control, ORBIT)
    assert form is not None and form.function == "cos" and form.gain == 0
    assert "no first harmonic" in effective_gain_sentence(sync_problem, control, ORBIT)[0]
    (warning,) = orbit_validity(sync_problem, control, ORBIT)
    assert "second order" in warning and "harmonic-balance" in warning


def test_a_linear_law_is_its_own_first_harmonic_and_large_gains_are_flagged(sync_problem):
    k = 0.03
    control = law(sync_problem, "-k*xdot0", k=k)
    h0, h1 = first_harmonic(sync_problem, control, ORBIT)
    assert h0.velocity_gain == pytest.approx(-k, abs=1e-15) and abs(h0.position_gain) < 1e-15
    # Projected on φ1 = τ + ψ: −kẋ0 = kω̄R0 sin(φ1 − ψ) = −k(R0/R1)cos ψ·ẋ1 − kω̄(R0/R1) sin ψ·x1.
    omega, (r0, r1, psi) = reference_frequency(sync_problem), ORBIT
    assert h1.velocity_gain == pytest.approx(-k * r0 / r1 * math.cos(psi), abs=1e-15)
    assert h1.position_gain == pytest.approx(-k * omega * r0 / r1 * math.sin(psi), abs=1e-15)
    assert h0.first_harmonic_fraction == pytest.approx(1.0, abs=1e-14)
    assert closed_form_gain(sync_problem, control, ORBIT) is None
    assert orbit_validity(sync_problem, control, ORBIT) == ()
    strong = orbit_validity(sync_problem, law(sync_problem, "-k*xdot0", k=26.0), ORBIT)  # the paper's −26ẋ0
    assert strong and "oscillator 0" in strong[0] and "g_v = -26" in strong[0]
    assert not any("second order" in w for w in strong)


def test_an_offset_sine_matches_its_closed_form_and_adaptive_quadrature(sync_problem):
    control = law(sync_problem, "sin(2*xdot0+0.3)")
    omega = reference_frequency(sync_problem)
    form = closed_form_gain(sync_problem, control, ORBIT)
    assert form is not None and (form.slope, form.offset, form.scale) == pytest.approx((2.0, 0.3, 1.0))
    h0 = first_harmonic(sync_problem, control, ORBIT)[0]
    assert h0.velocity_gain == pytest.approx(form.gain, abs=1e-10)
    assert h0.mean == pytest.approx(form.mean, abs=1e-12)

    def u(phase):
        return math.sin(2 * (-omega * ORBIT[0] * math.sin(phase)) + 0.3)

    b0 = 2 * quad(lambda p: u(p) * math.sin(p), 0, 2 * math.pi, epsabs=1e-13, limit=200)[0] / (2 * math.pi)
    assert h0.sine == pytest.approx(b0, abs=1e-10)
    assert f"{form.gain:.6g}" in effective_gain_sentence(sync_problem, control, ORBIT)[0]


def test_a_product_law_projects_on_each_phase_as_adaptive_quadrature_does(sync_problem):
    control = law(sync_problem, "sin(xdot0)*cos(xdot1)")
    omega = reference_frequency(sync_problem)
    r0, r1, psi = ORBIT

    def u(tau):
        return math.sin(-omega * r0 * math.sin(tau)) * math.cos(-omega * r1 * math.sin(tau + psi))

    def projection(trig, theta):
        value = quad(lambda t: u(t) * trig(t + theta), 0, 2 * math.pi, epsabs=1e-13, limit=200)[0]
        return value / math.pi

    for h, theta in zip(first_harmonic(sync_problem, control, ORBIT), (0.0, psi)):
        assert h.cosine == pytest.approx(projection(math.cos, theta), abs=1e-10)
        assert h.sine == pytest.approx(projection(math.sin, theta), abs=1e-10)
    assert closed_form_gain(sync_problem, control, ORBIT) is None


def test_bad_orbits_are_refused(sync_problem):
    control = law(sync_problem, "sin(xdot0)")
    with pytest.raises(ValueError, match="finite numbers"):
        first_harmonic(sync_problem, control, np.array([2.0, 2.0]))
    with pytest.raises(ValueError, match="non-negative"):
        orbit_validity(sync_problem, control, np.array([-1.0, 2.0, 0.0]))
    with pytest.raises(ValueError, match="finite numbers"):
        effective_gain_sentence(sync_problem, control, np.array([2.0, math.nan, 0.0]))
    with pytest.raises(ValueError, match="not finite on the orbit"):
        first_harmonic(sync_problem, law(sync_problem, "exp(exp(exp(xdot0)))"), ORBIT)
    quenched = first_harmonic(sync_problem, control, np.array([0.0, 2.0, 0.0]))
    assert math.isnan(quenched[0].velocity_gain) and quenched[0].rms == 0.0
