"""A rogue coordinator: crafted problems at a real worker process, which must refuse each and survive.

A real router (in this process), a real ``crystalbox worker`` process and a session here
that plays the coordinator: it serves hand-made :class:`ProblemAnnouncement` payloads at
``problem/<hash>`` and sends :class:`EvaluationRequest` s naming them. A crafted problem is
what the sender's own dataclasses would refuse to build, so it is made on the wire: a
valid problem's :func:`problem_to_wire`, edited, hashed as the protocol hashes. For each,
the worker answers with an :class:`ErrorReply` naming the field, stays up, and a real
evaluation afterwards is exact (the in-process :class:`LocalEvaluator`'s, bit for bit); then
SIGTERM in the middle of minutes of work ends the worker within seconds.

The limits themselves (:class:`~crystalbox.io.limits.WorkerLimits`) are checked in
process first: the defaults admit every preset, each limit refuses naming the field, its
value and the limit, and ``crystalbox worker``'s options hand them over whole.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import signal
import time
from pathlib import Path

import msgpack
import pytest

from crystalbox import load_config
from crystalbox.corpus import random_laws
from crystalbox.expression import TreeLimits, law_to_wire, parse_infix
from crystalbox.io.dispatch import Dispatcher
from crystalbox.io.keys import eval_key, problem_key
from crystalbox.io.limits import LimitExceeded, WorkerLimits
from crystalbox.io.protocol import (
    Candidate,
    ErrorCode,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    decode_message,
    problem_to_wire,
)
from crystalbox.problem import ConstantOptimizer
from workers import LocalEvaluator
from workers.service import STOP_GRACE

ROOT = Path(__file__).resolve().parents[2]
WORKER_START_TIMEOUT = 45.0
REPLY_TIMEOUT = 30.0


def _network(wire: dict) -> dict:
    return wire["f.network"]


def _resize(wire: dict, size: int) -> None:
    """A consistent network of ``size`` oscillators in place of the problem's."""
    network = _network(wire)
    for name in ("f.omega", "f.alpha", "f.beta", "f.actuator", "f.x_initial", "f.xdot_initial"):
        network[name] = [network[name][i % len(network[name])] for i in range(size)]
    for name in ("f.kappa", "f.epsilon"):
        network[name] = [[0.0] * size for _ in range(size)]


def _edit(path: str, value: object):
    """An edit setting the field at dotted ``path`` (``network.alpha``) to ``value``."""
    def edit(wire: dict) -> None:
        *parents, last = path.split(".")
        node = wire
        for part in parents:
            node = node["f." + part]
        node["f." + last] = value
    return edit


def _dense_network(size: int):
    def edit(wire: dict) -> None:
        _resize(wire, size)
        network = _network(wire)
        network["f.c2"] = 0.01
        network["f.epsilon"] = [[1.0 + (i * size + j) % 7 for j in range(size)] for i in range(size)]
        wire["f.simulation"]["f.max_steps"] = 2_000_000
    return edit


def _both(*edits):
    def edit(wire: dict) -> None:
        for one in edits:
            one(wire)
    return edit


