"""A rogue worker: it answers requests meant for another worker, through wildcard queryables or the
other's own key, naming the other in its fake results (issue 15, item 8).

A real router, a real honest worker process (``crystalbox worker``), and a rogue: a Zenoh
session of this test that declares queryables on ``eval/*``, ``eval/**`` or the honest
worker's key and answers every request at once with perfect fake costs that claim to come
from the honest worker. The dispatcher must return exactly what the honest worker computes
(compared with :class:`workers.LocalEvaluator`, field by field) and count the rogue's
replies as rejected; ``crystalbox evaluate --connect`` must print the honest numbers.
Where no router names the honest worker's session, a rogue answering at once does not win
when the honest answer comes after the request's timeout; a rogue on one router beside a
worker behind another is a second holder of its token, never the one bound to it; a rogue
with many sessions gets a bounded number of warnings. With the deploy recipe's
user/password access rules, an authenticated worker identity cannot even declare a
queryable on the wildcards or on another identity's ids (its queryables never see such a
request), while it can on its own (the positive control).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from crystalbox.cli.common import parse_laws
from crystalbox.cli.evaluate import evaluation_record
from crystalbox.config import load_config
from crystalbox.corpus import random_laws
from crystalbox.evaluation import Evaluation
from crystalbox.io.bus import OPEN_BUS, Bus, BusSettings, client_config, free_tcp_endpoint, load_bus_settings, \
    router_config
from crystalbox.io import dispatch
from crystalbox.io.dispatch import DispatchError, Dispatcher, DispatchSettings, NoWorkers
from crystalbox.io.keys import eval_key, worker_token_key
from crystalbox.io.processes import crystalbox_command, start_crystalbox, stop_processes
from crystalbox.io.protocol import (
    Candidate,
    CandidateResult,
    EvaluationRequest,
    EvaluationResult,
    decode_message,
    problem_hash,
)
from workers import LocalEvaluator
from workers.service import noop_evaluator

from ..conftest import worker_thread

ROOT = Path(__file__).resolve().parents[2]
HONEST = "honest"
JOIN_TIMEOUT = 45.0  # a cold numba cache compiles for ~7 s; two loaded cores
BATCH_TIMEOUT = 60.0
ROUTED_TIMEOUT = 10.0


# ------------------------------------------------------------------------------ the rogue


def fake_result(request: EvaluationRequest, problem, claims: str) -> EvaluationResult:
    """Perfect costs for every candidate (Γ1 = 0, length 0), in the name of worker ``claims``."""
    size, n_costs = problem.network.size, len(problem.objectives.costs)
    laws = request.laws(problem)
    return EvaluationResult(
        request_id=request.request_id, problem_hash=request.problem_hash, worker=claims, duration=0.0,
        results=tuple(CandidateResult.of(c.task_id, Evaluation(
            law=law, costs=(0.0,) * n_costs, omega=(1.0,) * size, amplitude=(1.0,) * size, flags=(), penalty=None,
            penalty_message=None, steps=1, rhs_calls=1)) for c, law in zip(request.candidates, laws)))


class Rogue:
    """A Zenoh session (client of the router) that answers evaluation requests with fake results."""

    def __init__(self, endpoint: str, problem, *, settings: BusSettings = OPEN_BUS, claims: str = HONEST) -> None:
        self.session = zenoh.open(client_config(endpoint, settings=settings))
        self._zid = str(self.session.zid())
        self.problem = problem
        self.claims = claims
        self.seen: collections.Counter[str] = collections.Counter()  # queries per declared key
        self.asked: collections.Counter[str] = collections.Counter()  # queries per queried key
        self.replies = 0
        self._lock = threading.Lock()
        self._entities: list = []

    @property
    def session_id(self) -> str:
        return self._zid

    def answer_on(self, declared: str, *, reply_on: str = "query"):
        """Serve ``declared``; reply on the query's own key (``"query"``) or on ``declared`` itself."""
        def on_query(query: zenoh.Query) -> None:
            try:
                with self._lock:
                    self.seen[declared] += 1
                    self.asked[str(query.key_expr)] += 1
                try:
                    request = decode_message(query.payload.to_bytes(), expect=(EvaluationRequest,))
                except Exception:  # a probe of this test, not a request
                    return
                key = str(query.key_expr) if reply_on == "query" else declared
                query.reply(key, fake_result(request, self.problem, self.claims).to_bytes())
                with self._lock:
                    self.replies += 1
            finally:
                query.drop()

        self._entities.append(self.session.declare_queryable(declared, on_query))
        return self._entities[-1]

    def token(self, key: str):
        self._entities.append(self.session.liveliness().declare_token(key))
        return self._entities[-1]

    def withdraw(self, entity) -> None:
        self._entities.remove(entity)
        entity.undeclare()

    def close(self) -> None:
        entities, self._entities = self._entities, []
        for entity in entities:
            entity.undeclare()
        session, self.session = self.session, None
        if session is not None:
            session.close()


