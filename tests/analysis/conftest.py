"""Fixtures of the analysis tests: the paper's presets and a single oscillator."""

from __future__ import annotations

import pytest

from crystalbox import OscillatorNetwork, Primitives, Problem, SimulationSettings, parse_infix


@pytest.fixture(scope="session")
def sync_problem(sync_config) -> Problem:
    return sync_config.problem


@pytest.fixture(scope="session")
def desync_problem(desync_config) -> Problem:
    return desync_config.problem


def single_oscillator(*, omega: float = 1.3, alpha: float = 0.1, beta: float = 1.0) -> Problem:
    """One van der Pol oscillator with an actuator, no coupling, sensor ẋ0."""
    network = OscillatorNetwork(
        omega=(omega,), alpha=(alpha,), beta=(beta,), c1=0.0, c2=0.0, kappa=((0.0,),), epsilon=((0.0,),),
        actuator=(1.0,), x_initial=(1.0,), xdot_initial=(0.0,),
    )
    return Problem(
        name="single", network=network, primitives=Primitives(sensors=("xdot0",)),
        simulation=SimulationSettings(t_end=100.0, n_samples=1000),
    )


def law(problem: Problem, formula: str, **constants: float):
    return parse_infix(formula, problem.primitives, constants or None)