# (name, edit of the wire form, the reply's code, text the message must contain)
CRAFTED = [
    # mismatched lengths (issue 15 item 6): each would have sent the kernel past an array
    ("alpha for one of two", _edit("network.alpha", [0.1]), ErrorCode.PROBLEM_REJECTED, "OscillatorNetwork.alpha"),
    ("N = 4, empty initial state", _both(lambda w: _resize(w, 4), _edit("network.x_initial", [])),
     ErrorCode.PROBLEM_REJECTED, "OscillatorNetwork.x_initial"),
    ("kappa 1 × 1 for N = 2", _edit("network.kappa", [[0.0]]), ErrorCode.PROBLEM_REJECTED, "OscillatorNetwork.kappa"),
    ("epsilon ragged", _edit("network.epsilon", [[0.0, 0.0], [0.0]]), ErrorCode.PROBLEM_REJECTED,
     "OscillatorNetwork.epsilon"),
    ("actuator too long", _edit("network.actuator", [1.0, 1.0, 1.0]), ErrorCode.PROBLEM_REJECTED,
     "OscillatorNetwork.actuator"),
    ("N = 60 000, the rest of length 2", _edit("network.omega", [1.0] * 60_000), ErrorCode.PROBLEM_REJECTED,
     "OscillatorNetwork.alpha"),
    ("a sensor of an oscillator it lacks", _edit("primitives.sensors", ["xdot0", "xdot7"]),
     ErrorCode.PROBLEM_REJECTED, "sensors[1]"),
    ("a mean field of a cluster it lacks", _edit("primitives.sensors", ["Xdot_c3"]), ErrorCode.PROBLEM_REJECTED,
     "sensors[0]"),
    ("omega NaN", _edit("network.omega", [math.nan, 1.0]), ErrorCode.PROBLEM_REJECTED, "OscillatorNetwork.omega"),
    ("no samples", _edit("simulation.n_samples", 0), ErrorCode.PROBLEM_REJECTED, "n_samples"),
    ("transient past the end", _edit("measure.transient_fraction", 1.5), ErrorCode.PROBLEM_REJECTED,
     "measure.transient_fraction"),
    ("window reversed", _edit("simulation.t_end", -1.0), ErrorCode.PROBLEM_REJECTED, "t_end"),
    # beyond the worker's limits (issue 15 item 7): each would have allocated GiBs or run for hours
    ("1e9 samples", _edit("simulation.n_samples", 10**9), ErrorCode.PROBLEM_REJECTED, "simulation.n_samples"),
    ("huge window", _edit("simulation.t_end", 1e9), ErrorCode.PROBLEM_REJECTED, "simulation.t_end - t_start"),
    ("1e15 steps", _both(_edit("simulation.t_end", 1e9), _edit("simulation.max_steps", 10**15)),
     ErrorCode.PROBLEM_REJECTED, "simulation.t_end - t_start"),
    ("1e15 steps in a short window", _edit("simulation.max_steps", 10**15), ErrorCode.PROBLEM_REJECTED,
     "simulation.max_steps"),
    ("huge fit budget", _both(_edit("constant_fit.optimizer", "bounded"), _edit("constant_fit.budget", 10**9)),
     ErrorCode.PROBLEM_REJECTED, "constant_fit.budget"),
    ("100 oscillators, dense coupling, 2e6 steps", _dense_network(100), ErrorCode.PROBLEM_REJECTED, "(--max-work)"),
    ("memory: Kuramoto costs on 100 × 150 000 samples",
     _both(lambda w: _resize(w, 100), _edit("primitives.sensors", ["xdot0"]),
           _edit("objectives.costs", ["mean_r", "length"]), _edit("simulation.n_samples", 150_000)),
     ErrorCode.PROBLEM_REJECTED, "memory"),
]


def _presets():
    from coordinator.settings import search_config

    for path in sorted((ROOT / "examples").glob("*.toml")):
        config = search_config(load_config(path))
        yield path.name, config.problem
        yield path.name + " (search)", config.search_problem


def test_the_default_limits_admit_every_preset():
    limits = WorkerLimits()
    names = []
    for name, problem in _presets():
        limits.check(problem)
        names.append(name)
    assert {"sync.toml", "sync-extended.toml", "desync.toml", "network-global-100.toml (search)"} <= set(names)


def _with(problem, **changes):
    """``problem`` with fields at dotted paths replaced: ``_with(p, **{"simulation.n_samples": 10})``."""
    for path, value in changes.items():
        *parents, last = path.split(".")
        chain = [problem]
        for part in parents:
            chain.append(getattr(chain[-1], part))
        value = dataclasses.replace(chain[-1], **{last: value})
        for parent, part in zip(reversed(chain[:-1]), reversed(parents)):
            value = dataclasses.replace(parent, **{part: value})
        problem = value
    return problem


