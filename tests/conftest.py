"""Shared fixtures: the paper's presets and a seeded random generator."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from crystalbox import ProblemConfig, load_config

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="session")
def sync_config() -> ProblemConfig:
    return load_config(EXAMPLES / "sync.toml")


@pytest.fixture(scope="session")
def desync_config() -> ProblemConfig:
    return load_config(EXAMPLES / "desync.toml")


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A generator seeded from CRYSTALBOX_TEST_SEED (default 20261212), printed on failure."""
    seed = int(os.environ.get("CRYSTALBOX_TEST_SEED", "20261212"))
    request.node.user_properties.append(("seed", seed))
    return np.random.default_rng(seed)
