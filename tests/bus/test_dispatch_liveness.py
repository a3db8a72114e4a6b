"""When no usable worker is there: contested and unchecked workers do not count, the caller's
``give_up`` / ``idle_detail`` hooks, the real idle time (issue 15, item 13, the dispatcher's side).

In process: an embedded router, the dispatcher on a client session, honest workers as
threads running the real :func:`workers.service.run_worker` (evaluator "noop"), and a rogue
Zenoh session that declares an honest worker's liveliness token.
"""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from crystalbox.corpus import random_laws
from crystalbox.io.bus import OPEN_BUS, client_config
from crystalbox.io.dispatch import DispatchError, Dispatcher, DispatchSettings, NoWorkers, WorkerEvent, \
    WorkerEventKind
from crystalbox.io.keys import worker_token_key
from workers.service import noop_evaluator

from ..conftest import worker_thread

JOIN_TIMEOUT = 20.0  # an in-process noop worker joins in well under a second
ROUTED_TIMEOUT = 10.0


@pytest.fixture(scope="module")
def laws(short_problem):
    return random_laws(short_problem.primitives, 12, seed=20261218)


def admin_record(session: zenoh.Session, router_zid: str, token: str) -> dict:
    """The router's admin-space record of ``token`` ({} while it has none), read directly (not via Bus)."""
    for reply in session.get(f"@/{router_zid}/router/token/{token}", timeout=3):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def wait_until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_a_contested_worker_is_not_a_worker_until_its_token_is_its_own(router, bus, short_problem, laws, same,
                                                                      log_event) -> None:
    # The review of item 8: a worker whose token two sessions hold got no work but counted as
    # connected, so the run hung silently (no warning, no NoWorkers, progress "1 workers").
    token = worker_token_key("w-honest")
    events: list[WorkerEvent] = []
    with worker_thread(router, "w-honest"):
        rogue = zenoh.open(client_config(router, settings=OPEN_BUS))
        try:
            rogue_token = rogue.liveliness().declare_token(token)
            router_zid = str(rogue.info.routers_zid()[0])
            wait_until(lambda: len(admin_record(rogue, router_zid, token).get("clients", [])) == 2,
                       ROUTED_TIMEOUT, "the router never listed both holders of the token")
            settings = DispatchSettings(idle_warning=0.3, worker_wait=1.5)
            with log_event("crystalbox.io.dispatch", "no worker connected") as idle, \
                    Dispatcher(bus, short_problem, settings=settings, on_event=events.append,
                               endpoint=router) as dispatcher:
                # Start-up waits (coordinator.pool, coordinator.run) wait for usable workers.
                assert not dispatcher.wait_for_workers(1, 1.0)
                assert dispatcher.workers() == frozenset()
                assert dispatcher.contested_workers() == {"w-honest"}
                with pytest.raises(NoWorkers, match=r"no worker connected for \d+\.\d s \(worker_wait 1\.5 s\): 12 "
                                   r"of 12 evaluations were waiting; start one with .*; present but not usable: "
                                   r"w-honest \(contested: 2 sessions hold its token: ") as caught:
                    dispatcher.evaluate(laws, timeout=30.0)
                assert str(rogue.zid()) in str(caught.value)
                assert idle.messages and all("w-honest (contested: 2 sessions" in m for m in idle.messages)
                assert events == []  # it never joined: no observer was told "1 worker"

                # Once the rogue is gone, the router is asked again and the worker serves; the
                # wait needs no evaluate to notice.
                rogue_token.undeclare()
                assert dispatcher.wait_for_workers(1, JOIN_TIMEOUT), "the worker never became usable"
                assert dispatcher.contested_workers() == frozenset()
                outcomes = dispatcher.evaluate_outcomes(laws, timeout=30.0)
        finally:
            rogue.close()
    assert all(same(o.evaluation, e) for o, e in zip(outcomes, noop_evaluator(short_problem)(laws), strict=True))
    assert [(e.kind, e.worker, e.live) for e in events] == [(WorkerEventKind.JOIN, "w-honest", 1)]


