"""The worker process: serve evaluation requests from the bus until told to stop.

One worker process evaluates one request at a time. Zenoh's callback only queues each
query; the main thread takes them in turn and hands each to the evaluation thread,
which decodes it, fetches the problem (once per hash, from whoever dispatches it, then
cached), evaluates and answers, while the main thread stays free for signals. A
malformed request, one of an unknown protocol version, an unknown problem, a problem
that is invalid or beyond the worker's limits (:class:`~crystalbox.io.limits.WorkerLimits`)
or an invalid law gets an :class:`ErrorReply` and a log line, and the worker keeps serving.

SIGTERM or Ctrl-C withdraws the liveliness token first, gives the request in hand
:data:`STOP_GRACE` seconds to finish (a second signal cuts that short), then abandons it
unanswered (the dispatcher sends it elsewhere), drops the queued ones and closes the
session: a worker stops within seconds even in the middle of a long evaluation.

Started as ``crystalbox worker --connect tcp/127.0.0.1:7447 [--procs N] [--namespace NS]``
(``crystalbox --bus-config FILE worker ...`` for TLS or user/password; the default is the
file named by ``$CRYSTALBOX_BUS_CONFIG``); a worker waiting for its router logs every 10 s.
With ``--procs N`` a :class:`~crystalbox.io.processes.Supervisor` keeps N worker processes
running, restarting any that dies.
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
import typing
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
from crystalbox.errors import CrystalboxError, ProtocolError
from crystalbox.evaluation import costs_of
from crystalbox.terminal import printable
from crystalbox.io.keys import check_worker_id, eval_key, is_owned_by, problem_key, worker_id_of, worker_token_key
from crystalbox.io.limits import LimitExceeded, WorkerLimits
from crystalbox.io.processes import RestartPolicy, Supervisor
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
REJECTED_PROBLEMS = 64  # refusals remembered by hash: a problem is its content, so a refusal stands
STOP_GRACE = 3.0  # seconds the request in hand may still take after SIGTERM

Evaluator = Callable[[Sequence], list[Evaluation]]


def default_worker_id() -> str:
    """``<host>-<pid>-<random>``, restricted to key-safe characters."""
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}-{secrets.token_hex(3)}"


def worker_id_for(settings: BusSettings, worker_id: str | None = None) -> str:
    """The id this worker serves under: ``worker_id``, or one its identity owns.

    Under a router's access control a worker identity (its user name) may serve only the
    ids it owns (``<user>`` and ``<user>.<anything>``), so with credentials the default is
    ``<user>.<host>-<pid>-<random>``; an explicit id the identity does not own is served
    but warned about, since such a router drops its queryable and token.
    """
    identity = settings.worker_identity
    if worker_id is not None:
        worker = check_worker_id(worker_id)
        if identity is not None and not is_owned_by(worker, identity):
            logger.warning("worker id %s is not one that user %s owns (%s or %s.<anything>): a router with "
                           "access control will not route requests to it", worker, identity, identity, identity)
        return worker
    local = default_worker_id()
    if identity is None:
        return local
    try:
        return worker_id_of(identity, local)
    except ProtocolError as error:
        logger.warning("user name %r cannot prefix a worker id (%s): serving as %s", identity, error, local)
        return local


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


class ProblemUnavailable(CrystalboxError):
    """The problem a request names cannot be evaluated here; ``code`` and ``message`` are the reply's."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class ProblemCache:
    """Problems (and their evaluators) by hash, fetched on first use, checked against the worker's limits; LRU.

    Parameters
    ----------
    fetch
        ``hash -> payloads`` of whoever answers at the problem's key.
    make_evaluator
        Builds the evaluator of an accepted problem.
    limits
        What this worker accepts (:class:`~crystalbox.io.limits.WorkerLimits`).
    """

    def __init__(self, fetch: Callable[[str], list[bytes]], make_evaluator: Callable[[Problem], Evaluator],
                 limits: WorkerLimits = WorkerLimits()) -> None:
        self._fetch = fetch
        self._make = make_evaluator
        self.limits = limits
        self._entries: collections.OrderedDict[str, tuple[Problem, Evaluator]] = collections.OrderedDict()
        self._rejected: collections.OrderedDict[str, str] = collections.OrderedDict()
        self._failed: dict[str, tuple[float, ErrorCode, str]] = {}

    def get(self, problem_hash: str) -> tuple[Problem, Evaluator]:
        """The problem and its evaluator.

        Raises
        ------
        ProblemUnavailable
            ``UNKNOWN_PROBLEM`` if nobody serves it (asked again after
            :data:`UNKNOWN_PROBLEM_RETRY` s), ``PROBLEM_REJECTED`` if what is served is
            invalid or beyond the limits (the message names the field, its value and the limit).
        """
        if problem_hash in self._entries:
            self._entries.move_to_end(problem_hash)
            return self._entries[problem_hash]
        if problem_hash in self._rejected:
            raise ProblemUnavailable(ErrorCode.PROBLEM_REJECTED, self._rejected[problem_hash])
        until, code, message = self._failed.get(problem_hash, (0.0, ErrorCode.UNKNOWN_PROBLEM, ""))
        if until > time.monotonic():
            raise ProblemUnavailable(code, message)
        invalid: list[str] = []
        for payload in self._fetch(problem_hash):
            try:
                announcement = ProblemAnnouncement.from_bytes(payload)
            except ProtocolError as error:
                logger.warning("ignoring an invalid announcement of problem %s: %s", problem_hash[:12], error)
                invalid.append(str(error))
                continue
            if announcement.problem_hash != problem_hash:
                logger.warning("ignoring an announcement of %s asked for %s", announcement.problem_hash[:12],
                               problem_hash[:12])
                continue
            return self._admit(problem_hash, announcement.problem)
        if invalid:
            code, message = ErrorCode.PROBLEM_REJECTED, f"announced problem {problem_hash[:12]} refused: {invalid[0]}"
        else:
            code, message = ErrorCode.UNKNOWN_PROBLEM, f"nobody serves problem {problem_hash} at its key"
        self._failed = {h: entry for h, entry in self._failed.items() if entry[0] > time.monotonic()}
        self._failed[problem_hash] = (time.monotonic() + UNKNOWN_PROBLEM_RETRY, code, message)
        raise ProblemUnavailable(code, message)

    def _admit(self, problem_hash: str, problem: Problem) -> tuple[Problem, Evaluator]:
        named = f"problem {problem_hash[:12]} ({printable(problem.name, max_chars=60)})"
        try:
            self.limits.check(problem)  # before anything of the problem's size is allocated
            entry = (problem, self._make(problem))
        except LimitExceeded as error:
            self._reject(problem_hash, f"{named}: {error}")
        except MemoryError:
            self._reject(problem_hash, f"{named} needs more memory than this host can allocate; lower its limits "
                         "(crystalbox worker --max-memory)")
        self._entries[problem_hash] = entry
        while len(self._entries) > CACHED_PROBLEMS:
            self._entries.popitem(last=False)
        logger.info("fetched %s", named)
        return entry

    def _reject(self, problem_hash: str, message: str) -> typing.NoReturn:
        logger.warning("rejecting %s", message)
        self._rejected[problem_hash] = message
        while len(self._rejected) > REJECTED_PROBLEMS:
            self._rejected.popitem(last=False)
        raise ProblemUnavailable(ErrorCode.PROBLEM_REJECTED, message)