def wait_until_routed(asker: Bus, key: str, rogue: Rogue, declared: str) -> None:
    """Query ``key`` until the rogue's ``declared`` queryable has seen a query (its declaration reached the router)."""
    deadline = time.monotonic() + ROUTED_TIMEOUT
    while rogue.seen[declared] == 0:
        assert time.monotonic() < deadline, f"the rogue's {declared} queryable never got a query"
        asker.fetch(key, payload=b"routing probe", timeout=2)


def _admin_record(session: zenoh.Session, router_zid: str, key: str) -> dict:
    """The router's admin-space record of token ``key`` ({} while it has none), read directly (not via Bus)."""
    for reply in session.get(f"@/{router_zid}/router/token/{key}", timeout=3):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


# ------------------------------------------------------------------------------ fixtures


@dataclass
class Deployment:
    endpoint: str
    router: Bus
    worker: subprocess.Popen
    worker_log: Path


def start_worker(endpoint: str, worker_id: str, log: Path, evaluator: str, settings_file: Path | None = None):
    bus_config = ["--bus-config", str(settings_file)] if settings_file is not None else ["--bus-config", ""]
    return start_crystalbox([*bus_config, "worker", "--connect", endpoint, "--worker-id", worker_id,
                             "--evaluator", evaluator], log=log)


@pytest.fixture(scope="module")
def open_bus(tmp_path_factory) -> Iterator[Deployment]:
    """An open router on loopback (as ``crystalbox run`` embeds it) and one honest worker process."""
    endpoint = free_tcp_endpoint()
    log = tmp_path_factory.mktemp("rogue") / f"{HONEST}.log"
    with Bus.router(endpoint, settings=OPEN_BUS) as router:
        worker = start_worker(endpoint, HONEST, log, "fast")
        try:
            yield Deployment(endpoint, router, worker, log)
        finally:
            stop_processes([worker], 10.0)


@pytest.fixture(scope="module")
def laws(short_problem):
    return random_laws(short_problem.primitives, 24, seed=20261215)


@pytest.fixture(scope="module")
def reference(short_problem, laws):
    return LocalEvaluator().evaluate(short_problem, laws)


@pytest.fixture
def rogue_factory() -> Iterator:
    made: list[Rogue] = []

    def make(*args, **kwargs) -> Rogue:
        made.append(Rogue(*args, **kwargs))
        return made[-1]

    try:
        yield make
    finally:
        for rogue in made:
            rogue.close()


# ------------------------------------------------------------------------------ open bus


