"""The model's vector field against the equations written out by hand."""

from __future__ import annotations

import math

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


def _pair(**changes):
    fields = dict(omega=(1.0, 1.1), alpha=(0.1, 0.1), beta=(1.0, 1.0), c1=0.0, c2=0.02,
                  kappa=((0.0, 0.0), (0.0, 0.0)), epsilon=((-1.0, 1.0), (1.0, -1.0)), actuator=(1.0, 1.0),
                  x_initial=(1.0, 0.5), xdot_initial=(0.0, 0.0))
    fields.update(changes)
    return OscillatorNetwork(**fields)


@pytest.mark.parametrize("changes, message", [
    ({"alpha": (0.1,)}, "OscillatorNetwork.alpha has 1 entries, but the network has N = 2"),
    ({"beta": (1.0, 1.0, 1.0)}, "OscillatorNetwork.beta has 3 entries"),
    ({"actuator": ()}, "OscillatorNetwork.actuator has 0 entries"),
    ({"x_initial": ()}, "OscillatorNetwork.x_initial has 0 entries"),
    ({"xdot_initial": (0.0,)}, "OscillatorNetwork.xdot_initial has 1 entries"),
    ({"kappa": ((0.0,),)}, r"OscillatorNetwork.kappa must be N × N = 2 × 2, got 1 rows"),
    ({"epsilon": ((0.0, 0.0), (0.0,))}, r"OscillatorNetwork.epsilon must be N × N = 2 × 2"),
    ({"omega": (), "alpha": (), "beta": (), "kappa": (), "epsilon": (), "actuator": (), "x_initial": (),
      "xdot_initial": ()}, "one entry per oscillator, got none"),
    ({"omega": (math.nan, 1.0)}, "OscillatorNetwork.omega must be finite"),
    ({"c2": math.inf}, "OscillatorNetwork.c2 must be finite"),
    ({"kappa": ((0.0, math.inf), (0.0, 0.0))}, "OscillatorNetwork.kappa must be finite"),
    ({"clusters": (1, 2)}, "clusters must be positive sizes summing to N = 2"),
])
def test_a_network_whose_lengths_or_numbers_are_wrong_is_refused_naming_the_field(changes, message):
    """Every array built from a network (the vector field, the kernel's) relies on these lengths."""
    _pair()
    with pytest.raises(ValueError, match=message):
        _pair(**changes)


def test_a_sensor_name_is_the_whole_text_not_a_prefix_of_it():
    from crystalbox.model import is_sensor_name

    assert is_sensor_name("xdot0") and is_sensor_name("x12") and is_sensor_name("X_c1") and is_sensor_name("Xdot")
    # A trailing newline (what `$` lets through) or an escape would reach a terminal in the law's text.
    for name in ("xdot0\n", "xdot0\x1b[2J", "xdot01", "Xdot_c1\n", " x0"):
        assert not is_sensor_name(name), name
