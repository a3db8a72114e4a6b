"""The worker process: serve evaluation requests from the bus until told to stop.

One worker process evaluates one request at a time. Zenoh's callback only queues each
query, in an inbox of :data:`INBOX_SIZE` (a query that finds it full is answered at once
with a ``BUSY`` :class:`ErrorReply`); the main thread takes them in turn and hands each
to the evaluation thread, which decodes it, fetches the problem (once per hash, from
whoever dispatches it, then cached), checks the request's whole work against the
worker's ``max_request_work``, evaluates and answers, while the main thread stays free
for signals. A malformed request, one of an unknown protocol version, an unknown
problem, a problem that is invalid or beyond the worker's limits
(:class:`~crystalbox.io.limits.WorkerLimits`) or whose set-up fails, a request whose
work is beyond them, or an invalid law gets an :class:`ErrorReply` and a log line, and
the worker keeps serving.

SIGTERM or Ctrl-C withdraws the liveliness token at once, gives the request in hand
:data:`STOP_GRACE` seconds to finish (a second signal cuts that short), then abandons it
unanswered (the dispatcher sends it elsewhere), drops the queued ones and closes the
session: a worker stops within seconds even in the middle of a long evaluation. The
signal handler only sets events (the main loop polls them), so that it never waits for
a lock the interrupted main thread holds.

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
STOP_POLL = 0.2  # seconds between the main loop's looks at ``stop`` while the inbox is empty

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
    """Problems by hash, fetched on first use and checked against the worker's limits; their evaluators, built
    when first needed; LRU.

    A problem is *admitted* (:meth:`problem`: fetched, valid, within
    :meth:`WorkerLimits.check <crystalbox.io.limits.WorkerLimits.check>`) before its
    evaluator is *built* (:meth:`evaluator`, which for the compiled kernel integrates the
    uncontrolled system once), so that a request's whole work, set-up included, is
    checked before anything is simulated. Whatever refuses a problem, a limit or any
    error of the check or of building its evaluator, is remembered by hash (a problem is
    its content, so a refusal stands) and answered as ``PROBLEM_REJECTED``.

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
        self._admitted: collections.OrderedDict[str, Problem] = collections.OrderedDict()
        self._entries: collections.OrderedDict[str, Evaluator] = collections.OrderedDict()
        self._rejected: collections.OrderedDict[str, str] = collections.OrderedDict()
        self._failed: dict[str, tuple[float, ErrorCode, str]] = {}

    def is_built(self, problem_hash: str) -> bool:
        """Whether the evaluator of this (admitted) problem is built: no set-up left to pay for."""
        return problem_hash in self._entries

    def problem(self, problem_hash: str) -> Problem:
        """The problem, fetched and admitted (its evaluator is not built here).

        Raises
        ------
        ProblemUnavailable
            ``UNKNOWN_PROBLEM`` if nobody serves it (asked again after
            :data:`UNKNOWN_PROBLEM_RETRY` s), ``PROBLEM_REJECTED`` if what is served is
            invalid or beyond the limits (the message names the field, its value and the limit).
        """
        if problem_hash in self._admitted:
            self._admitted.move_to_end(problem_hash)
            return self._admitted[problem_hash]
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

    def evaluator(self, problem_hash: str) -> Evaluator:
        """The evaluator of a problem :meth:`problem` admitted, built on first use.

        Raises
        ------
        ProblemUnavailable
            ``PROBLEM_REJECTED`` if building it failed (then and for ever after), naming the error.
        """
        if problem_hash in self._entries:
            self._entries.move_to_end(problem_hash)
            return self._entries[problem_hash]
        problem = self.problem(problem_hash)
        try:
            evaluate = self._make(problem)
        except MemoryError:
            self._reject(problem_hash, f"{self._named(problem_hash, problem)} needs more memory than this host can "
                         "allocate; lower its limits (crystalbox worker --max-memory)")
        except Exception as error:  # whatever the sender made of it, it costs a refusal, not the worker
            logger.debug("setting up problem %s failed", problem_hash[:12], exc_info=True)
            self._reject(problem_hash, f"{self._named(problem_hash, problem)} could not be set up: "
                         f"{type(error).__name__}: {printable(str(error), max_chars=300)}")
        self._entries[problem_hash] = evaluate
        while len(self._entries) > CACHED_PROBLEMS:
            self._entries.popitem(last=False)
        return evaluate

    @staticmethod
    def _named(problem_hash: str, problem: Problem) -> str:
        return f"problem {problem_hash[:12]} ({printable(problem.name, max_chars=60)})"

    def _admit(self, problem_hash: str, problem: Problem) -> Problem:
        named = self._named(problem_hash, problem)
        try:
            self.limits.check(problem)  # before anything of the problem's size is allocated
        except LimitExceeded as error:
            self._reject(problem_hash, f"{named}: {error}")
        except Exception as error:  # a check that fails on a value nobody foresaw refuses the problem too
            logger.debug("checking problem %s failed", problem_hash[:12], exc_info=True)
            self._reject(problem_hash, f"{named} could not be checked against this worker's limits: "
                         f"{type(error).__name__}: {printable(str(error), max_chars=300)}")
        self._admitted[problem_hash] = problem
        while len(self._admitted) > CACHED_PROBLEMS:
            evicted, _ = self._admitted.popitem(last=False)
            self._entries.pop(evicted, None)
        logger.info("fetched %s", named)
        return problem

    def _reject(self, problem_hash: str, message: str) -> typing.NoReturn:
        logger.warning("rejecting %s", message)
        self._admitted.pop(problem_hash, None)
        self._entries.pop(problem_hash, None)
        self._rejected[problem_hash] = message
        while len(self._rejected) > REJECTED_PROBLEMS:
            self._rejected.popitem(last=False)
        raise ProblemUnavailable(ErrorCode.PROBLEM_REJECTED, message)


