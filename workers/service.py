"""The worker process: serve evaluation requests from the bus until told to stop.

One worker process is single-threaded: Zenoh's callback only queues each query, and
the main thread decodes, fetches the problem (once per hash, from whoever dispatches
it, then cached), evaluates and replies. A malformed request, one of an unknown
protocol version, an unknown problem or an invalid law gets an :class:`ErrorReply` and
a log line, and the worker keeps serving. SIGTERM or Ctrl-C withdraws the liveliness
token first, finishes the request in hand, drops the queued ones and closes the session.

Started as ``crystalbox worker --connect tcp/127.0.0.1:7447 [--procs N] [--namespace NS]``
(``crystalbox --bus-config FILE worker ...`` for TLS or user/password; the default is the
file named by ``$CRYSTALBOX_BUS_CONFIG``); a worker waiting for its router logs every 10 s.
"""

from __future__ import annotations

import collections
import logging
import os
import queue
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence

from crystalbox import Evaluation, Problem
from crystalbox.io.bus import (
    BUS_CONFIG_ENV,
    OPEN_BUS,
    WORKER_LEASE_MS,
    Bus,
    BusConnectError,
    BusSettings,
    Incoming,
    bus_settings_from_env,
)
from crystalbox.errors import ProtocolError
from crystalbox.evaluation import costs_of
from crystalbox.io.keys import check_worker_id, eval_key, problem_key, worker_token_key
from crystalbox.io.processes import start_crystalbox, stop_processes
from crystalbox.io.protocol import (
    CandidateResult,
    ErrorCode,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    UnknownVersion,
)

from .local import fast_evaluator

logger = logging.getLogger(__name__)

FETCH_TIMEOUT = 5.0
UNKNOWN_PROBLEM_RETRY = 2.0  # seconds before a hash that could not be fetched is asked for again
CACHED_PROBLEMS = 8

Evaluator = Callable[[Sequence], list[Evaluation]]


def default_worker_id() -> str:
    """``<host>-<pid>-<random>``, restricted to key-safe characters."""
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(3)}"


def noop_evaluator(problem: Problem) -> Evaluator:
    """Scores every law as unmeasured without simulating: for bus benchmarks only."""
    size = problem.network.size

    def evaluate(laws: Sequence) -> list[Evaluation]:
        nan = (float("nan"),) * size
        return [Evaluation(law=law, omega=nan, amplitude=nan, costs=costs_of(problem, law, None), flags=(),
                           penalty=None, penalty_message=None, steps=0, rhs_calls=0) for law in laws]

    return evaluate


SLEEP_PER_LAW = 0.05


def sleep_evaluator(problem: Problem) -> Evaluator:
    """As :func:`noop_evaluator`, after sleeping :data:`SLEEP_PER_LAW` s per law: a synthetic
    50 ms evaluation that takes no CPU, for benchmarks of many workers on few cores."""
    score = noop_evaluator(problem)

    def evaluate(laws: Sequence) -> list[Evaluation]:
        time.sleep(SLEEP_PER_LAW * len(laws))
        return score(laws)

    return evaluate


EVALUATORS: dict[str, Callable[[Problem], Evaluator]] = {
    "fast": fast_evaluator, "noop": noop_evaluator, "sleep": sleep_evaluator,
}


class ProblemCache:
    """Problems (and their evaluators) by hash, fetched on first use; bounded, LRU."""

    def __init__(self, fetch: Callable[[str], list[bytes]], make_evaluator: Callable[[Problem], Evaluator]) -> None:
        self._fetch = fetch
        self._make = make_evaluator
        self._entries: collections.OrderedDict[str, tuple[Problem, Evaluator]] = collections.OrderedDict()
        self._failed: dict[str, float] = {}

    def get(self, problem_hash: str) -> tuple[Problem, Evaluator] | None:
        """The problem and its evaluator, or None if nobody serves a valid one."""
        if problem_hash in self._entries:
            self._entries.move_to_end(problem_hash)
            return self._entries[problem_hash]
        if self._failed.get(problem_hash, 0.0) > time.monotonic():
            return None
        for payload in self._fetch(problem_hash):
            try:
                announcement = ProblemAnnouncement.from_bytes(payload)
            except ProtocolError as error:
                logger.warning("ignoring an invalid announcement of problem %s: %s", problem_hash[:12], error)
                continue
            if announcement.problem_hash != problem_hash:
                logger.warning("ignoring an announcement of %s asked for %s", announcement.problem_hash[:12],
                               problem_hash[:12])
                continue
            entry = (announcement.problem, self._make(announcement.problem))
            self._entries[problem_hash] = entry
            while len(self._entries) > CACHED_PROBLEMS:
                self._entries.popitem(last=False)
            logger.info("fetched problem %s (%s)", problem_hash[:12], announcement.problem.name)
            return entry
        self._failed = {h: t for h, t in self._failed.items() if t > time.monotonic()}
        self._failed[problem_hash] = time.monotonic() + UNKNOWN_PROBLEM_RETRY
        return None


