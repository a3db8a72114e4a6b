"""A rogue publisher: fronts crafted to make the analysis service write where it should not, spend
hours in sympy, or print escape sequences on the operator's terminal (issue 15, items 9, 10, 12).

A real router, the real ``crystalbox analysis-service`` process (``--out`` a directory of its
own, ``--quick``, a 3 s simplification deadline), and a publisher session of this test that
pushes :class:`~crystalbox.io.protocol.FrontPublication` payloads to ``crystalbox/front``:

* a ``run_log`` naming a path outside ``--out`` (absolute, and with ``..``), a run id with
  ``..``, and a symlink planted where the front's directory would go: nothing is created
  outside ``--out``, nothing is written through the link;
* trees beyond the service's own limits (10 000 nodes under a publisher's problem that
  allows them; 600 nodes; height 40), and a problem of 10⁹ samples: refused at once, no
  receipt;
* a law that sympy takes ~30 s to simplify: its stage fails at the 3 s deadline and the
  front's next law is analysed;
* escape sequences in the run id, the problem's name, the law's text and a sensor's name:
  none reaches the service's output or the report.

After each, the service is still up and a real law (``-k*xdot0`` on the sync preset
shortened) is analysed exactly as :func:`analysis.analyze` does in this process. And a
law's analysis process does not outlive a service killed with SIGKILL.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import queue
import subprocess
import sys
import threading
import time
import unicodedata
import uuid
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest

from analysis import analyze
from analysis.log import read_analysis_log
from analysis.service import SERVICE_TREE_LIMITS, front_name
from coordinator.publication import publish_front
from crystalbox import ConfigError, Primitives, Problem, load_config, make_law, parse_infix
from crystalbox.expression import TreeLimits, law_to_wire
from crystalbox.front import FrontMember
from crystalbox.io.bus import Bus, free_tcp_endpoint
from crystalbox.io.keys import front_key
from crystalbox.io.processes import crystalbox_command, stop_processes
from crystalbox.io.protocol import FrontPublication, FrontSource
from crystalbox.terminal import printable

ROOT = Path(__file__).resolve().parents[2]
READY_TIMEOUT = 90.0  # the service and its forkserver import sympy, numba, matplotlib on two loaded cores
ANALYSIS_TIMEOUT = 90.0
REFUSAL_TIMEOUT = 10.0
K = 0.05
LAW = "-k*xdot0"
# 67 nodes, height 6: within the service's limits, ~30 s of sympy.simplify.
SLOW_LAW = ("(sin(xdot0) + cos(xdot1))*(sin(xdot1) + cos(xdot0))*(sin(xdot0)*cos(xdot0) + exp(xdot1))"
            "*(cos(xdot1)*sin(xdot1) + exp(xdot0))*(sin(xdot0 + xdot1) + cos(xdot0*xdot1))"
            "*(sin(xdot0)*sin(xdot1) + cos(xdot0)*cos(xdot1))*(exp(sin(xdot0)) + exp(cos(xdot1)))"
            "*(sin(exp(xdot0)) + cos(exp(xdot1)))")
SIMPLIFICATION_DEADLINE = 3


class ServiceProcess:
    """The real ``crystalbox analysis-service``; its stderr collected by a thread, waited on with deadlines."""

    def __init__(self, endpoint: str, out: Path) -> None:
        self.process = subprocess.Popen(
            [*crystalbox_command(), "-v", "analysis-service", "--connect", endpoint, "--out", str(out), "--quick",
             "--laws", "2", "--simplification-deadline", str(SIMPLIFICATION_DEADLINE), "--law-deadline", "120"],
            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.raw = bytearray()
        self._changed = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.process.stderr:
            with self._changed:
                self.raw += line
                self._changed.notify_all()

    @property
    def text(self) -> str:
        with self._changed:
            return self.raw.decode("utf-8", errors="replace")

    def wait_for(self, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._changed:
            while needle not in self.raw.decode("utf-8", errors="replace"):
                left = deadline - time.monotonic()
                if left <= 0 or self.process.poll() is not None:
                    raise AssertionError(f"no {needle!r} from the service in {timeout} s:\n{self.text[-4000:]}")
                self._changed.wait(min(left, 1.0))

    def alive(self) -> bool:
        return self.process.poll() is None


@dataclasses.dataclass
class Rig:
    service: ServiceProcess
    publisher: Bus
    out: Path
    problem: Problem


@pytest.fixture(scope="module")
def expected(short_problem):
    """What the analysis of the real law must find: analysis.analyze in this process."""
    return analyze(short_problem, parse_infix(LAW, short_problem.primitives, {"k": K}))


@pytest.fixture(scope="module")
def rig(tmp_path_factory, short_problem) -> Iterator[Rig]:
    out = tmp_path_factory.mktemp("service-out").resolve()
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint), Bus.client(endpoint) as publisher:
        service = ServiceProcess(endpoint, out)
        try:
            service.wait_for("waiting for fronts", READY_TIMEOUT)
            yield Rig(service=service, publisher=publisher, out=out, problem=short_problem)
            assert service.alive(), service.text[-4000:]
        finally:
            stop_processes([service.process], 10.0)
            service.process.stderr.close()


def front(problem, *, run_id: str, laws=(LAW,), run_log: str | None = None) -> FrontPublication:
    return FrontPublication.of(run_id=run_id, problem=problem, generation=0, source=FrontSource.RUN,
                               laws=[(parse_infix(f, problem.primitives, {"k": K} if "k" in f else None),
                                      (0.0, 2.0), ()) for f in laws], run_log=run_log)


def take(rig: Rig, publication: FrontPublication) -> int:
    """Publish a front the service must take: retried until its receipt (the first until the key is routed).

    Only a publication with a receipt was taken, so retrying queues it once. Returns the
    number of laws the receipt says will be analysed.
    """
    deadline = time.monotonic() + READY_TIMEOUT
    while not (receipts := publish_front(rig.publisher, publication, timeout=2.0)):
        assert time.monotonic() < deadline and rig.service.alive(), rig.service.text[-4000:]
    (receipt,) = receipts
    return receipt.laws


def analysed(rig: Rig, directory: Path) -> list:
    """Wait for the service's analysis of a front into ``directory``; its /analysis records."""
    rig.service.wait_for(f"report written to {directory / 'analysis' / 'report.md'}", ANALYSIS_TIMEOUT)
    return list(read_analysis_log(directory / "analysis.mcap"))


