"""End to end on loopback: an embedded router, the dispatcher here, workers as real processes."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

import pytest

from crystalbox.corpus import random_laws
from crystalbox.evaluator import Evaluator, evaluate_pairs
from crystalbox.io.dispatch import DispatchedEvaluator, DispatchError, Dispatcher, DispatchSettings, NoWorkers
from crystalbox.problem import ConstantFit, ConstantOptimizer
from workers import LocalEvaluator
from workers.fast import FastEvaluator

WORKER_START_TIMEOUT = 45.0  # as in conftest: a cold numba cache compiles for ~7 s

pytestmark = pytest.mark.slow

BATCH_TIMEOUT = 60.0


@pytest.fixture(scope="module")
def laws(short_problem):
    return random_laws(short_problem.primitives, 200, seed=20261212)


@pytest.fixture(scope="module")
def reference(short_problem, laws):
    return FastEvaluator(short_problem).evaluate_many(laws)


def test_two_workers_equal_the_in_process_evaluator(short_problem, laws, reference, bus, spawn_worker, same):
    spawn_worker("w-a")
    spawn_worker("w-b")
    with Dispatcher(bus, short_problem) as dispatcher:
        assert dispatcher.wait_for_workers(2, timeout=WORKER_START_TIMEOUT), "workers did not come up"
        outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
    assert len(outcomes) == len(laws)
    mismatches = [i for i, (o, r) in enumerate(zip(outcomes, reference)) if not same(o.evaluation, r)]
    assert mismatches == []
    assert {o.worker for o in outcomes} == {"w-a", "w-b"}
    assert all(o.duration >= 0 for o in outcomes)


def test_sigkilled_worker_mid_batch_loses_nothing(short_problem, laws, reference, bus, spawn_worker, same,
                                                  log_event):
    victim = spawn_worker("w-victim")
    spawn_worker("w-survivor")
    sends = {"w-victim": 0}
    killed = threading.Event()

    def on_send(worker: str, _count: int) -> None:
        # Kill right after a request went to the victim: it is certainly in flight.
        if worker == "w-victim" and not killed.is_set():
            sends["w-victim"] += 1
            if sends["w-victim"] == 5:
                os.kill(victim.process.pid, signal.SIGKILL)
                killed.set()

    settings = DispatchSettings(batch_size=2, credits=2)
    with log_event("crystalbox.io.dispatch", "lost") as lost, \
            log_event("crystalbox.io.dispatch", "re-dispatching") as redispatch, \
            Dispatcher(bus, short_problem, settings=settings, on_send=on_send) as dispatcher:
        assert dispatcher.wait_for_workers(2, timeout=WORKER_START_TIMEOUT), "workers did not come up"
        outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
        assert killed.is_set(), "the batch ended before the victim got five requests"
        assert victim.process.wait(timeout=10) == -signal.SIGKILL

        mismatches = [i for i, (o, r) in enumerate(zip(outcomes, reference)) if not same(o.evaluation, r)]
        assert mismatches == []
        assert lost.event.is_set() and "w-victim" in lost.messages[0]
        assert redispatch.event.is_set()

        # A worker started late receives work.
        spawn_worker("w-late")
        assert dispatcher.wait_for(lambda live: live == {"w-survivor", "w-late"}, timeout=WORKER_START_TIMEOUT)
        again = dispatcher.evaluate_outcomes(laws[:40], timeout=BATCH_TIMEOUT)
    assert all(same(o.evaluation, r) for o, r in zip(again, reference[:40]))
    assert "w-late" in {o.worker for o in again}


def test_no_worker_is_reported_then_a_late_worker_gets_the_batch(short_problem, laws, reference, bus,
                                                                  spawn_worker, same, log_event):
    settings = DispatchSettings(idle_warning=0.2)
    result: dict = {}
    with log_event("crystalbox.io.dispatch", "no worker connected") as idle, \
            Dispatcher(bus, short_problem, settings=settings) as dispatcher:
        def run() -> None:
            try:
                result["outcomes"] = dispatcher.evaluate_outcomes(laws[:30], timeout=BATCH_TIMEOUT)
            except BaseException as error:  # reported by the assertion below
                result["error"] = error

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        try:
            assert idle.event.wait(timeout=10), "no 'no worker connected' warning"
            spawn_worker("w-late")
        finally:
            thread.join(timeout=BATCH_TIMEOUT + WORKER_START_TIMEOUT)
        assert not thread.is_alive()
    assert "error" not in result, result.get("error")
    outcomes = result["outcomes"]
    assert {o.worker for o in outcomes} == {"w-late"}
    assert all(same(o.evaluation, r) for o, r in zip(outcomes, reference[:30]))


def test_sigterm_withdraws_the_token_and_exits_cleanly(short_problem, bus, spawn_worker):
    worker = spawn_worker("w-term")
    with Dispatcher(bus, short_problem) as dispatcher:
        assert dispatcher.wait_for_workers(1, timeout=WORKER_START_TIMEOUT), "worker did not come up"
        worker.process.send_signal(signal.SIGTERM)
        assert worker.process.wait(timeout=20) == 0
        assert dispatcher.wait_for(lambda live: "w-term" not in live, timeout=10)
    assert "w-term stopped" in worker.log_path.read_text()


def test_the_dispatched_evaluator_equals_the_local_one_problem_by_problem(short_problem, laws, bus, spawn_worker,
                                                                          same):
    # Two problems in one list of pairs, one of them fitting constants: the protocol's two implementations agree.
    fitted = dataclasses.replace(short_problem, constant_fit=ConstantFit(optimizer=ConstantOptimizer.BOUNDED,
                                                                         budget=6))
    with_constants = [law for law in laws if law.constants][:6]
    assert with_constants, "the corpus has laws with k"
    pairs = [(short_problem, law) for law in laws[:40]] + [(fitted, law) for law in with_constants]
    pairs = pairs[::2] + pairs[1::2]  # interleaved: results must come back in the order given
    local = LocalEvaluator()
    assert isinstance(local, Evaluator)
    expected = evaluate_pairs(local, pairs)
    # Against independent numbers: the kernel itself, and the constant fit moving k off its start.
    plain = FastEvaluator(short_problem).evaluate_many([law for problem, law in pairs if problem is short_problem])
    assert all(same(a, b) for a, b in zip([e for (p, _), e in zip(pairs, expected) if p is short_problem], plain))
    assert any(e.law.constants != law.constants for (p, law), e in zip(pairs, expected) if p is fitted)
    spawn_worker("w-a")
    spawn_worker("w-b")
    with DispatchedEvaluator(bus, timeout=BATCH_TIMEOUT) as dispatched:
        assert isinstance(dispatched, Evaluator)
        assert dispatched.dispatcher(short_problem).wait_for_workers(2, timeout=WORKER_START_TIMEOUT)
        received = evaluate_pairs(dispatched, pairs)
        assert dispatched.dispatcher(fitted) is dispatched.dispatcher(fitted)  # one dispatcher per problem
    assert len(received) == len(pairs) and all(same(a, b) for a, b in zip(received, expected))


def test_the_dispatched_evaluator_gives_up_at_its_deadline(short_problem, laws, bus):
    with DispatchedEvaluator(bus, timeout=0.5) as dispatched:  # nobody serves: no worker was started
        with pytest.raises(DispatchError, match="still missing after 0.5 s"):
            dispatched.evaluate(short_problem, laws[:3])
        with pytest.raises(DispatchError, match="after 0.2 s"):
            dispatched.evaluate(short_problem, laws[:3], timeout=0.2)
    with pytest.raises(ValueError, match="timeout"):
        DispatchedEvaluator(bus, timeout=0.0)


def test_every_worker_dead_mid_batch_fails_after_worker_wait_naming_the_endpoint(short_problem, laws, router, bus,
                                                                                spawn_worker, same, log_event):
    # Issue 15, item 13 (the dispatcher's side): the run used to wait for ever, warning
    # "start one with `crystalbox worker --connect <router endpoint>`" without the endpoint.
    from workers.service import noop_evaluator

    doomed = spawn_worker("w-doomed", evaluator="sleep")  # 50 ms a law: the batch is in flight when it dies
    killed = threading.Event()

    def on_send(worker: str, _count: int) -> None:
        if worker == "w-doomed" and not killed.is_set():
            os.kill(doomed.process.pid, signal.SIGKILL)
            killed.set()

    settings = DispatchSettings(batch_size=2, idle_warning=0.2, worker_wait=1.0)
    with log_event("crystalbox.io.dispatch", "no worker connected") as idle, \
            DispatchedEvaluator(bus, settings=settings, on_send=on_send, endpoint=router) as dispatched:
        dispatcher = dispatched.dispatcher(short_problem)
        assert dispatcher.wait_for_workers(1, timeout=WORKER_START_TIMEOUT), "the worker did not come up"
        with pytest.raises(NoWorkers, match=r"no worker connected for 1\.\d s \(worker_wait 1 s\): (\d+) of 40 "
                           r"evaluations were waiting; start one with `crystalbox worker --connect "
                           + router.replace(".", r"\.") + "`") as caught:
            dispatched.evaluate(short_problem, laws[:40])
        assert killed.is_set() and doomed.process.wait(timeout=10) == -signal.SIGKILL
        assert isinstance(caught.value, DispatchError)  # callers that catch DispatchError catch it too
        assert idle.messages and all(f"crystalbox worker --connect {router}`" in m for m in idle.messages)

        # Cleanly: nothing is left in flight, and the same dispatcher serves the next worker.
        spawn_worker("w-next", evaluator="noop")
        assert dispatcher.wait_for(lambda live: live == {"w-next"}, timeout=WORKER_START_TIMEOUT)
        outcomes = dispatcher.evaluate_outcomes(laws[:40], timeout=BATCH_TIMEOUT)
    assert {o.worker for o in outcomes} == {"w-next"}
    assert all(same(o.evaluation, e) for o, e in zip(outcomes, noop_evaluator(short_problem)(laws[:40]), strict=True))
    with pytest.raises(ValueError, match="worker_wait"):
        DispatchSettings(worker_wait=0.0)
