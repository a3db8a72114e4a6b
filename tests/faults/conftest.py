"""Fixtures of the fault suite: the sync preset as a short configuration file."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def short_toml(tmp_path_factory) -> Path:
    """The sync preset over 50 periods at 1000 samples, without its target (runs go the full length)."""
    text = (ROOT / "examples" / "sync.toml").read_text()
    t_end = 50 * 2 * math.pi / math.log(4)
    text = (text.replace("t_end = 9064.720283654387", f"t_end = {t_end!r}")
            .replace("n_samples = 40000", "n_samples = 1000")
            .replace("target = 0.0 ", "# no target "))
    assert "target =" not in text
    path = tmp_path_factory.mktemp("config") / "short.toml"
    path.write_text(text)
    return path
