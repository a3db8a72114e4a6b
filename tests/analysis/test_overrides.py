"""Model parameters overridden by name."""

from __future__ import annotations

import pytest

from analysis import apply_overrides
from crystalbox import ConfigError


def test_names_map_onto_the_network(sync_problem):
    problem = apply_overrides(sync_problem, {"c": 0.05, "omega1": 1.41, "alpha": 0.2, "beta1": 2.0, "c1": 0.01})
    net = problem.network
    assert net.c2 == 0.05 and net.c1 == 0.01
    assert net.omega == (sync_problem.network.omega[0], 1.41)
    assert net.alpha == (0.2, 0.2) and net.beta == (1.0, 2.0)
    assert net.epsilon == sync_problem.network.epsilon and problem.primitives == sync_problem.primitives
    assert sync_problem.network.c2 == 0.022  # the original is untouched


def test_per_oscillator_names_win_over_global_ones(sync_problem):
    problem = apply_overrides(sync_problem, {"alpha1": 0.3, "alpha": 0.1})
    assert problem.network.alpha == (0.1, 0.3)


def test_empty_overrides_return_the_problem(sync_problem):
    assert apply_overrides(sync_problem, {}) is sync_problem


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"gamma": 1.0}, "unknown model parameter 'gamma'"),
        ({"omega2": 1.0}, "omega2: the network has 2 oscillators"),
        ({"beta": 0.0}, "beta0 must be > 0"),
        ({"c": float("nan")}, "c must be a finite number"),
    ],
)
def test_bad_overrides_are_config_errors(sync_problem, overrides, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(sync_problem, overrides)