def assert_analysed_exactly(record, expected) -> None:
    """The service's record of the real law agrees with analysis.analyze run here."""
    assert record["status"] == "ok" and record["law"]["infix"] == LAW, record.get("message")
    assert record["simplified"]["infix"] == str(expected.prepared.folded)
    found = [e["state"] for e in record["equilibria"] if e["kind"] != "trivial"]
    want = [e.state for e in expected.search.equilibria if not e.trivial]
    assert len(found) == len(want) >= 1
    for state, reference in zip(found, want):
        assert state == pytest.approx(list(reference), rel=1e-9, abs=1e-12)


def files_under(root: Path) -> set[Path]:
    return {Path(d) / f for d, _, names in os.walk(root) for f in names}


def refused(rig: Rig, publication: FrontPublication | bytes, needle: str) -> None:
    """No receipt for ``publication``, and the service says why, at once."""
    payload = publication if isinstance(publication, bytes) else publication.to_bytes()
    started = time.monotonic()
    assert list(rig.publisher.fetch(front_key(""), payload=payload, timeout=REFUSAL_TIMEOUT)) == []
    rig.service.wait_for(needle, REFUSAL_TIMEOUT)
    assert time.monotonic() - started < REFUSAL_TIMEOUT
    assert rig.service.alive()


# ------------------------------------------------------------------------------ item 9


@pytest.mark.slow
def test_a_run_log_naming_a_path_writes_nothing_outside_the_service_directory(rig, expected, tmp_path):
    victim = tmp_path / "victim"
    outside = tmp_path / "outside"
    outside.mkdir()
    before = files_under(tmp_path.parent)
    # An absolute run_log outside --out, and a symlink planted where the front's directory would go.
    publication = front(rig.problem, run_id=uuid.uuid4().hex, run_log=str(victim / "run.mcap"))
    (rig.out / publication.run_id).symlink_to(outside, target_is_directory=True)
    assert take(rig, publication) == 1
    (record,) = analysed(rig, rig.out / f"{publication.run_id}-2")
    assert_analysed_exactly(record, expected)
    assert not victim.exists() and list(outside.iterdir()) == []
    assert {p for p in files_under(tmp_path.parent) - before if rig.out not in p.parents} == set()
    # The run log is a label, shown as such.
    report = (rig.out / f"{publication.run_id}-2" / "analysis" / "report.md").read_text(encoding="utf-8")
    assert f"`{victim / 'run.mcap'}` (a label" in report
    assert rig.service.alive()


# ----------------------------------------------------------------------------- item 10


def _balanced(leaves: int) -> list:
    """Prefix tokens of a balanced sum of ``leaves`` sensors (2·leaves − 1 nodes, height ~log2)."""
    if leaves == 1:
        return ["xdot0"]
    half = leaves // 2
    return ["add", *_balanced(half), *_balanced(leaves - half)]


def _member(problem, tokens: list, limits: TreeLimits) -> FrontMember:
    law = make_law(tokens, {}, primitives=problem.primitives, limits=limits)
    # The infix is the publisher's text; the service never prints it (nor this tree).
    return FrontMember(infix="huge", tree=law_to_wire(law), length=law.length, constants=(), costs=(0.0, 1.0),
                       flags=())