def handle_request(payload: bytes | None, *, worker: str, problems: ProblemCache) -> bytes:
    """Answer one request payload: an :class:`EvaluationResult` or an :class:`ErrorReply` (bytes).

    Never raises for anything in the payload.
    """
    started = time.perf_counter()

    def refuse(request_id: int, code: ErrorCode, message: str) -> bytes:
        logger.warning("refusing request %s: %s: %s", request_id, code.value, message)
        return ErrorReply(request_id=request_id, worker=worker, code=code, message=message).to_bytes()

    try:
        request = EvaluationRequest.from_bytes(payload if payload is not None else b"")
    except UnknownVersion as error:
        return refuse(-1, ErrorCode.UNKNOWN_VERSION, str(error))
    except ProtocolError as error:
        return refuse(-1, ErrorCode.MALFORMED, str(error))
    entry = problems.get(request.problem_hash)
    if entry is None:
        return refuse(request.request_id, ErrorCode.UNKNOWN_PROBLEM,
                      f"nobody serves problem {request.problem_hash} at its key")
    problem, evaluate = entry
    try:
        laws = request.laws(problem)
    except ProtocolError as error:
        return refuse(request.request_id, ErrorCode.INVALID_LAW, str(error))
    try:
        evaluations = evaluate(laws)
    except Exception as error:  # an evaluator bug: answer, log the trace, keep serving
        logger.exception("evaluating request %s failed", request.request_id)
        return refuse(request.request_id, ErrorCode.INTERNAL, f"{type(error).__name__}: {error}")
    results = tuple(CandidateResult.of(c.task_id, e) for c, e in zip(request.candidates, evaluations, strict=True))
    return EvaluationResult(
        request_id=request.request_id, problem_hash=request.problem_hash, worker=worker,
        duration=time.perf_counter() - started, results=results,
    ).to_bytes()


_STOP = object()


def run_worker(connect: str, *, namespace: str = "", worker_id: str | None = None,
               evaluator: str = "fast", stop: threading.Event | None = None,
               settings: BusSettings | None = None) -> None:
    """Serve evaluation requests on the bus at ``connect`` until ``stop`` is set (or SIGTERM/SIGINT).

    Parameters
    ----------
    connect
        The router's endpoint, e.g. ``tcp/127.0.0.1:7447``.
    namespace
        Key prefix shared with the dispatchers this worker serves.
    worker_id
        Key-safe id; default ``<host>-<pid>-<random>``.
    evaluator
        ``"fast"`` (the compiled kernel) or ``"noop"`` (benchmarks of the bus alone).
    stop
        Set it to end the loop; signal handlers set it too when run in the main thread.
        Set while the router is still awaited, the worker returns without serving.
    settings
        Bus authentication (:class:`~crystalbox.io.bus.BusSettings`); None reads ``$CRYSTALBOX_BUS_CONFIG``.
    """
    settings = bus_settings_from_env() if settings is None else settings
    worker = check_worker_id(worker_id or default_worker_id())
    stop = stop or threading.Event()
    inbox: queue.Queue = queue.Queue()
    if evaluator == "fast":
        from .fast import warm_up

        warm_up()
    make_evaluator = EVALUATORS[evaluator]

    def on_signal(signum: int, _frame: object) -> None:
        logger.info("worker %s: signal %d, stopping", worker, signum)
        stop.set()
        inbox.put(_STOP)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
    try:
        bus = Bus.client(connect, lease_ms=WORKER_LEASE_MS, settings=settings, give_up=stop)
    except BusConnectError:
        if not stop.is_set():
            raise
        logger.info("worker %s: stopped before its router at %s answered", worker, connect)
        return
    with bus:
        problems = ProblemCache(lambda h: bus.fetch(problem_key(h, namespace), timeout=FETCH_TIMEOUT), make_evaluator)
        # The queryable first: a dispatcher that sees the token can send at once.
        queryable = bus.serve_inbox(eval_key(worker, namespace), inbox)
        token = bus.declare_token(worker_token_key(worker, namespace))
        logger.info("worker %s serving %s", worker, eval_key(worker, namespace))
        try:
            while not stop.is_set():
                try:
                    item = inbox.get(timeout=0.5)  # wakes to re-check ``stop`` if set from another thread
                except queue.Empty:
                    continue
                if item is _STOP:
                    break
                incoming: Incoming = item
                try:
                    incoming.reply(handle_request(incoming.payload, worker=worker, problems=problems))
                except Exception:  # a reply that cannot be sent must not end the worker
                    logger.exception("worker %s: replying failed", worker)
                    incoming.finish()
        finally:
            token.close()
            queryable.close()
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                if item is not _STOP:
                    item.finish()
            logger.info("worker %s stopped", worker)


def run_workers(connect: str, *, procs: int = 1, namespace: str = "", evaluator: str = "fast",
                settings: BusSettings | None = None) -> int:
    """Run ``procs`` worker processes (each its own session, token and queryable) until stopped.

    ``procs == 1`` runs in this process. Otherwise children are started as ``crystalbox
    worker --procs 1`` (:func:`~crystalbox.io.processes.start_crystalbox`), and SIGTERM/SIGINT is passed on to them; returns the worst exit code.
    ``settings`` None reads ``$CRYSTALBOX_BUS_CONFIG``; children get the settings' file
    through that variable.

    Raises
    ------
    ValueError
        If ``procs < 1``, or ``settings`` were built in code (no file to hand to the children).
    """
    if procs < 1:
        raise ValueError(f"--procs must be >= 1, got {procs}")
    settings = bus_settings_from_env() if settings is None else settings
    if procs == 1:
        run_worker(connect, namespace=namespace, evaluator=evaluator, settings=settings)
        return 0
    if settings.source is None and settings != OPEN_BUS:
        raise ValueError("worker processes need bus settings read from a file (load_bus_settings)")
    # Each child is one `crystalbox worker --procs 1`, with the settings' file handed over by name.
    arguments = ["worker", "--connect", connect, "--procs", "1", "--namespace", namespace, "--evaluator", evaluator]
    children = []
    try:
        for _ in range(procs):
            children.append(start_crystalbox(arguments, environment={BUS_CONFIG_ENV: settings.source or ""}))
    except BaseException:
        stop_processes(children, 10.0)
        raise
    stopping = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stopping.set()
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return max(abs(child.wait()) for child in children)
    finally:
        stop_processes(children, 10.0)
