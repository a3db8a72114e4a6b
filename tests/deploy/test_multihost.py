"""``deploy/multihost-test.sh``: a GP run across network namespaces, a link cut mid-run, TLS + auth.

The script needs root (``ip netns add``); where namespaces are not permitted it exits
77 and the test is skipped with the script's own reason. It checks the fronts itself
(byte-identical to an in-process run of the seed, ``cmp``) and prints ``PASS`` lines.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "multihost-test.sh"
SKIPPED = 77
TIMEOUT = 300.0  # ~35 s here; generous for two loaded cores

pytestmark = pytest.mark.slow


def test_multihost_run_survives_a_cut_link_and_refuses_strangers(tmp_path: Path) -> None:
    process = subprocess.Popen(["bash", str(SCRIPT), str(tmp_path / "work")], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = process.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        process.terminate()  # SIGTERM: the script's trap stops its processes and deletes its namespaces
        output, _ = process.communicate(timeout=30)
        pytest.fail(f"{SCRIPT.name} did not finish in {TIMEOUT:.0f} s:\n{output}")
    if process.returncode == SKIPPED:
        pytest.skip(output.strip().splitlines()[-1])
    assert process.returncode == 0, output
    assert "PASS open bus" in output and "PASS secure bus" in output, output