@pytest.mark.slow
def test_trees_beyond_the_service_limits_are_refused_at_once(rig, expected):
    assert SERVICE_TREE_LIMITS.max_nodes < 600 and SERVICE_TREE_LIMITS.max_height < 40
    # 10 000 nodes, under a problem whose own limits (the publisher's word) allow them.
    generous = TreeLimits(max_nodes=20_000, max_height=64)
    loose = dataclasses.replace(rig.problem, limits=generous)
    huge = dataclasses.replace(front(loose, run_id=uuid.uuid4().hex), laws=(_member(loose, _balanced(5000), generous),))
    assert huge.laws[0].length == 9999
    refused(rig, huge, f"refused the front of run {huge.run_id}: no law within this service's limits")
    # Within the decoder's defaults but beyond the service's: 600 nodes; height 40.
    wide = _member(rig.problem, _balanced(300), TreeLimits())
    deep = _member(rig.problem, ["neg"] * 40 + ["xdot0"], TreeLimits())
    both = dataclasses.replace(front(rig.problem, run_id=uuid.uuid4().hex), laws=(wide, deep))
    refused(rig, both, f"refused the front of run {both.run_id}: no law within this service's limits")
    assert "599 nodes, more than the limit of 256" in rig.service.text
    assert "higher than the limit of 24" in rig.service.text
    # A problem the analysis would have to simulate with 10⁹ samples (tens of GiB).
    costly = dataclasses.replace(rig.problem, simulation=dataclasses.replace(rig.problem.simulation,
                                                                            n_samples=10**9))
    refused(rig, front(costly, run_id=uuid.uuid4().hex), "its problem is beyond what this service simulates: "
            "simulation.n_samples = 1000000000")
    # The service is still up, and analyses a real front exactly.
    real = front(rig.problem, run_id=uuid.uuid4().hex)
    assert take(rig, real) == 1
    (record,) = analysed(rig, rig.out / real.run_id)
    assert_analysed_exactly(record, expected)


@pytest.mark.slow
def test_a_law_past_the_simplification_deadline_fails_and_the_next_law_is_analysed(rig, expected):
    publication = front(rig.problem, run_id=uuid.uuid4().hex, laws=(SLOW_LAW, LAW))
    assert publication.laws[0].length <= SERVICE_TREE_LIMITS.max_nodes
    started = time.monotonic()
    assert take(rig, publication) == 2
    slow, real = analysed(rig, rig.out / publication.run_id)
    # Killed at the deadline (sympy alone takes ~30 s on this law), not after it finished.
    assert time.monotonic() - started < 30.0
    assert slow["status"] == "failed"
    (failed,) = [s for s in slow["stages"] if s["status"] == "failed"]
    assert failed["stage"] == "simplification"
    assert failed["message"].startswith(f"deadline of {SIMPLIFICATION_DEADLINE} s exceeded")
    report = (rig.out / publication.run_id / "analysis" / "report.md").read_text(encoding="utf-8")
    assert f"| simplification and classification | **failed** | deadline of {SIMPLIFICATION_DEADLINE} s exceeded" \
        in report
    assert_analysed_exactly(real, expected)
    assert rig.service.alive()


# ----------------------------------------------------------------------------- item 12


def _control_characters(text: str) -> list[str]:
    return sorted({repr(c) for c in text if c != "\n" and unicodedata.category(c) in ("Cc", "Cf")})


def _with_sensor(publication: FrontPublication, bad: str) -> bytes:
    """The publication's payload with sensor ``xdot0`` renamed ``bad`` everywhere, its problem hash recomputed."""
    envelope = msgpack.unpackb(publication.to_bytes(), raw=False)

    def rename(value):
        if isinstance(value, str):
            return bad if value == "xdot0" else value
        if isinstance(value, list):
            return [rename(v) for v in value]
        if isinstance(value, dict):
            return {k: rename(v) for k, v in value.items()}
        return value

    body = envelope["body"]
    body["problem"] = rename(body["problem"])
    body["laws"] = rename(body["laws"])
    body["problem_hash"] = hashlib.sha256(msgpack.packb(body["problem"], use_bin_type=True)).hexdigest()
    return msgpack.packb(envelope, use_bin_type=True)


