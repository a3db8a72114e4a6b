"""No orphans: the children of a SIGKILLed ``crystalbox run`` exit within 5 s.

A real ``crystalbox run --analyze`` process with two local workers and its analysis
service is SIGKILLed once both workers serve (the desync preset: no target, so the run is
still searching). The service was started first; whether or not it is still starting, its
lifeline is closed by the kill and it stops too.
Its children are found through ``/proc`` by a marker in their environment (inherited from
the run, so that the search finds this test's processes and nothing else, whoever their
parent is after the kill); none may be left 5 s later.
"""

from __future__ import annotations

import os
import signal
import time
import uuid
from pathlib import Path

import pytest

from crystalbox.io.bus import free_tcp_endpoint
from crystalbox.io.processes import start_crystalbox, stop_processes

ROOT = Path(__file__).resolve().parents[2]
MARKER = "CRYSTALBOX_TEST_MARKER"
WORKER_START_TIMEOUT = 60.0
ORPHAN_DEADLINE = 5.0


def marked_processes(marker: str) -> list[int]:
    """Live processes (not zombies) whose environment holds ``MARKER=marker``."""
    wanted = f"{MARKER}={marker}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environment = (entry / "environ").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):  # gone meanwhile, or not ours to read
            continue
        if wanted in environment and state != "Z":
            found.append(int(entry.name))
    return found


@pytest.mark.slow
def test_the_workers_and_analysis_service_of_a_sigkilled_run_exit_within_5_s(tmp_path):
    marker = uuid.uuid4().hex
    out = tmp_path / "run"
    coordinator = start_crystalbox(
        ["run", str(ROOT / "examples" / "desync.toml"), "--population", "8", "--generations", "200", "--workers", "2",
         "--out", str(out), "--listen", free_tcp_endpoint(), "--analyze"],
        log=tmp_path / "run.log", environment={MARKER: marker})
    try:
        deadline = time.monotonic() + WORKER_START_TIMEOUT
        logs = [out / "logs" / f"worker-{i}.log" for i in range(2)]

        def up() -> bool:
            return all(log.is_file() and " serving " in log.read_text(errors="replace") for log in logs)

        while not up():
            assert coordinator.poll() is None, (tmp_path / "run.log").read_text()
            assert time.monotonic() < deadline, "the run's two workers and its analysis service did not come up"
            time.sleep(0.1)
        children = [pid for pid in marked_processes(marker) if pid != coordinator.pid]
        assert len(children) >= 3, f"expected the two workers and the analysis service, found {children}"

        coordinator.send_signal(signal.SIGKILL)
        assert coordinator.wait(timeout=10.0) == -signal.SIGKILL
        deadline = time.monotonic() + ORPHAN_DEADLINE
        while marked_processes(marker):
            assert time.monotonic() < deadline, f"left after {ORPHAN_DEADLINE} s: {marked_processes(marker)}"
            time.sleep(0.05)
        logs_text = "".join(log.read_text(errors="replace") for log in logs)
        assert logs_text.count("the parent process is gone; stopping") == 2
    finally:
        stop_processes([coordinator], 10.0)
        for pid in marked_processes(marker):  # only this test's processes carry the marker
            os.kill(pid, signal.SIGKILL)