@pytest.mark.parametrize("limit, value, changes, field", [
    ("max_oscillators", 1, {}, "network.size (oscillators) = 2"),
    ("max_samples", 999, {}, "simulation.n_samples = 1000"),
    ("max_window", 100.0, {}, "simulation.t_end - t_start = 2"),
    ("max_steps", 1000, {}, "simulation.max_steps = 500000"),
    ("max_fit_budget", 10, {"constant_fit.optimizer": ConstantOptimizer.BOUNDED}, "constant_fit.budget = 20"),
    ("max_memory_mb", 1, {"simulation.n_samples": 100_000}, "the evaluation's memory (MiB) = 4"),
    ("max_work", 10**6, {}, "simulation.max_steps × step terms = 4000000"),
])
def test_each_limit_refuses_naming_the_field_its_value_and_the_limit(short_problem, limit, value, changes, field):
    problem = _with(short_problem, **changes)
    WorkerLimits().check(problem)
    with pytest.raises(LimitExceeded) as refused:
        WorkerLimits(**{limit: value}).check(problem)
    option = "--" + limit.removesuffix("_mb").replace("_", "-")
    assert str(refused.value).startswith(f"{field}") and f"exceeds this worker's limit {value} ({option})" in str(
        refused.value)
    assert (refused.value.limit, refused.value.option) == (value, option)


def test_a_run_s_local_workers_admit_its_own_problem_however_large(short_problem):
    large = _with(short_problem, **{"simulation.n_samples": 500_000, "simulation.max_steps": 5_000_000})
    with pytest.raises(LimitExceeded, match="--max-samples"):
        WorkerLimits().check(large)
    admitting = WorkerLimits().admitting(large)
    admitting.check(large)
    assert (admitting.max_samples, admitting.max_steps) == (500_000, 5_000_000)
    assert dataclasses.replace(admitting, max_samples=200_000, max_steps=2_000_000) == WorkerLimits()
    assert WorkerLimits().admitting(short_problem) == WorkerLimits()


def test_an_unused_fit_budget_is_not_refused_and_limits_validate_themselves(short_problem):
    WorkerLimits(max_fit_budget=1).check(_with(short_problem, **{"constant_fit.budget": 10**9}))  # optimizer none
    for bad in ({"max_steps": 0}, {"max_window": math.inf}, {"max_nodes": True}, {"max_height": -1}):
        with pytest.raises(ValueError, match="WorkerLimits"):
            WorkerLimits(**bad)


def test_crystalbox_worker_options_hand_the_limits_to_its_children():
    from crystalbox.cli import build_parser

    limits = WorkerLimits(max_oscillators=7, max_samples=8, max_window=9.5, max_steps=10, max_work=11,
                          max_fit_budget=12, max_memory_mb=13, max_nodes=14, max_height=0)
    args = build_parser().parse_args(["worker", "--connect", "tcp/127.0.0.1:1", *limits.arguments()])
    assert WorkerLimits(**{f.name: getattr(args, f.name) for f in dataclasses.fields(WorkerLimits)}) == limits
    defaults = build_parser().parse_args(["worker", "--connect", "tcp/127.0.0.1:1"])
    assert WorkerLimits(**{f.name: getattr(defaults, f.name) for f in dataclasses.fields(WorkerLimits)}) == \
        WorkerLimits()
    assert limits.tree_limits(TreeLimits(max_nodes=10**6, max_height=3)) == TreeLimits(max_nodes=14, max_height=0)


