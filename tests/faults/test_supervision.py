"""Supervision: a worker process that dies is restarted, with a backoff, and given up after a series of deaths.

The :class:`~crystalbox.io.processes.Supervisor` in process (children that fail at once,
for the policy), behind ``crystalbox worker --procs 2`` (a child SIGKILLed, a new one
serving within seconds; the host SIGKILLed, its children gone) and behind a run's local
workers (one SIGKILLed mid-run, restarted, the front byte for byte the in-process one).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from pathlib import Path

import pytest

from coordinator import Progress, RunSettings, read_run_log, run
from coordinator.settings import search_config
from crystalbox import load_config
from crystalbox.corpus import random_laws
from crystalbox.io.bus import free_tcp_endpoint
from crystalbox.io.dispatch import Dispatcher
from crystalbox.io.keys import eval_key
from crystalbox.io.processes import RestartPolicy, Supervisor, start_crystalbox, stop_processes
from crystalbox.io.protocol import Candidate, EvaluationRequest, EvaluationResult, decode_message
from workers import LocalEvaluator

ROOT = Path(__file__).resolve().parents[2]
WORKER_START_TIMEOUT = 45.0
RESTART_TIMEOUT = 45.0  # backoff 1 s, then a worker start (seconds; tens under load)


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie, dead but not yet reaped, is not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _pid_of(worker_id: str) -> int:
    """The pid in a default worker id ``<host>-<pid>-<random>``."""
    return int(worker_id.rsplit("-", 2)[1])


def _wait(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_children_that_keep_dying_are_restarted_with_a_backoff_then_given_up(log_event):
    policy = RestartPolicy(first_delay=0.05, max_delay=0.2, max_crashes=3, healthy_after=60.0)
    assert [policy.delay(n) for n in (1, 2, 3, 4)] == [0.05, 0.1, 0.2, 0.2]
    # `crystalbox --no-such-option` exits with argparse's code 2 at once: a child that always crashes.
    with log_event("crystalbox.io.processes", "not restarting") as gave_up, \
            Supervisor(["--no-such-option"], 2, name="child", policy=policy, poll=0.02) as supervisor:
        _wait(lambda: supervisor.exhausted, 60.0, "both slots given up")
        assert supervisor.restarts == 2 * (policy.max_crashes - 1)
        assert supervisor.failures() == ["child 0: exit code 2", "child 1: exit code 2"]
        assert all(process.poll() == 2 for process in supervisor.processes)
    assert len(gave_up.messages) == 2
    assert all("exit code 2; 3 deaths in a row, not restarting it" in message for message in gave_up.messages)

    # A child that ran `healthy_after` seconds before it died starts a new series: with 0, never given up.
    forgiving = dataclasses.replace(policy, healthy_after=0.0)
    with Supervisor(["--no-such-option"], 1, policy=forgiving, poll=0.02) as supervisor:
        _wait(lambda: supervisor.restarts >= 2 * policy.max_crashes, 60.0, "restarts past max_crashes")
        assert not supervisor.exhausted


@pytest.mark.slow
def test_a_sigkilled_worker_process_is_restarted_and_a_sigkilled_host_leaves_no_child(bus, router, tmp_path,
                                                                                      log_event):
    host = start_crystalbox(["worker", "--connect", router, "--procs", "2", "--evaluator", "noop"],
                            log=tmp_path / "host.log")
    problem = load_config(ROOT / "examples" / "sync.toml").problem
    law = random_laws(problem.primitives, 1, seed=1)[0]
    try:
        with Dispatcher(bus, problem) as dispatcher:
            assert dispatcher.wait_for_workers(2, timeout=WORKER_START_TIMEOUT), "the two workers did not come up"
            first = sorted(dispatcher.workers())
            victim = first[0]
            os.kill(_pid_of(victim), signal.SIGKILL)
            assert dispatcher.wait_for(lambda live: len(live) == 2 and victim not in live, RESTART_TIMEOUT), \
                f"no new worker replaced {victim}: {sorted(dispatcher.workers())}"
            (replacement,) = dispatcher.workers() - set(first)
            request = EvaluationRequest(request_id=1, problem_hash=dispatcher.problem_hash,
                                        candidates=(Candidate.of(0, law),))
            replies = bus.fetch(eval_key(replacement), payload=request.to_bytes(), timeout=30.0)
            assert len(replies) == 1
            result = decode_message(replies[0], expect=(EvaluationResult,))
            assert result.worker == replacement and [r.task_id for r in result.results] == [0]
            children = [_pid_of(worker) for worker in dispatcher.workers()]
        log = (tmp_path / "host.log").read_text()
        assert f"(pid {_pid_of(victim)}) died after" in log and "killed by SIGKILL; restarting it in 1 s" in log
        assert f"restarted as pid {_pid_of(replacement)}" in log

        host.send_signal(signal.SIGKILL)  # the host dies: its children follow (their lifeline closed)
        host.wait(timeout=10.0)
        _wait(lambda: not any(_running(pid) for pid in children), 5.0, f"the orphaned children {children} to exit")
    finally:
        stop_processes([host], 10.0)


def _short_sync_search():
    config = search_config(load_config(ROOT / "examples" / "sync.toml"))
    problem = config.problem
    period = 2 * math.pi / problem.network.omega[0]
    simulation = dataclasses.replace(problem.simulation, t_end=50 * period, n_samples=1000)
    return dataclasses.replace(config, problem=dataclasses.replace(problem, simulation=simulation),
                               gp=dataclasses.replace(config.gp, population=16, generations=3, target=None))


@pytest.mark.slow
def test_a_sigkilled_local_worker_of_a_run_is_restarted_and_the_front_is_unchanged(tmp_path):
    config = _short_sync_search()
    expected = run(config, RunSettings(out_dir=tmp_path / "in-process", workers=0),
                   evaluator=LocalEvaluator()).front_json.read_bytes()
    logs = tmp_path / "killed" / "logs"
    killed: dict[str, int] = {}
    alive_after: list[int] = []

    def on_send(worker: str, _tasks: int) -> None:
        # In generation 1, the first worker sent a request is killed with it in flight.
        if armed and not killed:
            killed["pid"] = _pid_of(worker)
            os.kill(killed["pid"], signal.SIGKILL)

    def on_progress(report: Progress) -> None:
        nonlocal armed
        if report.generation == 0 and report.done == report.total:
            armed = True
        if killed and not alive_after:
            # Hold the loop (not the dispatcher) until the supervisor's replacement serves.
            def restarted() -> bool:
                texts = [p.read_text(errors="replace") for p in logs.glob("worker-*.log")]
                return any("restarted after killed by SIGKILL" in t and t.count(" serving ") == 2 for t in texts)
            _wait(restarted, RESTART_TIMEOUT, "the killed local worker's replacement to serve")
            alive_after.append(report.workers_alive)
        elif alive_after:
            alive_after.append(report.workers_alive)

    armed = False
    result = run(config, RunSettings(out_dir=tmp_path / "killed", workers=2, listen=free_tcp_endpoint()),
                 progress=on_progress, on_send=on_send)
    assert killed, "a local worker was killed in generation 1"
    assert result.front_json.read_bytes() == expected
    assert alive_after and alive_after[-1] == 2, f"workers alive after the restart: {alive_after}"
    joins = [m.record["worker"] for m in read_run_log(result.run_log).messages
             if m.topic == "/worker" and m.record["kind"] == "join"]
    assert len(set(joins)) == 3 and killed["pid"] in {_pid_of(w) for w in joins}
    assert sorted(p.name for p in logs.iterdir()) == ["worker-0.log", "worker-1.log"]
    assert json.loads(expected)


def test_a_stop_reports_only_the_children_it_stopped_and_a_stop_s_deaths_are_not_restarted(log_event):
    # One slot always crashes (argparse's exit 2) and waits out a long backoff when the stop
    # comes: its death is not the stop's, and the stop's exit codes leave it out.
    policy = RestartPolicy(first_delay=30.0, max_delay=30.0, max_crashes=5)
    with Supervisor(["--no-such-option"], 1, name="child", policy=policy, poll=0.02) as supervisor:
        _wait(lambda: supervisor.processes[0].poll() is not None, 30.0, "the child to crash")
        time.sleep(0.2)  # the supervisor sees the death and schedules the restart
        assert supervisor.stop() == []
    # Deaths after stop_restarting (a signal to the whole group) are neither restarted nor warned about.
    with log_event("crystalbox.io.processes", "died after") as died, \
            Supervisor(["--no-such-option"], 2, name="child", poll=0.02) as supervisor:
        supervisor.stop_restarting()
        _wait(lambda: all(p.poll() is not None for p in supervisor.processes), 30.0, "the children to exit")
        time.sleep(0.2)
        assert supervisor.restarts == 0
        assert supervisor.stop() == [2, 2]
    assert died.messages == []
