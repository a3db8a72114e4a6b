"""What one request may cost a worker, and how a worker takes, refuses and drops requests.

- A request's whole work (its candidates' simulations, fits included, and the set-up of a
  new problem) is checked against the worker's ``max_request_work`` before anything is
  simulated; the dispatcher ends a batch refused so after ``max_attempts``, naming why.
- A problem whose check or set-up raises anything (an ω so large that ω² overflows, an
  array too big to exist) is refused as ``PROBLEM_REJECTED`` and remembered, never an
  ``INTERNAL`` error asked again on every request.
- The inbox is bounded: a flood is answered ``BUSY`` at once, and a dispatcher sends a
  busy refusal's tasks again without counting an attempt.
- SIGTERM (a stop) withdraws the worker's liveliness token at once, not after the grace.

Workers run in this process (:func:`workers.service.run_worker` in a thread, a real Zenoh
session on the fixtures' loopback router); evaluators "noop" and "sleep" where the
physics does not matter.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import pytest

from crystalbox import load_config
from crystalbox.expression import law_to_wire, parse_infix
from crystalbox.io.dispatch import DispatchError, Dispatcher, DispatchSettings
from crystalbox.io.keys import eval_key, worker_token_key
from crystalbox.io.limits import MAX_CANDIDATES, LimitExceeded, WorkerLimits, request_work, step_terms
from crystalbox.io.protocol import (
    Candidate,
    ErrorCode,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    decode_message,
    problem_hash,
)
from crystalbox.problem import ConstantOptimizer
from workers.local import fast_evaluator
from workers.service import STOP_GRACE, ProblemCache, handle_request, noop_evaluator, run_worker

ROOT = Path(__file__).resolve().parents[2]


def _fitted(problem, budget: int = 20):
    fit = dataclasses.replace(problem.constant_fit, optimizer=ConstantOptimizer.BOUNDED, budget=budget)
    return dataclasses.replace(problem, constant_fit=fit)


def _cache(problem, make=noop_evaluator, limits=WorkerLimits()):
    """A worker's problem cache fetching ``problem``'s real announcement; ``fetches`` counts the fetches."""
    payload = ProblemAnnouncement.of(problem).to_bytes()
    fetches = []

    def fetch(asked: str) -> list[bytes]:
        fetches.append(asked)
        return [payload]

    return ProblemCache(fetch, make, limits), fetches


def _request(problem, laws, request_id: int = 1) -> bytes:
    return EvaluationRequest(request_id=request_id, problem_hash=problem_hash(problem),
                             candidates=tuple(Candidate.of(i, law) for i, law in enumerate(laws))).to_bytes()


def _answer(payload: bytes, problems: ProblemCache):
    return decode_message(handle_request(payload, worker="w", problems=problems), expect=(ErrorReply, EvaluationResult))


# --- item 4: the work of one request -------------------------------------------------------------------------------


def test_a_request_beyond_max_request_work_is_refused_naming_its_numbers_before_anything_is_simulated(short_problem):
    problem = _fitted(short_problem)
    law = parse_infix("-xdot0*k", problem.primitives).with_constants({"k": 0.5})
    plain = parse_infix("-xdot0", problem.primitives)
    laws = [law] * 4 + [plain]
    per_simulation = problem.simulation.max_steps * step_terms(problem)
    need = (4 * 20 + 1 + 1) * per_simulation  # 4 fits of 20, one plain law, the uncontrolled reference
    assert request_work(problem, fitted=4, plain=1, set_up=True) == need

    problems, _ = _cache(problem, limits=WorkerLimits(max_request_work=need - 1))
    reply = _answer(_request(problem, laws), problems)
    assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.REQUEST_TOO_LARGE, reply
    for text in ("82 simulations", "4 candidate(s) fitted at constant_fit.budget 20", "1 not fitted",
                 "1 uncontrolled reference", f"max_steps {problem.simulation.max_steps}",
                 f"{step_terms(problem)} step terms", f"= {need} exceeds", f"limit {need - 1} (--max-request-work)"):
        assert text in reply.message, reply.message
    assert not problems.is_built(problem_hash(problem)), "the problem was set up for a refused request"

    problems, _ = _cache(problem, limits=WorkerLimits(max_request_work=need - per_simulation))
    problems.evaluator(problem_hash(problem))  # set up already: the request's work no longer counts it
    assert isinstance(_answer(_request(problem, laws), problems), EvaluationResult)


def test_the_default_request_limit_admits_the_presets_batches_and_refuses_days_of_cpu():
    from coordinator.settings import search_config

    batch = DispatchSettings().batch_size
    checked = 0
    for path in sorted((ROOT / "examples").glob("*.toml")):
        config = search_config(load_config(path))
        for problem in (config.problem, config.search_problem):
            # with margin: twice the dispatcher's batch, every candidate fitted
            WorkerLimits().check_request(problem, fitted=2 * batch, plain=0, set_up=True)
            checked += 1
    assert checked == 10
    pair = _fitted(load_config(ROOT / "examples" / "sync.toml").problem, budget=WorkerLimits().max_fit_budget)
    WorkerLimits().check(pair)  # each simulation, and the fit's budget, within the per-simulation limits
    with pytest.raises(LimitExceeded, match="--max-request-work"):
        WorkerLimits().check_request(pair, fitted=MAX_CANDIDATES, plain=0, set_up=False)


def test_a_dispatcher_ends_a_batch_every_worker_refuses_as_too_large_naming_why(short_problem, router, bus):
    stop = threading.Event()
    worker = threading.Thread(target=run_worker, args=(router,), daemon=True, kwargs=dict(
        worker_id="w-small", evaluator="noop", stop=stop, limits=WorkerLimits(max_request_work=10**6)))
    worker.start()
    try:
        settings = DispatchSettings(max_attempts=2, request_timeout=10.0)
        laws = [parse_infix("-xdot0", short_problem.primitives)] * 3
        with Dispatcher(bus, short_problem, settings=settings) as dispatcher:
            assert dispatcher.wait_for_workers(1, timeout=20.0)
            with pytest.raises(DispatchError) as failed:
                dispatcher.evaluate(laws, timeout=30.0)
        message = str(failed.value)
        assert "failed on 2 attempts" in message and "worker w-small: request_too_large" in message, message
        assert "(--max-request-work)" in message, message
    finally:
        stop.set()
        worker.join(10.0)
    assert not worker.is_alive()


# --- item 7: anything the check or the set-up raises is a cached refusal -------------------------------------------


def test_an_omega_whose_square_overflows_is_refused_and_remembered_not_an_internal_error(short_problem):
    network = dataclasses.replace(short_problem.network, omega=(1e200, 1.0))
    problem = dataclasses.replace(short_problem, network=network)
    assert step_terms(problem) >= 2  # no OverflowError: ω·ω is inf
    problems, fetches = _cache(problem, make=fast_evaluator)
    law = parse_infix("-xdot0", problem.primitives)
    for request_id in (1, 2):
        reply = _answer(_request(problem, [law], request_id), problems)
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.PROBLEM_REJECTED, reply
        assert "|network.omega| = 1e+200 exceeds this worker's limit 1000000.0 (--max-magnitude)" in reply.message
    assert len(fetches) == 1, "a refused problem was fetched again"
    with pytest.raises(LimitExceeded, match="simulation.t_start"):
        WorkerLimits().check(dataclasses.replace(short_problem, simulation=dataclasses.replace(
            short_problem.simulation, t_start=1e17, t_end=1e17 + 100.0)))


def test_a_problem_whose_set_up_raises_is_refused_and_remembered(short_problem):
    # Within limits raised as far as it goes, 2^62 samples cannot even be allocated: numpy raises ValueError.
    simulation = dataclasses.replace(short_problem.simulation, n_samples=2**62)
    problem = dataclasses.replace(short_problem, simulation=simulation)
    limits = WorkerLimits(max_samples=2**62, max_memory_mb=2**62, max_request_work=10**15)
    problems, fetches = _cache(problem, make=fast_evaluator, limits=limits)
    law = parse_infix("-xdot0", problem.primitives)
    for request_id in (1, 2):
        reply = _answer(_request(problem, [law], request_id), problems)
        assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.PROBLEM_REJECTED, reply
        assert "could not be set up: ValueError" in reply.message, reply.message
    assert len(fetches) == 1


# --- item 6: a bounded inbox, and busy as a refusal that costs no attempt ------------------------------------------


def _serve_in_thread(router: str, worker_id: str, **options):
    stop = threading.Event()
    thread = threading.Thread(target=run_worker, args=(router,), daemon=True,
                              kwargs=dict(worker_id=worker_id, stop=stop, **options))
    thread.start()
    return stop, thread


def test_a_flood_of_requests_is_answered_busy_beyond_the_inbox_and_the_worker_serves_on(short_problem, router, bus):
    stop, thread = _serve_in_thread(router, "w-flood", evaluator="sleep", inbox_size=2)
    law = law_to_wire(parse_infix("-xdot0", short_problem.primitives))
    try:
        with Dispatcher(bus, short_problem) as dispatcher:  # serves the problem, and sees the worker come
            assert dispatcher.wait_for_workers(1, timeout=20.0)
            replies: list[bytes] = []
            done = threading.Semaphore(0)
            count = 10
            for request_id in range(count):
                request = EvaluationRequest(request_id=request_id, problem_hash=dispatcher.problem_hash,
                                            candidates=tuple(Candidate(task_id=i, law=law) for i in range(4)))
                bus.request(eval_key("w-flood"), request.to_bytes(), on_reply=lambda p, _o: replies.append(p),
                            on_done=done.release, timeout=20.0)
            for _ in range(count):
                assert done.acquire(timeout=25.0)
            messages = [decode_message(p, expect=(ErrorReply, EvaluationResult)) for p in replies]
            busy = [m for m in messages if isinstance(m, ErrorReply)]
            assert len(messages) == count
            assert all(m.code is ErrorCode.BUSY and m.request_id == -1 for m in busy), busy
            # one in hand and two waiting at most; the rest refused at once
            assert count - 3 <= len(busy) <= count - 1, [type(m).__name__ for m in messages]
            assert thread.is_alive()
            evaluations = dispatcher.evaluate([parse_infix("-xdot0", short_problem.primitives)] * 2, timeout=20.0)
            assert len(evaluations) == 2
    finally:
        stop.set()
        thread.join(10.0)
    assert not thread.is_alive()


def test_a_dispatcher_sends_a_busy_refusal_s_tasks_again_without_counting_an_attempt(short_problem, router, bus,
                                                                                      log_event):
    stop, thread = _serve_in_thread(router, "w-busy", evaluator="sleep", inbox_size=1)
    # three requests in flight at once for a worker that holds one besides the one in hand
    settings = DispatchSettings(batch_size=1, credits=3, max_attempts=1, request_timeout=20.0)
    laws = [parse_infix("-xdot0", short_problem.primitives)] * 6
    try:
        with log_event("crystalbox.io.dispatch", "is busy") as busy:
            with Dispatcher(bus, short_problem, settings=settings) as dispatcher:
                assert dispatcher.wait_for_workers(1, timeout=20.0)
                evaluations = dispatcher.evaluate(laws, timeout=30.0)
        assert len(evaluations) == 6
        assert busy.event.is_set(), "the worker never refused as busy: the test did not test it"
    finally:
        stop.set()
        thread.join(10.0)


# --- item 10: a stop withdraws the token first ----------------------------------------------------------------------


def test_a_stop_withdraws_the_token_at_once_before_the_grace_of_the_request_in_hand(short_problem, router, bus,
                                                                                     log_event):
    left = threading.Event()
    watcher = bus.watch_tokens(worker_token_key("w-stop"), on_join=lambda _k: None, on_leave=lambda _k: left.set())
    with log_event("workers.service", "fetched problem") as fetched:
        stop, thread = _serve_in_thread(router, "w-stop", evaluator="sleep")
        law = law_to_wire(parse_infix("-xdot0", short_problem.primitives))
        try:
            with Dispatcher(bus, short_problem) as dispatcher:
                assert dispatcher.wait_for_workers(1, timeout=20.0)
                request = EvaluationRequest(request_id=1, problem_hash=dispatcher.problem_hash,  # 10 s of sleep
                                            candidates=tuple(Candidate(task_id=i, law=law) for i in range(200)))
                bus.request(eval_key("w-stop"), request.to_bytes(), on_reply=lambda *_: None, on_done=lambda: None,
                            timeout=30.0)
                assert fetched.event.wait(10.0), "the worker never took the request"
                stopped = time.monotonic()
                stop.set()
                assert left.wait(STOP_GRACE / 2), "the token was not withdrawn before the grace ran out"
                withdrawn = time.monotonic() - stopped
                assert thread.is_alive(), "the worker did not give the request in hand its grace"
                thread.join(STOP_GRACE + 5.0)
        finally:
            stop.set()
            thread.join(10.0)
            watcher.close()
    assert not thread.is_alive()
    assert withdrawn < 1.0, withdrawn
