"""The model's vector field against the equations written out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from crystalbox import OscillatorNetwork, vector_field, vector_field_coefficients
from crystalbox.model import sensor_index


def test_two_oscillator_vector_field_is_the_papers_equation(sync_config, rng):
    net = sync_config.problem.network
    coefficients = vector_field_coefficients(net)
    w0, w1 = net.omega
    alpha, beta, c = 0.1, 1.0, 0.022
    for _ in range(20):
        x0, x1, v0, v1 = rng.normal(size=4)
        u = rng.normal()
        expected = [
            v0,
            v1,
            -w0**2 * x0 + alpha * v0 * (1 - beta * x0**2) + c * (v1 - v0) + u,
            -w1**2 * x1 + alpha * v1 * (1 - beta * x1**2) + c * (v0 - v1) + u,
        ]
        state = np.array([x0, x1, v0, v1])
        np.testing.assert_allclose(vector_field(state, u, coefficients), expected, rtol=1e-13, atol=1e-13)


def test_general_network_terms(rng):
    n = 3
    kappa = rng.normal(size=(n, n))
    epsilon = rng.normal(size=(n, n))
    net = OscillatorNetwork(
        omega=(1.0, 2.0, 3.0), alpha=(0.1, 0.2, 0.3), beta=(1.0, 2.0, 0.5), c1=0.3, c2=0.7,
        kappa=tuple(map(tuple, kappa)), epsilon=tuple(map(tuple, epsilon)), actuator=(1.0, 0.0, -2.0),
        x_initial=(0.0,) * 3, xdot_initial=(0.0,) * 3,
    )
    state = rng.normal(size=2 * n)
    x, v = state[:n], state[n:]
    u = 0.37
    expected_acc = [
        -net.omega[i] ** 2 * x[i]
        + net.alpha[i] * v[i] * (1 - net.beta[i] * x[i] ** 2)
        + 0.3 * sum(kappa[i, j] * x[j] for j in range(n))
        + 0.7 * sum(epsilon[i, j] * v[j] for j in range(n))
        + net.actuator[i] * u
        for i in range(n)
    ]
    result = vector_field(state, u, vector_field_coefficients(net))
    np.testing.assert_allclose(result, np.concatenate((v, expected_acc)), rtol=1e-12)
    assert not np.shares_memory(result, state)


def test_sensor_names_map_to_state_components():
    assert [sensor_index(s, 3) for s in ("x0", "x2", "xdot0", "xdot2")] == [0, 2, 3, 5]
    for bad in ("xdot3", "y0", "x01", "xdot"):
        with pytest.raises(ValueError):
            sensor_index(bad, 3)