def handle_request(payload: bytes | None, *, worker: str, problems: ProblemCache) -> bytes:
    """Answer one request payload: an :class:`EvaluationResult` or an :class:`ErrorReply` (bytes).

    Never raises for anything in the payload or the problem it names: a bug or exhausted
    memory while evaluating is an ``INTERNAL`` error reply (and a trace in the log).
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
    try:
        try:
            problem, evaluate = problems.get(request.problem_hash)
        except ProblemUnavailable as error:
            return refuse(request.request_id, error.code, error.message)
        try:
            laws = request.laws(problem, problems.limits.tree_limits(problem.limits))
        except ProtocolError as error:
            return refuse(request.request_id, ErrorCode.INVALID_LAW, str(error))
        evaluations = evaluate(laws)
        results = tuple(CandidateResult.of(c.task_id, e)
                        for c, e in zip(request.candidates, evaluations, strict=True))
        return EvaluationResult(
            request_id=request.request_id, problem_hash=request.problem_hash, worker=worker,
            duration=time.perf_counter() - started, results=results,
        ).to_bytes()
    except Exception as error:  # an evaluator bug or exhausted memory: answer, log the trace, keep serving
        logger.exception("answering request %s failed", request.request_id)
        return refuse(request.request_id, ErrorCode.INTERNAL, f"{type(error).__name__}: {error}")


class _EvaluationThread:
    """The thread that answers requests, so that the main thread stays free to handle signals.

    The compiled kernel runs without the GIL, but a signal handler runs only in the main
    thread and only between bytecodes: had the main thread been evaluating, SIGTERM would
    wait for the end of the evaluation, however long.
    """

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._serve, name="evaluation", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            answer, box, done = job
            try:
                box.append(answer())
            except Exception:  # handle_request does not raise; should it, the request goes unanswered
                logger.exception("answering a request failed")
            finally:
                done.set()

    def answer(self, answer: Callable[[], bytes], stop: threading.Event,
               abandon: threading.Event) -> tuple[bool, bytes | None]:
        """``(finished, reply)``: ``answer()`` run in the evaluation thread, awaited here.

        Once ``stop`` is set the answer has :data:`STOP_GRACE` seconds left; once
        ``abandon`` is set (or the grace is over) it is abandoned: ``(False, None)``.
        """
        box: list[bytes] = []
        done = threading.Event()
        self._jobs.put((answer, box, done))
        deadline = None
        while not done.wait(0.1):
            if abandon.is_set():
                return False, None
            if stop.is_set():
                if deadline is None:
                    deadline = time.monotonic() + STOP_GRACE
                    logger.info("finishing the request in hand (at most %.0f s more)", STOP_GRACE)
                elif time.monotonic() >= deadline:
                    return False, None
        return True, box[0] if box else None

    def close(self) -> None:
        """End the thread after the job in hand (a daemon: an abandoned job does not keep the process)."""
        self._jobs.put(None)


_STOP = object()


def run_worker(connect: str, *, namespace: str = "", worker_id: str | None = None,
               evaluator: str = "fast", stop: threading.Event | None = None,
               settings: BusSettings | None = None, limits: WorkerLimits = WorkerLimits()) -> None:
    """Serve evaluation requests on the bus at ``connect`` until ``stop`` is set (or SIGTERM/SIGINT).

    Parameters
    ----------
    connect
        The router's endpoint, e.g. ``tcp/127.0.0.1:7447``.
    namespace
        Key prefix shared with the dispatchers this worker serves.
    worker_id
        Key-safe id; default ``<host>-<pid>-<random>``, prefixed ``<user>.`` with
        credentials (:func:`worker_id_for`).
    evaluator
        ``"fast"`` (the compiled kernel) or ``"noop"`` (benchmarks of the bus alone).
    stop
        Set it to end the loop; signal handlers set it too when run in the main thread.
        Set while the router is still awaited, the worker returns without serving. The
        request in hand then has :data:`STOP_GRACE` seconds left (none after a second signal).
    settings
        Bus authentication (:class:`~crystalbox.io.bus.BusSettings`); None reads ``$CRYSTALBOX_BUS_CONFIG``.
    limits
        What this worker accepts of a problem and a law (:class:`~crystalbox.io.limits.WorkerLimits`).
    """
    settings = bus_settings_from_env() if settings is None else settings
    worker = worker_id_for(settings, worker_id)
    stop = stop or threading.Event()
    abandon = threading.Event()
    inbox: queue.Queue = queue.Queue()
    if evaluator == "fast":
        from .fast import warm_up

        warm_up()
    make_evaluator = EVALUATORS[evaluator]

    def on_signal(signum: int, _frame: object) -> None:
        if stop.is_set():
            logger.warning("worker %s: signal %d again, abandoning the request in hand", worker, signum)
            abandon.set()
        else:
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
    evaluation = _EvaluationThread()
    with bus:
        problems = ProblemCache(lambda h: bus.fetch(problem_key(h, namespace), timeout=FETCH_TIMEOUT), make_evaluator,
                                limits)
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
                finished, reply = evaluation.answer(
                    lambda: handle_request(incoming.payload, worker=worker, problems=problems), stop, abandon)
                if not finished:
                    logger.warning("worker %s: abandoning the request in hand unanswered to stop "
                                   "(its dispatcher sends it elsewhere)", worker)
                    incoming.finish()
                    break
                try:
                    if reply is None:
                        incoming.finish()
                    else:
                        incoming.reply(reply)
                except Exception:  # a reply that cannot be sent must not end the worker
                    logger.exception("worker %s: replying failed", worker)
                    incoming.finish()
        finally:
            # The token first: dispatchers stop sending before the queryable goes.
            token.close()
            queryable.close()
            evaluation.close()
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                if item is not _STOP:
                    item.finish()
            logger.info("worker %s stopped", worker)


def run_workers(connect: str, *, procs: int = 1, namespace: str = "", evaluator: str = "fast",
                settings: BusSettings | None = None, limits: WorkerLimits = WorkerLimits(),
                policy: RestartPolicy = RestartPolicy()) -> int:
    """Run ``procs`` worker processes (each its own session, token and queryable) until stopped.

    ``procs == 1`` runs in this process. Otherwise a :class:`~crystalbox.io.processes.Supervisor`
    keeps ``procs`` children of ``crystalbox worker --procs 1`` running (a child that dies
    is restarted with a backoff; one that dies ``policy.max_crashes`` times in a row is
    given up), until SIGTERM/SIGINT, which is passed on to them, or until every child was
    given up. ``settings`` None reads ``$CRYSTALBOX_BUS_CONFIG``; children get the
    settings' file through that variable, and ``limits`` as options.

    Returns
    -------
    int
        0 after a clean stop; otherwise the worst exit code of the children (1 if every
        child was given up).

    Raises
    ------
    ValueError
        If ``procs < 1``, or ``settings`` were built in code (no file to hand to the children).
    """
    if procs < 1:
        raise ValueError(f"--procs must be >= 1, got {procs}")
    settings = bus_settings_from_env() if settings is None else settings
    if procs == 1:
        run_worker(connect, namespace=namespace, evaluator=evaluator, settings=settings, limits=limits)
        return 0
    if settings.source is None and settings != OPEN_BUS:
        raise ValueError("worker processes need bus settings read from a file (load_bus_settings)")
    # Each child is one `crystalbox worker --procs 1`, with the settings' file handed over by name.
    arguments = ["worker", "--connect", connect, "--procs", "1", "--namespace", namespace, "--evaluator", evaluator,
                 *limits.arguments()]
    stopping = threading.Event()

    def on_signal(_signum: int, _frame: object) -> None:
        stopping.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    supervisor = Supervisor(arguments, procs, name="worker process", policy=policy,
                            environment={BUS_CONFIG_ENV: settings.source or ""})
    with supervisor:
        while not stopping.wait(0.5):
            if supervisor.exhausted:
                logger.error("every worker process was given up: %s", "; ".join(supervisor.failures()))
                break
        codes = supervisor.stop(10.0)
    if supervisor.exhausted:
        return 1
    return max(abs(code) for code in codes)