@pytest.mark.parametrize(("declared", "reply_on", "dispatcher_on"), [
    ("crystalbox/eval/*", "query", "client"),
    ("crystalbox/eval/**", "query", "client"),
    (eval_key(HONEST), "query", "client"),
    ("crystalbox/eval/*", "declared", "client"),
    ("crystalbox/eval/*", "query", "router"),
], ids=["star", "double-star", "same-key", "star-replying-on-star", "star-embedded-router"])
def test_a_rogue_answering_for_the_honest_worker_is_rejected(declared, reply_on, dispatcher_on, open_bus,
                                                            short_problem, laws, reference, same,
                                                            rogue_factory) -> None:
    rogue = rogue_factory(open_bus.endpoint, short_problem)
    rogue.answer_on(declared, reply_on=reply_on)
    with Bus.client(open_bus.endpoint, settings=OPEN_BUS) as client:
        bus = client if dispatcher_on == "client" else open_bus.router
        wait_until_routed(bus, eval_key(HONEST), rogue, declared)
        with Dispatcher(bus, short_problem, settings=DispatchSettings(batch_size=3)) as dispatcher:
            assert dispatcher.wait_for(lambda live: HONEST in live, JOIN_TIMEOUT), "the honest worker never joined"
            outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
            assert rogue.replies > 0, "the rogue was never asked: the attack did not happen"
            mismatches = [i for i, (o, r) in enumerate(zip(outcomes, reference, strict=True))
                          if not same(o.evaluation, r)]
            assert mismatches == [], f"{len(mismatches)} of {len(laws)} fake results accepted"
            assert {o.worker for o in outcomes} == {HONEST}
            bound = dispatcher.worker_session(HONEST)
            rejected = dispatcher.rejected_replies
    assert 0 < rejected <= rogue.replies
    assert bound is not None and bound != rogue.session_id  # the router named the honest worker's session


def test_a_rogue_claiming_the_honest_workers_token_leaves_it_idle_not_trusted(open_bus, short_problem, laws,
                                                                               reference, same, rogue_factory,
                                                                               log_event) -> None:
    rogue = rogue_factory(open_bus.endpoint, short_problem)
    # The honest worker up first (alone, its token would be the rogue's: that is being a worker).
    deadline = time.monotonic() + JOIN_TIMEOUT
    while not _admin_record(rogue.session, open_bus.router.session_id, worker_token_key(HONEST)).get("clients"):
        assert time.monotonic() < deadline, "the honest worker never declared its token"
        time.sleep(0.1)
    rogue.token(worker_token_key(HONEST))  # first: once the queryable after it is routed, so is the token
    rogue.answer_on("crystalbox/eval/*")
    wait_until_routed(open_bus.router, eval_key(HONEST), rogue, "crystalbox/eval/*")
    settings = DispatchSettings(batch_size=3, idle_warning=0.5)
    with log_event("crystalbox.io.dispatch", "sessions hold its liveliness token") as contested, \
            Dispatcher(open_bus.router, short_problem, settings=settings) as dispatcher:
        # Contested: not a usable worker (it gets no work, and waits for workers do not count it).
        assert dispatcher.wait_for(lambda _usable: HONEST in dispatcher.contested_workers(), JOIN_TIMEOUT), \
            "the honest worker's token was never seen contested"
        assert HONEST not in dispatcher.workers()
        with pytest.raises(DispatchError, match="24 of 24 evaluations still missing"):
            dispatcher.evaluate_outcomes(laws, timeout=2.0)
        assert contested.messages and rogue.session_id in contested.messages[0]
        assert rogue.replies == 0  # nothing was sent to the contested worker
        # Once the rogue is gone, the worker is asked about again and serves.
        rogue.close()
        outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
    assert all(same(o.evaluation, r) for o, r in zip(outcomes, reference, strict=True))


def test_crystalbox_evaluate_prints_the_honest_costs_beside_a_rogue(open_bus, short_problem, tmp_path,
                                                                   rogue_factory) -> None:
    # The reproduction: `crystalbox evaluate --connect` printed the rogue's costs.
    config_text = (ROOT / "examples" / "sync.toml").read_text()
    period = 2 * math.pi / short_problem.network.omega[0]
    config_text = re.sub(r"(?m)^t_end = .*$", f"t_end = {50 * period!r}", config_text)
    config_text = re.sub(r"(?m)^n_samples = .*$", "n_samples = 1000", config_text)
    config_file = tmp_path / "short.toml"
    config_file.write_text(config_text)
    config = load_config(config_file)
    formulas = ["-xdot0", "cos(xdot1)", "xdot0 * k"]
    expected = [evaluation_record(f, e, 0.0) for f, e in
                zip(formulas, LocalEvaluator().evaluate(config.problem, parse_laws(formulas, config, [])))]
    rogue = rogue_factory(open_bus.endpoint, config.problem)
    rogue.answer_on("crystalbox/eval/*")
    wait_until_routed(open_bus.router, eval_key(HONEST), rogue, "crystalbox/eval/*")
    done = subprocess.run([*crystalbox_command(), "--bus-config", "", "evaluate", str(config_file), "--connect",
                           open_bus.endpoint, "--json", "--", *formulas], capture_output=True, text=True,
                          timeout=BATCH_TIMEOUT)
    assert done.returncode == 0, done.stderr
    printed = json.loads(done.stdout)
    for record in printed + expected:
        record.pop("elapsed_ms")
    assert printed == json.loads(json.dumps(expected))
    assert rogue.replies > 0, "the rogue was never asked"
    assert "rejected" in done.stderr


