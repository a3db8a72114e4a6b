"""The analysis service: a finished run's log analysed offline (``crystalbox analyze RUN.mcap``)
and online (a real router and a real service process receiving the front from ``replay --publish``),
and which published fronts it takes (receipts only for those; ``--once``, ``--run-id``)."""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import matplotlib.image
import pytest

from analysis.service import FrontIntake, FrontRefused, ServiceSettings, serve_fronts
from coordinator import RunSettings, load_search_config, read_run_log, run
from coordinator.publication import publish_front
from coordinator.replay import front_publication
from crystalbox import parse_infix
from crystalbox.expression import TreeLimits
from crystalbox.io.bus import Bus, free_tcp_endpoint
from crystalbox.io.protocol import FrontPublication, FrontSource
from crystalbox.cli import main
from crystalbox.io.runlog import LogKind, read_log
from workers.fast import fast_trajectory
from workers import LocalEvaluator

ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT = 60.0
ANALYSIS_TIMEOUT = 240.0


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    config = load_search_config(ROOT / "examples" / "desync.toml")
    run(config, RunSettings(out_dir=out, workers=0, population=12, generations=1, seed=7),
        evaluator=LocalEvaluator(), trajectory=fast_trajectory)
    return out


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "run"
    shutil.copytree(run_dir, target)
    return target


def _analysis_records(path: Path) -> list:
    contents = read_log(path, LogKind.ANALYSIS)
    assert not contents.truncated
    return contents.records("/analysis")


def test_offline_analysis_of_a_run_log(finished_run, tmp_path, capsys):
    run_dir = _copy(finished_run, tmp_path)
    front = read_run_log(run_dir / "run.mcap").front
    assert main(["analyze", str(run_dir / "run.mcap"), "--quick", "--laws", "1"]) == 0
    report = run_dir / "analysis" / "report.md"
    text = report.read_text(encoding="utf-8")
    assert f"`{front[0].infix}`" in text
    records = _analysis_records(run_dir / "analysis.mcap")
    assert [r["law"]["infix"] for r in records] == [front[0].infix]
    assert records[0]["status"] == "ok" and records[0]["source"] == "replay"
    for figure in (run_dir / "analysis").glob("*.png"):
        assert matplotlib.image.imread(figure).ndim == 3


def test_analyze_rejects_a_file_that_is_not_a_run_log(tmp_path, capsys):
    bogus = tmp_path / "run.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    assert main(["analyze", str(bogus)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("crystalbox: error:") and "\n" not in error


def _wait_for(stream, needle: str, timeout: float, lines: list[str]) -> bool:
    """Read lines from ``stream`` on a thread until one contains ``needle`` or ``timeout`` passes."""
    found = threading.Event()

    def reader() -> None:
        try:
            for raw in stream:
                line = raw.decode(errors="replace")
                lines.append(line)
                if needle in line:
                    found.set()
        except (OSError, ValueError):  # the test closed the pipe after the process ended
            pass

    threading.Thread(target=reader, daemon=True).start()
    return found.wait(timeout)