def _balanced_sum(leaves: int) -> list[str]:
    """Prefix tokens of a balanced sum of ``leaves`` sensors: 2·leaves − 1 nodes, height about log2(leaves)."""
    if leaves == 1:
        return ["xdot0"]
    return ["add", *_balanced_sum(leaves // 2), *_balanced_sum(leaves - leaves // 2)]


def _hash(wire: dict) -> str:
    """The problem hash as the protocol computes it: sha256 of the canonical msgpack form."""
    return hashlib.sha256(msgpack.packb(wire, use_bin_type=True)).hexdigest()


def _announcement(problem_hash: str, wire: dict) -> bytes:
    return msgpack.packb({"schema": ProblemAnnouncement.SCHEMA, "version": ProblemAnnouncement.VERSION,
                          "body": {"problem_hash": problem_hash, "problem": wire}}, use_bin_type=True)


def _ask(bus, worker: str, problem_hash: str, law_wire: dict, request_id: int):
    request = EvaluationRequest(request_id=request_id, problem_hash=problem_hash,
                                candidates=(Candidate(task_id=0, law=law_wire),))
    replies = bus.fetch(eval_key(worker), payload=request.to_bytes(), timeout=REPLY_TIMEOUT)
    assert len(replies) == 1, f"request {request_id}: {len(replies)} replies"
    return decode_message(replies[0], expect=(ErrorReply, EvaluationResult))


@pytest.mark.slow
def test_crafted_problems_are_refused_naming_the_field_the_worker_stays_exact_and_stops_at_sigterm(
        short_problem, sync_config, bus, spawn_worker, same):
    worker = spawn_worker("w-target")
    law = parse_infix("-xdot0*k", short_problem.primitives).with_constants({"k": 0.5})
    valid = problem_to_wire(short_problem)
    refused = []
    with Dispatcher(bus, short_problem) as dispatcher:
        assert dispatcher.wait_for_workers(1, timeout=WORKER_START_TIMEOUT), "worker did not come up"
        for request_id, (name, edit, code, text) in enumerate(CRAFTED, start=1):
            wire = copy.deepcopy(valid)
            edit(wire)
            crafted_hash = _hash(wire)
            served = bus.serve(problem_key(crafted_hash), lambda _query, payload=_announcement(crafted_hash, wire):
                               payload)
            try:
                reply = _ask(bus, "w-target", crafted_hash, law_to_wire(law), request_id)
            finally:
                served.close()
            assert isinstance(reply, ErrorReply), f"{name}: answered {reply!r:.200}"
            assert (reply.code, reply.request_id) == (code, request_id), f"{name}: {reply}"
            assert text in reply.message, f"{name}: {reply.message}"
            assert worker.process.poll() is None, f"the worker died on {name!r}"
            refused.append(name)

        # The worker's tree limits, not the problem's: a problem allowing 10⁶ nodes gets no 1001-node law.
        wire = copy.deepcopy(valid)
        wire["f.limits"]["f.max_nodes"] = 10**6
        generous_hash = _hash(wire)
        served = bus.serve(problem_key(generous_hash), lambda _query, payload=_announcement(generous_hash, wire):
                           payload)
        try:
            reply = _ask(bus, "w-target", generous_hash, {"tokens": _balanced_sum(501)}, 900)  # 1001 nodes
            assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.INVALID_LAW, reply
            assert "1001 nodes" in reply.message and "1000" in reply.message, reply.message
            within = _ask(bus, "w-target", generous_hash, {"tokens": _balanced_sum(500)}, 901)  # 999 nodes
            assert isinstance(within, EvaluationResult), within
        finally:
            served.close()

        laws = random_laws(short_problem.primitives, 12, seed=15)
        evaluations = dispatcher.evaluate(laws, timeout=60)
    assert worker.process.poll() is None
    assert all(same(e, r) for e, r in zip(evaluations, LocalEvaluator().evaluate(short_problem, laws), strict=True))
    log = worker.log_path.read_text()
    assert log.count("rejecting problem") + log.count("invalid announcement") >= len(CRAFTED)
    assert len(refused) == len(CRAFTED)

    # SIGTERM while the worker is minutes into one request (the whole sync preset, 2000 periods at
    # 40 000 samples, for 2000 laws): it withdraws, gives the request STOP_GRACE s, abandons it, exits.
    problem = sync_config.problem
    long_laws = random_laws(problem.primitives, 2000, seed=3)
    with Dispatcher(bus, problem) as dispatcher:
        request = EvaluationRequest(request_id=1000, problem_hash=dispatcher.problem_hash,
                                    candidates=tuple(Candidate.of(i, law) for i, law in enumerate(long_laws)))
        replies: list[bytes] = []
        bus.request(eval_key("w-target"), request.to_bytes(), on_reply=replies.append, on_done=lambda: None,
                    timeout=600.0)
        deadline = time.monotonic() + 30.0
        fetched = f"fetched problem {dispatcher.problem_hash[:12]}"
        while fetched not in worker.log_path.read_text():  # it has the problem: it is evaluating
            assert time.monotonic() < deadline, "the worker never started on the long request"
            time.sleep(0.05)
        signalled = time.monotonic()
        worker.process.send_signal(signal.SIGTERM)
        code = worker.process.wait(timeout=30.0)
        took = time.monotonic() - signalled
    assert code == 0 and took < STOP_GRACE + 5.0, f"exit code {code} after {took:.1f} s"
    assert replies == [], "the abandoned request was answered"
    assert "abandoning the request in hand" in worker.log_path.read_text()