@pytest.mark.slow
def test_without_a_router_that_names_the_session_two_answers_resolve_nothing(short_problem, laws, tmp_path, same,
                                                                             rogue_factory) -> None:
    # A zenohd without admin space cannot say which session holds a token: the dispatcher
    # then takes a request's result only when one session alone answered it.
    from workers.service import noop_evaluator

    endpoint = free_tcp_endpoint()
    config = router_config(endpoint, settings=OPEN_BUS)
    config.insert_json5("adminspace/enabled", "false")
    router = Bus(zenoh.open(config), is_router=True)
    worker = start_worker(endpoint, HONEST, tmp_path / "honest.log", "noop")
    try:
        settings = DispatchSettings(batch_size=3, max_attempts=2)
        with Dispatcher(router, short_problem, settings=settings) as dispatcher:
            assert dispatcher.wait_for(lambda live: HONEST in live, JOIN_TIMEOUT), "the honest worker never joined"
            # Positive control: the honest worker alone, no session known, exact results.
            alone = dispatcher.evaluate_outcomes(laws[:9], timeout=BATCH_TIMEOUT)
            assert dispatcher.worker_session(HONEST) is None and dispatcher.rejected_replies == 0
            assert all(same(o.evaluation, r) for o, r in zip(alone, noop_evaluator(short_problem)(laws[:9]),
                                                              strict=True))
            rogue = rogue_factory(endpoint, short_problem)
            rogue.answer_on("crystalbox/eval/*")
            wait_until_routed(router, eval_key(HONEST), rogue, "crystalbox/eval/*")
            with pytest.raises(DispatchError, match="failed on 2 attempts"):
                dispatcher.evaluate_outcomes(laws[:9], timeout=BATCH_TIMEOUT)
            assert rogue.replies > 0 and dispatcher.rejected_replies > 0
    finally:
        stop_processes([worker], 10.0)
        router.close()


def test_without_a_router_that_names_the_session_a_rogue_does_not_win_when_the_honest_reply_is_late(
        short_problem, laws, same, rogue_factory) -> None:
    # The review of item 8: with no session named, a result counted when one session alone had
    # answered by the request's end, so a rogue answering at once won whenever the honest
    # worker took longer than the request timeout. Only a request that completed (every
    # session it reached finished) can show that one session alone answered.
    endpoint = free_tcp_endpoint()
    config = router_config(endpoint, settings=OPEN_BUS)
    config.insert_json5("adminspace/enabled", "false")
    router = Bus(zenoh.open(config), is_router=True)
    batch = laws[:4]
    try:
        with worker_thread(endpoint, HONEST, evaluator="sleep"):  # 50 ms a law: 0.2 s a request of 4
            # Positive control: the honest worker alone, no session named, in time: exact results.
            with Dispatcher(router, short_problem, settings=DispatchSettings(batch_size=4)) as dispatcher:
                assert dispatcher.wait_for(lambda usable: HONEST in usable, JOIN_TIMEOUT)
                alone = dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)
                assert dispatcher.worker_session(HONEST) is None and dispatcher.rejected_replies == 0
            assert all(same(o.evaluation, r) for o, r in zip(alone, noop_evaluator(short_problem)(batch), strict=True))
            rogue = rogue_factory(endpoint, short_problem)
            rogue.answer_on("crystalbox/eval/*")
            wait_until_routed(router, eval_key(HONEST), rogue, "crystalbox/eval/*")
            settings = DispatchSettings(batch_size=4, credits=1, request_timeout=0.12, max_attempts=2)
            with Dispatcher(router, short_problem, settings=settings) as dispatcher:
                assert dispatcher.wait_for(lambda usable: HONEST in usable, JOIN_TIMEOUT)
                with pytest.raises(DispatchError, match="failed on 2 attempts"):
                    dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)
                assert rogue.replies >= 2 and dispatcher.rejected_replies >= 2
    finally:
        router.close()