@pytest.mark.slow
def test_escape_sequences_and_paths_from_a_publisher_reach_neither_the_terminal_nor_the_disk(rig, expected, tmp_path):
    nasty = "\x1b[2J\x1b]0;owned\x07\x1b]52;c;ZXZpbA==\x07\u202e\x9b31m"
    escape = tmp_path.parent / f"{tmp_path.name}-escape"
    before = files_under(tmp_path.parent)
    # Escapes in the run id, the problem's name and the law's text; a run id and a run log climbing out with "..".
    publication = front(dataclasses.replace(rig.problem, name=f"sync{nasty}"),
                        run_id=f"../../{escape.name}/{nasty}{uuid.uuid4().hex[:8]}",
                        run_log=f"{tmp_path}/x/../../{escape.name}/run.mcap")
    publication = dataclasses.replace(
        publication, laws=tuple(dataclasses.replace(m, infix=f"{m.infix}{nasty}") for m in publication.laws))
    assert take(rig, publication) == 1
    directory = rig.out / front_name(publication.run_id)
    assert directory.name.startswith("run-") and directory.parent == rig.out
    (record,) = analysed(rig, directory)
    assert_analysed_exactly(record, expected)
    assert not escape.exists()
    assert {p for p in files_under(tmp_path.parent) - before if rig.out not in p.parents} == set()
    report = (directory / "analysis" / "report.md").read_text(encoding="utf-8")
    assert _control_characters(report) == []
    assert printable(publication.run_id) in report and "sync\\x1b[2J" in report
    # A sensor named with a line break (a forged log line) or an escape: not a problem at all.
    for bad in ("xdot0\n[12:00:00] report written to /etc/passwd", "xdot0\x1b[2J"):
        payload = _with_sensor(front(rig.problem, run_id=uuid.uuid4().hex), bad)
        refused(rig, payload, "must be an ASCII identifier")
    assert _control_characters(rig.service.text) == [], rig.service.text[-3000:]
    forged = "[12:00:00] report written to /etc/passwd"
    assert not any(line.startswith(forged) for line in rig.service.text.splitlines())
    assert rig.service.alive()


def test_sensor_and_constant_names_are_bounded_ascii_identifiers():
    for sensors, constants in ((("xdot0\n",), ("k",)), (("xdot0\x1b[2J",), ("k",)), (("x" + "1" * 80,), ("k",)),
                               (("xdot0",), ("k\n",)), (("xdot0",), ("ĸ",)), (("xdot0",), ("k\u202e",)),
                               (("xdot0",), ("k" * 65,))):
        with pytest.raises(ConfigError, match="ASCII identifier|longer than 64"):
            Primitives(sensors=sensors, constants=constants)
    # The paper's presets and every example still load.
    for path in sorted((ROOT / "examples").glob("*.toml")):
        assert load_config(path).problem.primitives.sensors


def test_printable_shows_every_control_character_as_an_escape():
    assert printable("xdot0\x1b[2J") == "xdot0\\x1b[2J"
    assert printable("a\u202eb\x9bc\x07") == "a\\u202eb\\x9bc\\x07"
    assert printable("one\ntwo", keep_newlines=True) == "one\ntwo" and printable("one\ntwo") == "one\\x0atwo"
    assert printable("x" * 5000, max_chars=10) == "x" * 10 + "…"
    assert printable("Ω = 1.3, ψ₁ → 0") == "Ω = 1.3, ψ₁ → 0"


_PARENT = """
import sys
from crystalbox import load_config, parse_infix
from analysis.isolation import run_isolated
from analysis.service import LawTask
from analysis.study import StudySettings

problem = load_config(sys.argv[1]).problem
law = parse_infix(sys.argv[2], problem.primitives)
task = LawTask(problem=problem, law=law, index=0, settings=StudySettings(), evaluator=None, trajectory=None,
               directory=sys.argv[3], run_id="r", source="run", report=sys.argv[3] + "/report.md")
run_isolated(task, deadline=600.0, progress=lambda text: print(text, flush=True))
"""


def _descendants(pid: int) -> set[int]:
    children: dict[int, set[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rpartition(")")[2].split()
            except OSError:
                continue
            children.setdefault(int(fields[1]), set()).add(int(entry.name))
    found, frontier = set(), {pid}
    while frontier:
        frontier = set().union(*(children.get(p, set()) for p in frontier)) - found
        found |= frontier
    return found


@pytest.mark.slow
def test_a_law_analysis_process_ends_when_its_service_is_killed(tmp_path):
    """A law's process (forked from the forkserver, not from the service) watches the service: killed with
    SIGKILL in the middle of sympy, the service leaves no analysis process behind after 5 s."""
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, str(ROOT / "examples" / "sync.toml"), SLOW_LAW,
                               str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(line) for line in parent.stdout], daemon=True)
    reader.start()
    try:
        # The law's process reports its first stage: it is in sympy now.
        while "simplification and classification" not in lines.get(timeout=READY_TIMEOUT):
            pass
        processes = _descendants(parent.pid)
        assert len(processes) >= 2  # the forkserver and the law's process (and multiprocessing's resource tracker)
    finally:
        parent.kill()
        parent.wait()
        reader.join(10.0)  # at the end of its output
        parent.stdout.close()
    deadline = time.monotonic() + 5.0
    while (alive := {p for p in processes if Path(f"/proc/{p}").exists()}) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert alive == set()
