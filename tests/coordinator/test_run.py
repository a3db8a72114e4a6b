"""coordinator.run end to end: files, progress, and the same front whatever serves the evaluations."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import threading

import pytest

from coordinator import Progress, RunSettings, SearchObserver, format_replay, read_run_log, run
from crystalbox.errors import ConfigError
from crystalbox.io.bus import free_tcp_endpoint
from crystalbox.io.dispatch import DispatchSettings
from crystalbox.io.processes import start_crystalbox
from crystalbox.problem import ConstantOptimizer
from workers import LocalEvaluator



def test_in_process_run_writes_the_same_front_twice(short_sync, tmp_path):
    reports: list[Progress] = []
    first = run(short_sync, RunSettings(out_dir=tmp_path / "a", workers=0), evaluator=LocalEvaluator(),
                progress=reports.append)
    second = run(short_sync, RunSettings(out_dir=tmp_path / "b", workers=0), evaluator=LocalEvaluator())
    text = first.front_json.read_bytes()
    assert text == second.front_json.read_bytes()
    records = json.loads(text)
    assert records and set(records[0]) == {"law", "tree", "length", "constants", "costs", "flags"}
    assert [(r["costs"], r["law"]) for r in records] == sorted((r["costs"], r["law"]) for r in records)
    assert all(r["length"] == len(r["tree"]["tokens"]) for r in records)
    table = first.front_table.read_text()
    assert table.splitlines()[0].split()[:2] == ["Γ1", "length"] and len(table.splitlines()) == len(records) + 2
    assert len(first.generations) == short_sync.gp.generations + 1 and not first.stopped_early
    assert first.evaluations + first.cache_hits == sum(g.asked for g in first.generations)
    assert {r.generation for r in reports} == set(range(short_sync.gp.generations + 1))
    for generation in range(short_sync.gp.generations + 1):
        done = [r.done for r in reports if r.generation == generation]
        assert done == sorted(done) and done[-1] == reports[[r.generation for r in reports].index(generation)].total
    assert all(r.workers_alive == 0 and r.cache_hits <= r.done <= r.total for r in reports)


def test_overrides_and_invalid_calls(short_sync, tmp_path):
    result = run(short_sync, RunSettings(out_dir=tmp_path, workers=0, population=10, generations=1, seed=7),
                 evaluator=LocalEvaluator())
    assert result.seed == 7 and result.generations[0].asked == 10 and len(result.generations) == 2
    with pytest.raises(ValueError, match="evaluator="):
        run(short_sync, RunSettings(out_dir=tmp_path, workers=0))
    with pytest.raises(ValueError, match="a run over the bus dispatches"):
        run(short_sync, RunSettings(out_dir=tmp_path, workers=2), evaluator=LocalEvaluator())
    for bad, message in (({"population": 1}, "population must be >= 2, got 1"),
                         ({"generations": -1}, "generations must be >= 0, got -1"),
                         ({"workers": -2}, "workers must be >= 0, got -2"),
                         ({"seed": "7"}, "seed must be an integer, got '7'"),
                         ({"preview_points": 1}, "preview_points must be >= 2, got 1"),
                         ({"measure": "fft"}, "measure must be one of")):
        with pytest.raises(ConfigError, match=message):
            RunSettings(out_dir=tmp_path, **bad)


@pytest.mark.slow
def test_front_is_byte_identical_in_process_one_two_workers_and_a_worker_killed(short_sync, tmp_path):
    config = dataclasses.replace(short_sync, gp=dataclasses.replace(
        short_sync.gp, population=16, generations=2, constant_optimizer=ConstantOptimizer.BOUNDED,
        constant_budget=8))
    reference = run(config, RunSettings(out_dir=tmp_path / "in-process", workers=0), evaluator=LocalEvaluator())
    expected = reference.front_json.read_bytes()
    assert any(record["constants"] for record in json.loads(expected)), "the front holds a law with k fitted"
    for count in (1, 2):
        result = run(config, RunSettings(out_dir=tmp_path / f"workers-{count}", workers=count,
                                         listen=free_tcp_endpoint()))
        assert result.front_json.read_bytes() == expected, f"{count} worker(s)"
        # The pool is `crystalbox worker` processes started through the installed command, one log each.
        logs = sorted(p.name for p in (tmp_path / f"workers-{count}" / "logs").iterdir())
        assert logs == [f"worker-{i}.log" for i in range(count)]
        assert "serving" in (tmp_path / f"workers-{count}" / "logs" / "worker-0.log").read_text()

    # Two external workers; the victim is SIGKILLed with a request in flight in generation 1.
    endpoint = free_tcp_endpoint()
    processes: dict[str, subprocess.Popen] = {}
    armed = threading.Event()
    killed = threading.Event()

    def on_progress(report: Progress) -> None:
        if report.generation == 0 and report.done == report.total:
            armed.set()

    def on_send(worker: str, _tasks: int) -> None:
        if worker == "victim" and armed.is_set() and not killed.is_set():
            processes["victim"].send_signal(signal.SIGKILL)
            killed.set()

    try:
        for name in ("victim", "survivor"):
            processes[name] = start_crystalbox(["worker", "--connect", endpoint, "--worker-id", name],
                                               log=tmp_path / f"{name}.log")
        result = run(config, RunSettings(out_dir=tmp_path / "killed", workers=2, no_workers=True, listen=endpoint,
                                         dispatch=DispatchSettings(batch_size=2, request_timeout=30.0)),
                     progress=on_progress, on_send=on_send)
        assert killed.is_set(), "the victim received work in generation 1 and was killed"
        assert processes["victim"].wait(timeout=10) == -signal.SIGKILL
        assert result.front_json.read_bytes() == expected
        # /worker: both joined before generation 0's work; the victim's work in generation 1 was handed
        # back, either when its token went (lost) or when its request ended unanswered (redispatch).
        log = read_run_log(result.run_log)
        events = [m.record for m in log.messages if m.topic == "/worker"]
        joins = [(e["worker"], e["generation"]) for e in events if e["kind"] == "join"]
        assert sorted(joins) == [("survivor", 0), ("victim", 0)]
        victim = [e for e in events if e["worker"] == "victim" and e["kind"] != "join"]
        assert {e["kind"] for e in victim} <= {"lost", "redispatch", "leave"} and victim
        assert all(e["generation"] == 1 for e in victim)
        assert sum(len(e["task_ids"]) for e in victim if e["kind"] in ("lost", "redispatch")) >= 1
        assert not any(e["worker"] == "survivor" and e["kind"] != "join" for e in events)
        rows = log.generations
        assert rows[0].workers == 2 and rows[2].workers == 1  # generation 1 may end before the token goes
        assert rows[1].workers_lost == sum(e["kind"] == "lost" for e in victim)
        assert "workers" in format_replay(log).splitlines()[1]
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
            process.wait(timeout=10)


class Recorder(SearchObserver):
    """Every notification, in order, as (name, generation or None)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int | None]] = []
        self.told = []
        self.front = None

    def generation_asked(self, asked) -> None:
        self.calls.append(("asked", asked.generation))

    def evaluations_done(self, done) -> None:
        self.calls.append(("done", done.generation))

    def generation_told(self, told) -> None:
        self.calls.append(("told", told.generation))
        self.told.append(told)

    def front_final(self, front) -> None:
        self.calls.append(("front", None))
        self.front = front


