"""A second standard MCAP reader: the TypeScript one (@mcap/core, indexed) reads a real run's log.

``mcap_ts/`` pins @mcap/core (with fzstd for zstd chunks and @msgpack/msgpack for the
trajectories) in a committed package-lock.json. The packages are installed with
``npm ci`` into a directory under the system temp dir keyed by the lockfile's hash, so
the install happens once per machine; without node or npm (or the registry) the test
skips and says why.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from coordinator import RunSettings, run
from coordinator.runlog import SCHEMAS
from crystalbox.io.runlog import read_log
from workers import LocalEvaluator
from workers.fast import fast_trajectory

HERE = Path(__file__).resolve().parent / "mcap_ts"
FILES = ("package.json", "package-lock.json", "read.mjs")
INSTALL_TIMEOUT = 300


def _installed() -> Path:
    """The reader's directory with its node_modules, installed on first use."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"the TypeScript MCAP reader needs node and npm on PATH (node: {node}, npm: {npm})")
    key = hashlib.sha256(b"".join((HERE / name).read_bytes() for name in FILES[:2])).hexdigest()[:16]
    target = Path(tempfile.gettempdir()) / f"crystalbox-mcap-ts-{key}"
    if not (target / "node_modules" / "@mcap" / "core").is_dir():
        staging = Path(tempfile.mkdtemp(prefix="crystalbox-mcap-ts-"))
        for name in FILES:
            shutil.copy(HERE / name, staging / name)
        done = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--ignore-scripts"], cwd=staging,
                              capture_output=True, text=True, timeout=INSTALL_TIMEOUT)
        if done.returncode != 0:
            shutil.rmtree(staging, ignore_errors=True)
            pytest.skip(f"`npm ci` of mcap_ts failed (registry unreachable?): {done.stderr.strip()[-300:]}")
        try:
            staging.rename(target)  # atomic: a concurrent install that won leaves its copy in place
        except OSError:
            shutil.rmtree(staging, ignore_errors=True)
    shutil.copy(HERE / "read.mjs", target / "read.mjs")  # the script may change without the lockfile
    return target


def test_the_typescript_reader_sees_what_the_python_reader_sees(short_sync, tmp_path):
    reader = _installed()
    config = dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, population=10, generations=2))
    result = run(config, RunSettings(out_dir=tmp_path, workers=0, trajectory_points=150, preview_points=30),
                 evaluator=LocalEvaluator(), trajectory=fast_trajectory)
    done = subprocess.run(["node", str(reader / "read.mjs"), str(result.run_log)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)

    python = read_log(result.run_log).counts()
    assert {topic: channel["count"] for topic, channel in seen["channels"].items()} == \
        {topic: python.get(topic, 0) for topic in SCHEMAS}
    assert python["/evaluation"] == sum(g.asked for g in result.generations)
    assert python["/generation"] == len(result.generations) and python["/trajectory"] == len(result.front)
    assert (seen["profile"], seen["library"], seen["compression"]) == \
        ("crystalbox", "crystalbox run log 2", ["zstd"])
    assert {topic: (c["messageEncoding"], c["schemaEncoding"], c["schemaName"])
            for topic, c in seen["channels"].items()} == \
        {topic: ("msgpack" if topic == "/trajectory" else "json", "jsonschema", schema["title"])
         for topic, schema in SCHEMAS.items()}
    assert seen["firstJsonKeys"]["/run"] == sorted(read_log(result.run_log).records("/run")[0])
    size = config.problem.network.size
    assert seen["msgpackShapes"]["/trajectory"] == [{"points": 150, "t": 150, "x": [150] * size, "r": 150}] * len(
        result.front)
    assert seen["metadata"] == ["crystalbox.run"]
