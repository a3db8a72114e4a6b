"""Bad input survived: random and mutated payloads at a worker and at the dispatcher.

Every payload sent to the worker's evaluation key is answered (with an error reply or,
for a mutation that happens to be valid, a result) and logged; payloads sent to the
dispatcher as replies are ignored with a log line. Both stay up, and real evaluations
afterwards are exact.
"""

from __future__ import annotations

import queue
import threading

import msgpack
import numpy as np
import pytest

from crystalbox.io.bus import Bus
from crystalbox.corpus import random_laws
from crystalbox.io.dispatch import Dispatcher, DispatchSettings
from crystalbox.expression import law_to_wire
from crystalbox.io.keys import eval_key, problem_key, worker_token_key
from crystalbox.io.protocol import (
    MAX_MESSAGE_BYTES,
    Candidate,
    CandidateResult,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    decode_message,
    problem_hash,
)
from workers.fast import FastEvaluator

pytestmark = pytest.mark.slow

WORKER_START_TIMEOUT = 45.0
ATTEMPTS = 1000
MAX_REPLY_BYTES = 64 * 1024


def _flip(data: bytes, rng: np.random.Generator, flips: int = 3) -> bytes:
    mutated = bytearray(data)
    for _ in range(flips):
        mutated[int(rng.integers(len(mutated)))] = int(rng.integers(256))
    return bytes(mutated)


def _envelope(schema: str, body: object, version: int = 1) -> bytes:
    return msgpack.packb({"schema": schema, "version": version, "body": body}, use_bin_type=True)


def request_payloads(problem, rng: np.random.Generator, count: int) -> list[bytes | None]:
    """``count`` hostile requests, a fixed share of each kind."""
    laws = random_laws(problem.primitives, 8, seed=int(rng.integers(2**31)))
    real_hash = problem_hash(problem)
    valid = EvaluationRequest(request_id=7, problem_hash=real_hash,
                              candidates=tuple(Candidate.of(i, law) for i, law in enumerate(laws))).to_bytes()
    schema = "crystalbox.EvaluationRequest"
    wire = law_to_wire(laws[0])

    def body(**changes: object) -> dict:
        fields = {"request_id": 1, "problem_hash": real_hash, "candidates": [[0, wire]]}
        fields.update(changes)
        return fields

    fixed: list[bytes | None] = [
        None, b"", b"\xc1", b"\xdd\xff\xff\xff\xff\x00", b"\xdf\xff\xff\xff\xff",  # reserved byte, huge headers
        b"\x91" * 100_000 + b"\xc0",  # deeply nested arrays
        b"\x00" * (MAX_MESSAGE_BYTES + 1),  # over the size limit: refused before decoding
        _envelope(schema, body(), version=99),
        _envelope(schema, body(problem_hash="0" * 64)),  # nobody serves this hash
        _envelope(schema, body(problem_hash="not-a-hash")),
        _envelope(schema, body(candidates=[[0, {"tokens": ["tan", "xdot0"]}]])),  # unknown primitive
        _envelope(schema, body(candidates=[[0, {"tokens": ["xdot7"]}]])),
        _envelope(schema, body(candidates=[[0, {"tokens": ["neg"] * 5000 + ["k"], "constants": {"k": 1.0}}]])),
        _envelope(schema, body(candidates=[[0, {"tokens": ["add", "k"]}]])),  # wrong arity
        _envelope(schema, body(candidates=[[i, wire] for i in range(5000)])),  # too many candidates
        _envelope(schema, body(candidates=[[-1, wire]])),
        _envelope(schema, body(request_id="one")),
        _envelope(schema, body(candidates="all")),
        _envelope(schema, body(extra=1)),
        _envelope("crystalbox.Nope", body()),
        msgpack.packb([1, 2, 3]),
    ]
    payloads = list(fixed)
    kinds = ["random", "truncated", "flipped", "wrong_type", "random_hash"]
    junk_values = [None, True, -1, 2**63, 1.5, "x", b"\x00", [], {}, [[]], {"a": 1}, [None] * 50]
    while len(payloads) < count:
        kind = kinds[len(payloads) % len(kinds)]
        if kind == "random":
            payloads.append(rng.bytes(int(rng.integers(1, 300))))
        elif kind == "truncated":
            payloads.append(valid[: int(rng.integers(1, len(valid)))])
        elif kind == "flipped":
            payloads.append(_flip(valid, rng))
        elif kind == "wrong_type":
            key = ["request_id", "problem_hash", "candidates"][int(rng.integers(3))]
            value = junk_values[int(rng.integers(len(junk_values)))]
            payloads.append(_envelope(schema, body(**{key: value})))
        else:
            payloads.append(_envelope(schema, body(problem_hash=rng.bytes(32).hex())))
    return payloads