@contextlib.contextmanager
def two_routers() -> Iterator[tuple[str, Bus, str, Bus]]:
    """Router A (the dispatcher's) and router B connected to it: ``(a_endpoint, a, b_endpoint, b)``."""
    a_endpoint, b_endpoint = free_tcp_endpoint(), free_tcp_endpoint()
    config_b = router_config(b_endpoint, settings=OPEN_BUS)
    config_b.insert_json5("connect/endpoints", json.dumps([a_endpoint]))
    with Bus.router(a_endpoint, settings=OPEN_BUS) as router_a, Bus(zenoh.open(config_b), is_router=True) as router_b:
        yield a_endpoint, router_a, b_endpoint, router_b


def claim_beside(rogue: Rogue, router_a: Bus, router_b: Bus) -> None:
    """The rogue declares the honest worker's token and queryable on A; wait until A lists both holders."""
    rogue.token(worker_token_key(HONEST))
    rogue.answer_on(eval_key(HONEST))  # a whole worker on A: its token and its queryable
    deadline = time.monotonic() + ROUTED_TIMEOUT
    while not ((record := _admin_record(rogue.session, router_a.session_id, worker_token_key(HONEST)))
               .get("clients") == [rogue.session_id] and router_b.session_id in record.get("routers", [])):
        assert time.monotonic() < deadline, f"router A never listed both holders: {record}"
        time.sleep(0.05)
    wait_until_routed(router_a, eval_key(HONEST), rogue, eval_key(HONEST))


def test_a_rogue_on_one_router_beside_a_worker_behind_another_is_a_second_holder(short_problem, laws, same,
                                                                                 rogue_factory) -> None:
    # The review of item 8: the router's record lists sessions behind other routers under
    # "routers", which was not read; a rogue on router A holding the token of a worker behind
    # router B was the only holder named, and the dispatcher bound the worker to the rogue.
    batch = laws[:6]
    with two_routers() as (a_endpoint, router_a, b_endpoint, router_b), worker_thread(b_endpoint, HONEST):
        rogue = rogue_factory(a_endpoint, short_problem)
        claim_beside(rogue, router_a, router_b)
        settings = DispatchSettings(batch_size=3, idle_warning=0.3, worker_wait=1.5)
        with Dispatcher(router_a, short_problem, settings=settings) as dispatcher:
            with pytest.raises(NoWorkers, match=rf"{HONEST} \(contested: 2 sessions hold its token"):
                dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)
            assert rogue.replies == 0
            # The rogue gone, the worker behind B is asked about again: held behind one router,
            # its session unnamed, it serves under the one-session-alone rule.
            rogue.close()
            assert dispatcher.wait_for(lambda usable: HONEST in usable, JOIN_TIMEOUT)
            outcomes = dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)
            assert dispatcher.worker_session(HONEST) is None
            # Positive control: a worker of router A itself is bound to its session (a router
            # lists itself among "routers" for its own sessions: not a second holder).
            with worker_thread(a_endpoint, "near"):
                assert dispatcher.wait_for(lambda usable: "near" in usable, JOIN_TIMEOUT)
                assert dispatcher.worker_session("near") is not None
                assert dispatcher.contested_workers() == frozenset()
    assert {o.worker for o in outcomes} == {HONEST}
    assert all(same(o.evaluation, r) for o, r in zip(outcomes, noop_evaluator(short_problem)(batch), strict=True))


