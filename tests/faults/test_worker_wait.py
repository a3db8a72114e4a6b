"""Every worker gone mid-run (issue 15, item 13, the coordinator's side): the progress says so,
``--worker-wait S`` fails the run cleanly after S seconds, and its log resumes.

Real processes and a real router on loopback: the run hosts the router, a ``crystalbox
worker`` process serves it and is SIGKILLed in the middle of the run.
"""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator import Progress, RunError, RunSettings, load_search_config, read_run_log, run
from crystalbox import cli
from crystalbox.cli.search import ProgressDisplay
from crystalbox.io.bus import free_tcp_endpoint
from crystalbox.io.processes import start_crystalbox, stop_processes
from workers import LocalEvaluator

ROOT = Path(__file__).resolve().parents[2]
CRYSTALBOX = Path(sys.executable).with_name("crystalbox")
OVERRIDES = {"population": 16, "generations": 3, "seed": 5}
WORKER_WAIT = 3.0


@pytest.mark.slow
def test_all_workers_killed_the_run_fails_after_worker_wait_and_its_log_resumes(short_toml, tmp_path, capsys):
    """The only worker is SIGKILLed after generation 1: "no worker connected", a RunError after S s, a resume.

    Before the fix the run waited for ever, and its warning named no endpoint.
    """
    config = load_search_config(short_toml)
    reference = run(config, RunSettings(out_dir=tmp_path / "reference", workers=0, **OVERRIDES),
                    evaluator=LocalEvaluator())
    endpoint = free_tcp_endpoint()
    out = tmp_path / "run"
    shown = io.StringIO()  # not a terminal: the display's plain lines
    display = ProgressDisplay(OVERRIDES["generations"], ["abs_freq_diff", "length"], shown, over_bus=True)
    reports: list[Progress] = []
    worker = start_crystalbox(["worker", "--connect", endpoint, "--worker-id", "only"], log=tmp_path / "worker.log")

    def progress(report: Progress) -> None:
        reports.append(report)
        display(report)
        if report.generation == 2 and worker.poll() is None:  # generations 0 and 1 are in the log: kill mid-run
            worker.kill()
            worker.wait(timeout=10)

    try:
        with pytest.raises(RunError) as caught:
            run(config, RunSettings(out_dir=out, workers=1, no_workers=True, listen=endpoint,
                                    worker_wait=WORKER_WAIT, **OVERRIDES), progress=progress)
    finally:
        stop_processes([worker], 10.0)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("no worker connected for ") and f"(worker_wait {WORKER_WAIT:g} s)" in message
    assert f"crystalbox worker --connect {endpoint}" in message
    assert f"resume with `crystalbox run --resume {out / 'run.mcap'} --out {out}`" in message
    # The progress said so as soon as the worker went, before the run gave up.
    gone = [r for r in reports if r.workers_alive == 0]
    assert gone and gone[0].generation >= 2 and gone[0].done < gone[0].total
    assert "no worker connected" in shown.getvalue().splitlines()[-1]
    log = read_run_log(out / "run.mcap")
    assert log.front is None and [r.generation for r in log.generations][:2] == [0, 1]
    # Resumed in process, the configuration from the log: the uninterrupted run's front.
    assert cli.main(["run", "--resume", str(out / "run.mcap"), "--out", str(out), "--workers", "0"]) == 0
    capsys.readouterr()
    assert (out / "front.json").read_bytes() == reference.front_json.read_bytes()


@pytest.mark.slow
def test_no_worker_ever_fails_the_command_after_worker_wait_naming_the_endpoint(short_toml, tmp_path):
    """``crystalbox run --no-workers --worker-wait 2`` with nobody connecting: exit 2, one line, nothing logged."""
    endpoint = free_tcp_endpoint()
    out = tmp_path / "run"
    result = subprocess.run([str(CRYSTALBOX), "run", str(short_toml), "--no-workers", "--listen", endpoint,
                             "--worker-wait", "2", "--out", str(out), "--population", "8", "--generations", "1"],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("crystalbox: error: no worker connected for ") and "(worker_wait 2 s)" in line
    assert f"crystalbox worker --connect {endpoint}" in line and "nothing of this run was logged" in line
    assert not (out / "run.mcap").exists() and not (out / "run.mcap.partial").exists()
    bad = subprocess.run([str(CRYSTALBOX), "run", str(short_toml), "--worker-wait", "0", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "expected a number of seconds > 0, got '0'" in bad.stderr


def test_worker_wait_is_refused_for_a_run_in_process(tmp_path):
    """``--worker-wait`` with ``--workers 0``: no worker to wait for, refused (before: silently ignored).

    With ``--no-workers`` the run waits for remote workers (whatever ``--workers`` says): allowed.
    """
    from crystalbox.errors import ConfigError

    with pytest.raises(ConfigError, match=r"worker_wait \(--worker-wait\) .* workers=0 \(--workers 0\) evaluates in "
                                          r"this process"):
        RunSettings(out_dir=tmp_path, workers=0, worker_wait=WORKER_WAIT)
    assert RunSettings(out_dir=tmp_path, workers=0, no_workers=True, worker_wait=WORKER_WAIT).worker_wait == WORKER_WAIT
    assert RunSettings(out_dir=tmp_path, workers=2, worker_wait=WORKER_WAIT).worker_wait == WORKER_WAIT
    assert not tmp_path.joinpath(".lock").exists()  # settings alone touch no directory