def handle_request(payload: bytes | None, *, worker: str, problems: ProblemCache) -> bytes:
    """Answer one request payload: an :class:`EvaluationResult` or an :class:`ErrorReply` (bytes).

    The request's whole work (its candidates' simulations, and the problem's set-up if
    its evaluator is not built yet) is checked against ``max_request_work`` before
    anything is simulated: beyond it, a ``REQUEST_TOO_LARGE`` reply names the numbers.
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
            problem = problems.problem(request.problem_hash)
        except ProblemUnavailable as error:
            return refuse(request.request_id, error.code, error.message)
        try:
            laws = request.laws(problem, problems.limits.tree_limits(problem.limits))
        except ProtocolError as error:
            return refuse(request.request_id, ErrorCode.INVALID_LAW, str(error))
        fitted = sum(1 for law in laws if law.constants)
        try:
            problems.limits.check_request(problem, fitted=fitted, plain=len(laws) - fitted,
                                          set_up=not problems.is_built(request.problem_hash))
        except LimitExceeded as error:
            return refuse(request.request_id, ErrorCode.REQUEST_TOO_LARGE, str(error))
        try:
            evaluate = problems.evaluator(request.problem_hash)
        except ProblemUnavailable as error:
            return refuse(request.request_id, error.code, error.message)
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

    def answer(self, answer: Callable[[], bytes], stop: threading.Event, abandon: threading.Event,
               on_stop: Callable[[], None] = lambda: None) -> tuple[bool, bytes | None]:
        """``(finished, reply)``: ``answer()`` run in the evaluation thread, awaited here.

        Once ``stop`` is set, ``on_stop()`` is called at once (the worker withdraws its
        token) and the answer has :data:`STOP_GRACE` seconds left; once ``abandon`` is set
        (or the grace is over) it is abandoned: ``(False, None)``. An abandoned answer
        goes on computing in the evaluation thread (a compiled kernel call cannot be
        interrupted) until it ends or the process exits; its result is dropped.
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
                    on_stop()
                    deadline = time.monotonic() + STOP_GRACE
                    logger.info("finishing the request in hand (at most %.0f s more)", STOP_GRACE)
                elif time.monotonic() >= deadline:
                    return False, None
        return True, box[0] if box else None

    def close(self) -> None:
        """End the thread after the job in hand (a daemon: an abandoned job does not keep the process)."""
        self._jobs.put(None)