@pytest.mark.slow
def test_online_service_analyses_a_republished_front(finished_run, tmp_path):
    run_dir = _copy(finished_run, tmp_path)
    endpoint = free_tcp_endpoint()
    command = [sys.executable, "-m", "crystalbox.cli"]
    router = subprocess.Popen([*command, "router", "--listen", endpoint], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    service = subprocess.Popen([*command, "-v", "analysis-service", "--connect", endpoint, "--once", "--quick",
                                "--laws", "1", "--out", str(tmp_path / "elsewhere")],
                               cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    lines: list[str] = []
    try:
        assert _wait_for(service.stderr, "waiting for fronts", READY_TIMEOUT, lines), "".join(lines)
        assert main(["replay", str(run_dir / "run.mcap"), "--publish", "--connect", endpoint]) == 0
        assert service.wait(ANALYSIS_TIMEOUT) == 0, "".join(lines)
    finally:
        for process in (service, router):
            if process.poll() is None:
                process.kill()
            process.wait()
        service.stderr.close()
    # The service writes only under its --out (with --once: into DIR itself), never beside
    # the run log the publication names: that is a label.
    run_id = read_run_log(run_dir / "run.mcap").run_id
    out = tmp_path / "elsewhere"
    assert (out / "analysis" / "report.md").is_file()
    assert str((run_dir / "run.mcap").resolve()) in (out / "analysis" / "report.md").read_text(encoding="utf-8")
    assert not (run_dir / "analysis").exists() and not (run_dir / "analysis.mcap").exists()
    (record,) = _analysis_records(out / "analysis.mcap")
    assert record["source"] == "replay" and record["run_id"] == run_id


def test_single_law_analysis_of_a_large_network_says_what_to_use(capsys):
    preset = str(ROOT / "examples" / "network-global-100.toml")
    assert main(["analyze", "--law", "k*Xdot", "--problem", preset]) == 2
    error = capsys.readouterr().err.strip()
    assert "\n" not in error and "--report" in error and "100 oscillators" in error


def test_serve_fronts_takes_a_published_front_and_answers_with_a_receipt(finished_run):
    """analysis.service.serve_fronts on a real router: the publisher gets this receiver's receipt."""
    publication = front_publication(read_run_log(finished_run / "run.mcap"))
    inbox: queue.Queue = queue.Queue()
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint) as router, Bus.client(endpoint) as service_bus, Bus.client(endpoint) as publisher:
        declaration = serve_fronts(service_bus, inbox.put, receiver="analysis-test", namespace="h5")
        try:
            receipts: tuple = ()
            deadline = time.monotonic() + READY_TIMEOUT
            while not receipts and time.monotonic() < deadline:  # until the queryable is routed
                receipts = publish_front(publisher, publication, namespace="h5", timeout=1.0)
                if not receipts:
                    threading.Event().wait(0.05)
            received = inbox.get(timeout=READY_TIMEOUT)
        finally:
            declaration.close()
        assert router is not None
    assert [(r.receiver, r.run_id, r.laws) for r in receipts[:1]] == [
        ("analysis-test", publication.run_id, len(publication.laws))]
    assert received.run_id == publication.run_id and received.problem_hash == publication.problem_hash


# ------------------------------------------------------------- which fronts are taken (item 11)


def _front(problem, run_id: str, formulas=("-k*xdot0",)) -> FrontPublication:
    return FrontPublication.of(run_id=run_id, problem=problem, generation=0, source=FrontSource.RUN,
                               laws=[(parse_infix(f, problem.primitives, {"k": 0.05}), (0.0, 2.0), ())
                                     for f in formulas])


def test_the_intake_takes_one_front_with_once_and_only_the_named_run_with_run_id(short_problem):
    """FrontIntake decides the receipts: refused fronts raise FrontRefused (no receipt is sent)."""
    settings = ServiceSettings(tree_limits=TreeLimits(max_nodes=8, max_height=4))
    once = FrontIntake(settings, once=True)
    assert once.offer(_front(short_problem, "a" * 32, ("-k*xdot0", "sin(xdot0 + xdot1)*exp(xdot1)*k"))) == 1
    with pytest.raises(FrontRefused, match="has taken its front already"):
        once.offer(_front(short_problem, "b" * 32))
    assert once.next(timeout=0.0).run_id == "a" * 32 and once.next(timeout=0.0) is None
    named = FrontIntake(settings, run_id="c" * 32)
    with pytest.raises(FrontRefused, match=f"only the front of run {'c' * 32}"):
        named.offer(_front(short_problem, "a" * 32))
    with pytest.raises(FrontRefused, match="no law within this service's limits"):
        named.offer(_front(short_problem, "c" * 32, ("sin(xdot0 + xdot1)*exp(xdot1)*k",)))
    assert named.offer(_front(short_problem, "c" * 32)) == 1
    full = FrontIntake(settings, capacity=2)
    full.offer(_front(short_problem, "d" * 32))
    full.offer(_front(short_problem, "e" * 32))
    with pytest.raises(FrontRefused, match="2 fronts are waiting"):
        full.offer(_front(short_problem, "f" * 32))


@pytest.mark.slow
def test_a_service_once_for_a_run_refuses_a_stray_front_and_analyses_its_own(short_problem, tmp_path, log_event,
                                                                              monkeypatch):
    """What ``run --analyze`` starts (``--once --run-id ID --out RUN_DIR``, the receipt nonce in its
    environment), on a real router: a stray front published first gets no receipt and the run's front is
    analysed into RUN_DIR, its receipt carrying the nonce; a second front is refused."""
    from crystalbox.cli.analysis import RECEIPT_NONCE_ENV

    nonce = uuid.uuid4().hex
    monkeypatch.setenv(RECEIPT_NONCE_ENV, nonce)
    endpoint = free_tcp_endpoint()
    mine, stray = uuid.uuid4().hex, uuid.uuid4().hex
    out = tmp_path / "run"
    status: list[int] = []
    with Bus.router(endpoint), Bus.client(endpoint) as publisher:
        service = threading.Thread(target=lambda: status.append(main(
            ["analysis-service", "--connect", endpoint, "--once", "--run-id", mine, "--out", str(out), "--quick"])))
        with log_event("analysis.service", f"refused the front of run {stray}") as refusal:
            service.start()
            deadline = time.monotonic() + READY_TIMEOUT
            while not refusal.event.is_set():  # until the service's key is routed and the stray front refused
                assert publish_front(publisher, _front(short_problem, stray), timeout=1.0) == ()
                assert time.monotonic() < deadline and service.is_alive()
        assert "only the front of run" in refusal.messages[0]
        with log_event("analysis.service", f"refused the front of run {mine}") as second:
            (receipt,) = publish_front(publisher, _front(short_problem, mine), timeout=5.0)
            assert receipt.run_id == mine and receipt.laws == 1 and receipt.receiver.endswith(f"-{nonce}")
            assert RECEIPT_NONCE_ENV not in os.environ  # taken by the service, not passed on to its children
            assert publish_front(publisher, _front(short_problem, mine), timeout=5.0) == ()
            assert second.event.wait(READY_TIMEOUT) and "has taken its front already" in second.messages[0]
        service.join(ANALYSIS_TIMEOUT)
    assert status == [0]
    assert (out / "analysis" / "report.md").is_file()
    (record,) = _analysis_records(out / "analysis.mcap")
    assert record["run_id"] == mine and record["status"] == "ok" and record["law"]["infix"] == "-k*xdot0"