def test_observers_see_the_loop_in_order_and_the_log_is_one_of_them(short_sync, tmp_path):
    recorder = Recorder()
    result = run(short_sync, RunSettings(out_dir=tmp_path / "a", workers=0, log=False), evaluator=LocalEvaluator(),
                 observers=[recorder])
    assert result.run_log is None and not (tmp_path / "a" / "run.mcap").exists()
    generations = short_sync.gp.generations + 1
    # Per generation: asked, one or more slices done, told; the front once, at the end.
    names = [name for name, _ in recorder.calls]
    assert names.count("asked") == names.count("told") == generations and names[-1] == "front"
    for g in range(generations):
        mine = [name for name, generation in recorder.calls if generation == g]
        assert mine[0] == "asked" and mine[-1] == "told" and set(mine[1:-1]) == {"done"}
    assert recorder.front == result.front
    assert tuple(t.record for t in recorder.told) == result.generations
    assert all(t.workers is None and len(t.laws) == len(t.evaluations) == t.record.asked for t in recorder.told)
    # The same run with the log: the log observer wrote what the recorder saw.
    logged = run(short_sync, RunSettings(out_dir=tmp_path / "b", workers=0), evaluator=LocalEvaluator())
    assert logged.front_json.read_bytes() == result.front_json.read_bytes()
    log = read_run_log(logged.run_log)
    assert [r.generation for r in log.generations] == [t.generation for t in recorder.told]
    assert [r.evaluated for r in log.generations] == [t.record.evaluated for t in recorder.told]
    assert sum(m.topic == "/evaluation" for m in log.messages) == sum(len(t.laws) for t in recorder.told)


def test_a_non_loopback_listen_needs_tls_or_insecure(short_sync, tmp_path):
    """Off loopback without TLS the run's router is refused before anything listens; ``insecure`` lets it past.

    Nothing here binds an address other than 127.0.0.1 (tests/security/test_open_bus.py
    checks the refusal and the warning in full): the refused run never opens a socket,
    and the check the run's router makes passes the same endpoint once ``insecure``.
    """
    from crystalbox.cli import build_parser
    from crystalbox.io.bus import OPEN_BUS, BusConfigError, check_listen_endpoints

    listen = "tcp/192.0.2.1:7447"
    with pytest.raises(BusConfigError, match="refusing to listen on tcp/192.0.2.1:7447 without TLS"):
        run(short_sync, RunSettings(out_dir=tmp_path / "refused", workers=1, listen=listen))
    assert [path.name for path in (tmp_path / "refused").iterdir()] == [".lock"]  # no log was started
    assert [e.text for e in check_listen_endpoints(listen, OPEN_BUS, insecure=True)] == [listen]
    with pytest.raises(BusConfigError, match="without TLS"):
        check_listen_endpoints(listen, OPEN_BUS)
    parser = build_parser()
    assert parser.parse_args(["run", "x.toml", "--insecure"]).insecure
    assert not parser.parse_args(["run", "x.toml"]).insecure