class _Inbox(queue.Queue):
    """The queries waiting for the evaluation thread: at most ``maxsize``; beyond that each is refused as busy.

    Filled by Zenoh's callback thread alone (through :meth:`put`, which never blocks it),
    emptied by the worker's main loop. A query that finds the inbox full is answered at
    once with a ``BUSY`` :class:`ErrorReply` (request id -1: it was not read), so that a
    flood of 4 MiB requests costs at most ``maxsize`` payloads of memory, and the
    dispatcher sends the request again, elsewhere or after a pause.
    """

    def __init__(self, maxsize: int, worker: str) -> None:
        if maxsize < 1:
            raise ValueError(f"the inbox must hold at least one request, got {maxsize}")
        super().__init__(maxsize)
        self._busy = ErrorReply(request_id=-1, worker=worker, code=ErrorCode.BUSY,
                                message=f"worker {worker} has {maxsize} request(s) waiting: try again later "
                                "or elsewhere").to_bytes()
        self.refused = 0

    def put(self, item: Incoming, block: bool = True, timeout: float | None = None) -> None:
        try:
            super().put(item, block=False)
        except queue.Full:
            self.refused += 1
            if self.refused == 1 or self.refused % 100 == 0:
                logger.warning("inbox full (%d waiting): %d request(s) refused as busy so far", self.maxsize,
                               self.refused)
            try:
                item.reply(self._busy)
            except Exception:  # the asker is gone: nothing to answer
                logger.debug("answering a request as busy failed", exc_info=True)
                item.finish()


#: Requests a worker holds waiting beside the one in hand: a dispatcher keeps
#: ``DispatchSettings.credits`` (2) in flight per worker, so four dispatchers fit.
INBOX_SIZE = 8


def run_worker(connect: str, *, namespace: str = "", worker_id: str | None = None,
               evaluator: str = "fast", stop: threading.Event | None = None,
               settings: BusSettings | None = None, limits: WorkerLimits = WorkerLimits(),
               inbox_size: int = INBOX_SIZE) -> None:
    """Serve evaluation requests on the bus at ``connect`` until ``stop`` is set (or SIGTERM/SIGINT).

    Run in a thread, it may return while an abandoned request (see ``stop``) is still
    being computed by its evaluation thread (a daemon; the result is dropped): a compiled
    kernel call cannot be interrupted, and the process's exit ends it.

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
    inbox_size
        Requests held waiting beside the one in hand; more are answered ``BUSY`` (:class:`_Inbox`).
    """
    settings = bus_settings_from_env() if settings is None else settings
    worker = worker_id_for(settings, worker_id)
    stop = stop or threading.Event()
    abandon = threading.Event()
    inbox = _Inbox(inbox_size, worker)
    if evaluator == "fast":
        from .fast import warm_up

        warm_up()
    make_evaluator = EVALUATORS[evaluator]

    def on_signal(signum: int, _frame: object) -> None:
        # Events only: the handler runs between two bytecodes of the main thread, which may be
        # holding the inbox's (non-reentrant) lock in inbox.get; the main loop polls ``stop``.
        if stop.is_set():
            logger.warning("worker %s: signal %d again, abandoning the request in hand", worker, signum)
            abandon.set()
        else:
            logger.info("worker %s: signal %d, stopping", worker, signum)
        stop.set()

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

        def withdraw() -> None:
            """The token first, as soon as a stop is seen: dispatchers stop sending (idempotent)."""
            token.close()

        try:
            while not stop.is_set():
                try:
                    incoming: Incoming = inbox.get(timeout=STOP_POLL)  # wakes to re-check ``stop``
                except queue.Empty:
                    continue
                finished, reply = evaluation.answer(
                    lambda: handle_request(incoming.payload, worker=worker, problems=problems), stop, abandon,
                    on_stop=withdraw)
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
            # The token first (if not yet withdrawn): dispatchers stop sending before the queryable goes.
            withdraw()
            queryable.close()
            evaluation.close()
            while True:
                try:
                    inbox.get_nowait().finish()
                except queue.Empty:
                    break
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
        0 after a clean stop (a slot waiting out its backoff at the time does not count);
        otherwise the worst exit code of the children stopped (1 if every child was given up).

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
    supervisor = Supervisor(arguments, procs, name="worker process", policy=policy,
                            environment={BUS_CONFIG_ENV: settings.source or ""})

    def on_signal(_signum: int, _frame: object) -> None:
        # Events only. The children may have had the signal too (Ctrl-C, a systemd stop):
        # their deaths from now on are the stop's, not crashes to restart.
        supervisor.stop_restarting()
        stopping.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with supervisor:
        while not stopping.wait(0.5):
            if supervisor.exhausted:
                logger.error("every worker process was given up: %s", "; ".join(supervisor.failures()))
                break
        codes = supervisor.stop(10.0)
    if supervisor.exhausted:
        return 1
    # The children stopped here (a slot in backoff had none running; its death was logged when it came).
    return max((abs(code) for code in codes), default=0)
