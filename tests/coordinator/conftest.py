"""Fixtures for the coordinator tests: the presets shortened to 50 periods / 1000 samples."""

from __future__ import annotations

import dataclasses
import math

import pytest

from coordinator.settings import SearchConfig, search_config
from crystalbox import ProblemConfig


def shorten(config: ProblemConfig | SearchConfig, **gp_changes: object) -> SearchConfig:
    """``config`` for a search, with 50 periods at 1000 samples (about a millisecond per law) and ``[gp]`` changes."""
    config = search_config(config) if isinstance(config, ProblemConfig) else config
    problem = config.problem
    period = 2 * math.pi / problem.network.omega[0]
    simulation = dataclasses.replace(problem.simulation, t_end=50 * period, n_samples=1000)
    return dataclasses.replace(config, problem=dataclasses.replace(problem, simulation=simulation),
                               gp=dataclasses.replace(config.gp, **gp_changes))


@pytest.fixture(scope="session")
def short_sync(sync_config: ProblemConfig) -> SearchConfig:
    """The sync preset, short; no target, so that runs go the full number of generations."""
    return shorten(sync_config, population=24, generations=3, target=None)


@pytest.fixture(scope="session")
def short_desync(desync_config: ProblemConfig) -> SearchConfig:
    return shorten(desync_config, population=24, generations=3, target=None)