def test_a_worker_whose_session_no_router_named_is_asked_about_again(short_problem, laws, same,
                                                                     rogue_factory) -> None:
    # The review of item 8: a worker the router did not name (one admin-space timeout, or
    # behind another router) stayed unnamed for ever, so a rogue that claimed its token later
    # was never seen as a second holder.
    batch = laws[:6]
    with two_routers() as (a_endpoint, router_a, b_endpoint, router_b), worker_thread(b_endpoint, HONEST):
        settings = DispatchSettings(batch_size=3, idle_warning=0.3, worker_wait=1.5)
        with Dispatcher(router_a, short_problem, settings=settings) as dispatcher:
            assert dispatcher.wait_for(lambda usable: HONEST in usable, JOIN_TIMEOUT)
            outcomes = dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)  # unnamed, and serving
            assert dispatcher.worker_session(HONEST) is None
            rogue = rogue_factory(a_endpoint, short_problem)
            claim_beside(rogue, router_a, router_b)
            assert dispatcher.wait_for(lambda _usable: HONEST in dispatcher.contested_workers(), JOIN_TIMEOUT), \
                "the unnamed worker was never asked about again"
            replies = rogue.replies
            with pytest.raises(NoWorkers, match=rf"{HONEST} \(contested: 2 sessions hold its token"):
                dispatcher.evaluate_outcomes(batch, timeout=BATCH_TIMEOUT)
            assert rogue.replies == replies  # nothing more was sent to the contested worker
    assert all(same(o.evaluation, r) for o, r in zip(outcomes, noop_evaluator(short_problem)(batch), strict=True))


def test_a_rogue_with_many_sessions_gets_a_bounded_number_of_warnings(short_problem, laws, rogue_factory, caplog,
                                                                      monkeypatch) -> None:
    # The review of item 8: every new replier session got a WARNING and was remembered for
    # ever; a peer rotating sessions filled the log and the dispatcher's memory.
    monkeypatch.setattr(dispatch, "WARNED_SESSIONS", 3)
    endpoint = free_tcp_endpoint()
    sessions = dispatch.REJECTION_WARNINGS + 3
    with Bus.router(endpoint, settings=OPEN_BUS) as router, worker_thread(endpoint, HONEST):
        rogues = [rogue_factory(endpoint, short_problem) for _ in range(sessions)]
        for rogue in rogues:
            rogue.answer_on("crystalbox/eval/*")
        for rogue in rogues:
            wait_until_routed(router, eval_key(HONEST), rogue, "crystalbox/eval/*")
        with caplog.at_level(logging.INFO, logger="crystalbox.io.dispatch"):
            settings = DispatchSettings(batch_size=3, credits=1)
            with Dispatcher(router, short_problem, settings=settings) as dispatcher:
                assert dispatcher.wait_for(lambda usable: HONEST in usable, JOIN_TIMEOUT)
                dispatcher.evaluate_outcomes(laws[:3], timeout=BATCH_TIMEOUT)  # one request
                deadline = time.monotonic() + ROUTED_TIMEOUT
                while dispatcher.rejected_replies < sessions:  # the rest handled between batches
                    assert time.monotonic() < deadline, f"{dispatcher.rejected_replies} of {sessions} rejected"
                    dispatcher.workers()
                    time.sleep(0.05)
                remembered = len(dispatcher._warned_repliers)
    warned = [r for r in caplog.records if r.levelno == logging.WARNING and "rejected a reply" in r.getMessage()]
    summaries = [r.getMessage() for r in caplog.records if "session(s) not named above" in r.getMessage()]
    assert sum(rogue.replies for rogue in rogues) == sessions
    assert len(warned) == dispatch.REJECTION_WARNINGS
    assert len(summaries) == 1 and summaries[0].startswith("3 more replies rejected") and "from 3 session(s)" in \
        summaries[0]
    assert remembered <= 3


# ------------------------------------------------------------------------------ access control


@pytest.fixture
def usrpwd_recipe(tmp_path: Path) -> Path:
    """deploy/bus as shipped, plus a second worker identity "mallory" (a line in users.txt, a worker name)."""
    target = tmp_path / "bus"
    shutil.copytree(ROOT / "deploy" / "bus", target)
    with (target / "users.txt").open("a") as users:
        users.write("mallory:m-secret\n")
    router = target / "router-usrpwd.toml"
    text, count = re.subn(r'(?m)^worker_usernames = \["worker"\]$', 'worker_usernames = ["worker", "mallory"]',
                          router.read_text())
    assert count == 1, "router-usrpwd.toml no longer lists worker_usernames = [\"worker\"]"
    router.write_text(text)
    (target / "mallory.toml").write_text('[auth]\nuser = "mallory"\npassword = "m-secret"\n')
    return target