def test_give_up_ends_the_wait_with_its_message_and_idle_detail_is_in_the_warning(router, bus, short_problem,
                                                                                  laws, same, log_event) -> None:
    # The coordinator's hook for local workers that are all dead and given up: without it the
    # run waited for ever (worker_wait unset) or for worker_wait (set), naming no dead worker.
    asked: list[float] = []
    started = time.monotonic()

    def give_up() -> str | None:
        asked.append(time.monotonic())
        return "every local worker died (logs/worker-0.log)" if asked[-1] - started >= 2.5 else None

    settings = DispatchSettings(idle_warning=0.5)
    with log_event("crystalbox.io.dispatch", "no worker connected") as idle, \
            Dispatcher(bus, short_problem, settings=settings, endpoint=router, give_up=give_up,
                       idle_detail=lambda: "local worker 0 exited with -9, log logs/worker-0.log") as dispatcher:
        with pytest.raises(NoWorkers) as caught:
            dispatcher.evaluate(laws, timeout=30.0)
        assert str(caught.value) == "every local worker died (logs/worker-0.log)"
        assert caught.value.idle_seconds >= 2.5
        assert isinstance(caught.value, DispatchError)
        gaps = [b - a for a, b in zip(asked, asked[1:])]
        assert len(asked) >= 3 and max(gaps) <= 1.1, gaps
        assert idle.messages and all(m.endswith("; local worker 0 exited with -9, log logs/worker-0.log")
                                     for m in idle.messages)
        # Cleanly: the next batch is served once a worker is there (give_up is asked only while none is).
        asked.clear()
        with worker_thread(router, "w-late"):
            assert dispatcher.wait_for_workers(1, JOIN_TIMEOUT)
            outcomes = dispatcher.evaluate_outcomes(laws, timeout=30.0)
    assert all(same(o.evaluation, e) for o, e in zip(outcomes, noop_evaluator(short_problem)(laws), strict=True))


def test_no_workers_reports_the_real_idle_time(bus, short_problem, laws) -> None:
    # A start-up wait longer than worker_wait: the error says how long no worker was there.
    with Dispatcher(bus, short_problem, settings=DispatchSettings(worker_wait=0.2)) as dispatcher:
        assert not dispatcher.wait_for_workers(1, 1.2)
        with pytest.raises(NoWorkers, match=r"no worker connected for 1\.\d s \(worker_wait 0\.2 s\)") as caught:
            dispatcher.evaluate(laws)
    assert 1.2 <= caught.value.idle_seconds < 5.0


def test_workers_count_only_once_the_router_named_them_and_leaves_are_events(router, bus, short_problem,
                                                                             laws) -> None:
    # live counts usable workers; events between batches are delivered at the next batch, in order.
    events: list[WorkerEvent] = []
    with Dispatcher(bus, short_problem, on_event=events.append) as dispatcher:
        with worker_thread(router, "w-one"), worker_thread(router, "w-two"):
            assert dispatcher.wait_for_workers(2, JOIN_TIMEOUT)
            assert dispatcher.worker_session("w-one") is not None
            assert events == []  # not before a batch: the coordinator logs them with its generation
            dispatcher.evaluate(laws, timeout=30.0)
            assert sorted((e.kind, e.worker) for e in events) == [(WorkerEventKind.JOIN, "w-one"),
                                                                  (WorkerEventKind.JOIN, "w-two")]
            assert sorted(e.live for e in events) == [1, 2]
        assert dispatcher.wait_for(lambda usable: not usable, JOIN_TIMEOUT)
        with pytest.raises(DispatchError, match="still missing"):
            dispatcher.evaluate(laws[:1], timeout=0.3)
    assert [(e.kind, e.live) for e in events[2:]] == [(WorkerEventKind.LEAVE, 1), (WorkerEventKind.LEAVE, 0)]
