"""The final front on the bus: FrontPublication's codec, replay --publish and a run's publication,
received by a real receiver process on loopback."""

from __future__ import annotations

import dataclasses
import json
import queue
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from coordinator import Progress, RunSettings, front_publication, publish_front, publish_replay, read_run_log, run
from coordinator.settings import load_search_config
from crystalbox import ProtocolError, law_to_wire, parse_infix
from crystalbox.io.bus import Bus, BusConnectError, free_tcp_endpoint
from crystalbox.io.keys import front_key
from crystalbox.io.protocol import FrontPublication, FrontReceipt, FrontSource, decode_message
from workers import LocalEvaluator
from workers.fast import fast_trajectory

ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT = 30.0
WORKER_START_TIMEOUT = 60.0

# A stand-in for the analysis service's intake, as that service will do it: serve the
# front key, hand each publication to the main thread, print what it decoded.
_RECEIVER = """
import json, queue, sys
from crystalbox.io.bus import Bus
from analysis.service import serve_fronts
from crystalbox.expression import to_infix

connect, name = sys.argv[1], sys.argv[2]
inbox = queue.Queue()
with Bus.client(connect) as bus:
    declaration = serve_fronts(bus, inbox.put, receiver=name)
    print("ready", flush=True)
    while True:  # like the service: serve until stopped (the fixture kills it)
        publication = inbox.get(timeout=300)
        laws = publication.control_laws()
        print(json.dumps({"run_id": publication.run_id, "source": publication.source.value,
                          "generation": publication.generation, "run_log": publication.run_log,
                          "problem_hash": publication.problem_hash,
                          "laws": [[to_infix(law), list(item.costs), list(item.flags)]
                                   for law, item in zip(laws, publication.laws)]}), flush=True)
"""


class Receiver:
    """A receiver process; its stdout lines arrive in a queue (no sleeps: waits have deadlines)."""

    def __init__(self, connect: str, name: str, log_path: Path) -> None:
        self._log = open(log_path, "wb")
        self.process = subprocess.Popen([sys.executable, "-c", _RECEIVER, connect, name], cwd=ROOT,
                                        stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL,
                                        text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.log_path = log_path
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.put(line.strip())

    def line(self, timeout: float) -> str:
        try:
            return self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no line from the receiver in {timeout} s: {self.log_path.read_text()}") from None

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=10)
        self._reader.join(timeout=10)  # the pipe is at its end once the process is gone
        self.process.stdout.close()
        self._log.close()


@pytest.fixture
def receiver(tmp_path) -> Iterator:
    started: list[Receiver] = []

    def start(connect: str, name: str = "analysis-test") -> Receiver:
        started.append(Receiver(connect, name, tmp_path / f"{name}.log"))
        return started[-1]

    yield start
    for process in started:
        process.close()


@pytest.fixture(scope="module")
def tiny_config():
    config = load_search_config(ROOT / "examples" / "sync.toml")
    problem = config.problem
    simulation = dataclasses.replace(problem.simulation, t_end=20 * 6.283185307179586 / problem.network.omega[0],
                                     n_samples=500)
    return dataclasses.replace(config, problem=dataclasses.replace(problem, simulation=simulation),
                               gp=dataclasses.replace(config.gp, population=8, generations=1, target=None))


@pytest.fixture(scope="module")
def finished_log(tiny_config, tmp_path_factory):
    result = run(tiny_config, RunSettings(out_dir=tmp_path_factory.mktemp("run"), workers=0), evaluator=LocalEvaluator())
    return read_run_log(result.run_log)


def _laws(log) -> list[list]:
    return [[member.infix, list(member.costs), list(member.flags)] for member in log.front]


def test_a_publication_round_trips_and_rejects_what_breaks_the_problem(finished_log):
    publication = front_publication(finished_log)
    assert publication.source is FrontSource.REPLAY and publication.run_id == finished_log.run_id
    assert publication.generation == finished_log.generations[-1].generation
    again = decode_message(publication.to_bytes())
    assert again == publication
    assert [item.infix for item in again.laws] == [member.infix for member in finished_log.front]
    assert [law_to_wire(law) for law in again.control_laws()] == [m.tree for m in finished_log.front]

    foreign = parse_infix("x0", dataclasses.replace(publication.problem.primitives, sensors=("x0",)))
    bad_law = dataclasses.replace(publication, laws=(dataclasses.replace(publication.laws[0],
                                                                         tree=law_to_wire(foreign)),))
    with pytest.raises(ProtocolError, match="front law 0"):
        FrontPublication.from_bytes(bad_law.to_bytes())
    with pytest.raises(ProtocolError, match="hashes to"):
        FrontPublication.from_bytes(dataclasses.replace(publication, problem_hash="0" * 64).to_bytes())
    receipt = FrontReceipt(run_id="r", receiver="analysis-1", laws=3)
    assert FrontReceipt.from_bytes(receipt.to_bytes()) == receipt
    assert front_key() == "crystalbox/front" and front_key("lab/a") == "lab/a/crystalbox/front"


def test_publishing_with_nobody_listening_returns_no_receipt(finished_log):
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint), Bus.client(endpoint) as bus:
        assert publish_front(bus, front_publication(finished_log), timeout=5.0) == ()


def test_replay_publish_reaches_a_receiver_process(finished_log, receiver):
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint):
        process = receiver(endpoint)
        assert process.line(READY_TIMEOUT) == "ready"
        receipts = publish_replay(finished_log, endpoint)
        received = json.loads(process.line(READY_TIMEOUT))
    assert receipts == (FrontReceipt(run_id=finished_log.run_id, receiver="analysis-test",
                                     laws=len(finished_log.front)),)
    assert received["source"] == "replay" and received["run_id"] == finished_log.run_id
    assert received["run_log"] == str(finished_log.path.resolve())
    assert received["problem_hash"] == finished_log.run["problem_hash"]
    assert received["laws"] == _laws(finished_log)


@pytest.mark.slow
def test_a_run_over_the_bus_publishes_its_front_as_it_ends(tiny_config, receiver, tmp_path):
    endpoint = free_tcp_endpoint()
    box: dict = {}

    def progress(report: Progress) -> None:
        # The run's router is up and its worker connected: wait until the receiver serves the key.
        if "receiver" not in box:
            box["receiver"] = receiver(endpoint)
            assert box["receiver"].line(READY_TIMEOUT) == "ready"

    result = run(tiny_config, RunSettings(out_dir=tmp_path / "out", workers=1, listen=endpoint, trajectory_points=100,
                                          preview_points=20), progress=progress, trajectory=fast_trajectory)
    log = read_run_log(result.run_log)
    received = json.loads(box["receiver"].line(READY_TIMEOUT))
    assert result.receipts == (FrontReceipt(run_id=log.run_id, receiver="analysis-test", laws=len(log.front)),)
    assert received["source"] == "run" and received["run_id"] == log.run_id
    assert received["generation"] == tiny_config.gp.generations
    assert received["laws"] == _laws(log)
    assert len(log.trajectories) == len(log.front)
    assert [m.record["kind"] for m in log.messages if m.topic == "/worker"] == ["join"]
    assert [row.workers for row in log.generations] == [1, 1]


def test_replay_publish_without_a_router_gives_up(finished_log):
    with pytest.raises(BusConnectError, match="gave up"):
        publish_replay(finished_log, free_tcp_endpoint(), connect_timeout=0.5)