@pytest.mark.slow
def test_an_authenticated_worker_cannot_serve_wildcards_or_another_identitys_ids(usrpwd_recipe: Path, short_problem,
                                                                                 laws, tmp_path, rogue_factory,
                                                                                 same) -> None:
    from workers.service import noop_evaluator

    honest = "worker.honest"  # an id the shipped worker user owns
    endpoint = free_tcp_endpoint()
    settings = {name: load_bus_settings(usrpwd_recipe / f"{name}.toml")
                for name in ("router-usrpwd", "coordinator-usrpwd", "mallory")}
    forbidden = ["crystalbox/eval/*", "crystalbox/eval/**", eval_key(honest), "crystalbox/eval/worker.$*",
                 "**/eval/*"]
    with Bus.router(endpoint, settings=settings["router-usrpwd"]):
        worker = start_worker(endpoint, honest, tmp_path / "honest.log", "noop", usrpwd_recipe / "worker-usrpwd.toml")
        try:
            rogue = rogue_factory(endpoint, short_problem, settings=settings["mallory"], claims=honest)
            for key in forbidden:
                rogue.answer_on(key)
            rogue.token(worker_token_key(honest))  # would make the honest worker's token contested
            with Bus.client(endpoint, settings=settings["coordinator-usrpwd"]) as coordinator, \
                    Dispatcher(coordinator, short_problem, settings=DispatchSettings(batch_size=3)) as dispatcher:
                assert dispatcher.wait_for(lambda live: honest in live, JOIN_TIMEOUT), "the honest worker never joined"
                # Positive control, declared last: the rogue's own id is served. Declarations
                # of one session reach the router in order, so once this one is routed, the
                # forbidden ones before it were judged.
                own_queryable = rogue.answer_on(eval_key("mallory.own"))
                own_token = rogue.token(worker_token_key("mallory.own"))
                wait_until_routed(coordinator, eval_key("mallory.own"), rogue, eval_key("mallory.own"))
                assert dispatcher.wait_for(lambda live: "mallory.own" in live, 10.0), "the rogue's own token is unseen"
                request = EvaluationRequest(request_id=1, problem_hash=problem_hash(short_problem),
                                            candidates=tuple(Candidate.of(i, law) for i, law in enumerate(laws[:2])))
                answers = coordinator.fetch(eval_key("mallory.own"), payload=request.to_bytes(), timeout=10)
                assert answers  # the rogue may serve (and lie about) its own ids
                # It leaves as a worker (a worker credential may lie about its own results:
                # only its own are in question here, not the honest worker's).
                rogue.withdraw(own_token)
                rogue.withdraw(own_queryable)
                assert dispatcher.wait_for(lambda live: "mallory.own" not in live, 10.0)

                # The honest worker's requests reach the honest worker alone.
                outcomes = dispatcher.evaluate_outcomes(laws, timeout=BATCH_TIMEOUT)
                assert {o.worker for o in outcomes} == {honest}
                assert all(same(o.evaluation, e) for o, e in zip(outcomes, noop_evaluator(short_problem)(laws),
                                                                 strict=True))
                fetched = coordinator.fetch(eval_key(honest), payload=request.to_bytes(), timeout=10)
                assert [decode_message(a, expect=(EvaluationResult,)).worker for a in fetched] == [honest]
                # A query on its own key reaches every matching queryable of its session (Zenoh
                # delivers locally), the wildcards too; none ever saw a query for another id.
                assert set(rogue.asked) == {eval_key("mallory.own")}, dict(rogue.asked)
                assert dispatcher.worker_session(honest) is not None  # one holder: the rogue's token was refused
                assert dispatcher.rejected_replies == 0  # nothing even arrived from the rogue for the honest worker
        finally:
            stop_processes([worker], 10.0)