def test_worker_survives_hostile_requests(short_problem, bus, spawn_worker, rng, same):
    worker = spawn_worker("w-fuzz")
    with Dispatcher(bus, short_problem) as dispatcher:  # serves the problem for the valid hashes
        assert dispatcher.wait_for_workers(1, timeout=WORKER_START_TIMEOUT), "worker did not come up"
        key = eval_key("w-fuzz")
        kinds: dict[str, int] = {}
        for payload in request_payloads(short_problem, rng, ATTEMPTS):
            replies = bus.fetch(key, payload=payload, timeout=10.0)
            assert len(replies) == 1, f"no single reply to {payload!r:.80}"
            message = decode_message(replies[0], expect=(ErrorReply, EvaluationResult))
            name = message.code.value if isinstance(message, ErrorReply) else "result"
            kinds[name] = kinds.get(name, 0) + 1
        assert worker.process.poll() is None, "the worker died"
        assert {"malformed", "unknown_version", "unknown_problem", "invalid_law"} <= set(kinds)
        # The dispatcher's problem queryable ignores whatever a query carries.
        for payload in request_payloads(short_problem, rng, 50):
            assert len(bus.fetch(problem_key(dispatcher.problem_hash), payload=payload, timeout=10.0)) == 1

        laws = random_laws(short_problem.primitives, 20, seed=5)
        evaluations = dispatcher.evaluate(laws, timeout=60)
    assert all(same(e, r) for e, r in zip(evaluations, FastEvaluator(short_problem).evaluate_many(laws)))
    assert "refusing request" in worker.log_path.read_text()


def _bad_replies(result: EvaluationResult, rng: np.random.Generator, count: int) -> list[bytes]:
    """Replies that must never be accepted for ``result``'s request."""
    wrong = EvaluationResult(request_id=result.request_id + 1_000_000, problem_hash="f" * 64,
                             worker=result.worker, duration=0.0, results=result.results)
    first = result.results[0]
    short = CandidateResult(task_id=first.task_id, values={**first.values, "costs": (1.0,)})
    variants = [
        wrong.to_bytes(),
        EvaluationResult(request_id=result.request_id, problem_hash="f" * 64, worker=result.worker,
                         duration=0.0, results=result.results).to_bytes(),
        EvaluationResult(request_id=result.request_id, problem_hash=result.problem_hash, worker="someone-else",
                         duration=0.0, results=result.results).to_bytes(),
        EvaluationResult(request_id=result.request_id, problem_hash=result.problem_hash, worker=result.worker,
                         duration=0.0, results=result.results[1:]).to_bytes(),
        EvaluationResult(request_id=result.request_id, problem_hash=result.problem_hash, worker=result.worker,
                         duration=0.0, results=(short,) + result.results[1:]).to_bytes(),
        _envelope("crystalbox.EvaluationResult", {"request_id": result.request_id}, version=2),
        _envelope("crystalbox.EvaluationResult", {"request_id": result.request_id, "results": "none"}),
        b"\x00" * (MAX_REPLY_BYTES + 1),  # over the dispatcher's limit: refused before decoding
    ]
    valid = result.to_bytes()
    replies = []
    while len(replies) < count:
        kind = len(replies) % 4
        if kind == 0:
            replies.append(rng.bytes(int(rng.integers(1, 200))))
        elif kind == 1:
            replies.append(valid[: int(rng.integers(1, len(valid)))])
        elif kind == 2:
            replies.append(_flip(wrong.to_bytes(), rng))  # two fields wrong: no flip makes it right
        else:
            replies.append(variants[(len(replies) // 4) % len(variants)])
    return replies


def test_dispatcher_survives_hostile_replies(short_problem, router, bus, spawn_worker, rng, same):
    """A rogue worker answers every request with garbage first, then the right result twice."""
    spawn_worker("w-honest")
    evaluator = FastEvaluator(short_problem)
    stop = threading.Event()
    sent = {"bad": 0, "requests": 0}
    errors: list[BaseException] = []

    def rogue(inbox: queue.Queue) -> None:
        while not stop.is_set():
            try:
                incoming = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                request = EvaluationRequest.from_bytes(incoming.payload)
                evaluations = evaluator.evaluate_many(request.laws(short_problem))
                result = EvaluationResult(
                    request_id=request.request_id, problem_hash=request.problem_hash, worker="w-rogue",
                    duration=0.0, results=tuple(CandidateResult.of(c.task_id, e)
                                                for c, e in zip(request.candidates, evaluations)))
                for payload in _bad_replies(result, rng, 120):
                    incoming.send(payload)
                sent["bad"] += 120
                incoming.send(result.to_bytes())
                incoming.send(result.to_bytes())  # a duplicate, ignored
                sent["requests"] += 1
            except BaseException as error:
                errors.append(error)
            finally:
                incoming.finish()

    with Bus.client(router) as rogue_bus:
        inbox: queue.Queue = queue.Queue()
        queryable = rogue_bus.serve_inbox(eval_key("w-rogue"), inbox)
        token = rogue_bus.declare_token(worker_token_key("w-rogue"))
        thread = threading.Thread(target=rogue, args=(inbox,), daemon=True)
        thread.start()
        try:
            settings = DispatchSettings(batch_size=2, credits=1, max_reply_bytes=MAX_REPLY_BYTES)
            with Dispatcher(bus, short_problem, settings=settings) as dispatcher:
                assert dispatcher.wait_for_workers(2, timeout=WORKER_START_TIMEOUT), "workers did not come up"
                laws = random_laws(short_problem.primitives, 40, seed=11)
                reference = evaluator.evaluate_many(laws)
                rounds = 0
                while sent["bad"] < ATTEMPTS and rounds < 20:
                    outcomes = dispatcher.evaluate_outcomes(laws, timeout=60)
                    assert all(same(o.evaluation, r) for o, r in zip(outcomes, reference))
                    rounds += 1
                assert sent["bad"] >= ATTEMPTS, f"only {sent['bad']} bad replies in {rounds} rounds"
                assert {"w-honest", "w-rogue"} <= dispatcher.workers()
        finally:
            stop.set()
            thread.join(timeout=10)
            token.close()
            queryable.close()
    assert errors == []
