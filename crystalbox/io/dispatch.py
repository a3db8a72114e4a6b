"""The dispatcher: evaluate candidate laws on whichever workers are on the bus.

The coordinator and the analysis service both farm simulations out with it, through
:class:`DispatchedEvaluator` (the :class:`~crystalbox.evaluator.Evaluator` of a bus, one
dispatcher per problem)::

    with Dispatcher(bus, problem) as dispatcher:
        evaluations = dispatcher.evaluate(laws)

How it works (one thread sends; Zenoh callbacks only record into a queue):

- *Discovery*: a liveliness watcher on ``crystalbox/workers/*`` (with history) reports
  workers joining and leaving; each worker has its own queryable ``crystalbox/eval/<id>``.
- *The problem* is served at ``crystalbox/problem/<hash>``; requests carry only the hash.
- *Credits*: at most ``credits`` requests in flight per worker, each of at most
  ``batch_size`` candidates, smaller towards the end of a batch so that fast and slow
  workers share the tail; the least busy worker is served first.
- *Who answers*: every session whose queryable matches ``crystalbox/eval/<id>`` gets the
  request (a wildcard ``eval/*`` queryable too), and the ``worker`` a reply names is
  whatever its sender wrote. So a reply is accepted only if it came on the assigned
  worker's own key (``eval_key(worker)``) and from the session that holds that worker's
  liveliness token: when a worker's token appears, the dispatcher asks the router which
  session that is (:meth:`~crystalbox.io.bus.Bus.token_holders`) and sends it nothing
  until the router has answered. A token that several sessions hold (or that is also
  held behind another router) is *contested* and gets no work; it is asked about again
  every ``idle_warning`` seconds. Where no router can name the session (a zenohd
  without admin space, a worker behind another router) the worker is *unnamed*, asked
  about again on the same schedule, and a request's result is accepted only if the
  request completed (every session it reached finished before its timeout) with one
  session alone having answered. Other replies are dropped and counted
  (:attr:`Dispatcher.rejected_replies`); they resolve nothing. ``docs/security.md``
  says what this guarantees on an open bus and what only access control does.
- *Usable workers*: a worker counts (:meth:`Dispatcher.workers`, the waits, the
  ``live`` count of events, the "no worker connected" warning and ``worker_wait``) only
  once the router has answered and only while its token is not contested.
- *Faults*: when a worker's token disappears (or becomes contested) its in-flight
  requests are cancelled (one Zenoh cancellation token per worker) and their tasks
  re-dispatched at once; a request that ends without a valid reply (timeout, error
  reply, invalid reply, or a reply Zenoh dropped for exceeding ``max_message_size``) is
  re-dispatched too, and that worker backs off briefly. Results are accepted once per
  task id; late and duplicate replies are ignored. A task that failed ``max_attempts``
  times raises :class:`DispatchError`, naming the last refusal (a problem or a request
  beyond the workers' limits). A ``BUSY`` refusal (the worker's inbox was full) costs no
  attempt: the worker backs off and the tasks go out again.
- *No worker*: while evaluations wait and no usable worker is connected, a warning is
  logged every ``idle_warning`` seconds instead of a silent hang, naming the router
  endpoint when the dispatcher was told it, the workers present but not usable, and
  the caller's ``idle_detail()``; with ``worker_wait`` set, :class:`NoWorkers` is raised
  once no usable worker has been connected for that long, and the caller's
  ``give_up()`` (asked at least once a second) can raise it sooner.
- *Events*: ``on_event`` receives a :class:`WorkerEvent` for each worker that becomes
  usable (join), stops being usable (leave, or lost with requests in flight), and each
  request re-dispatched (the coordinator logs them to ``/worker``). They are delivered on
  the dispatching thread, during :meth:`Dispatcher.evaluate`: those that happen between
  batches at the start of the next.

Fronts travel the same bus but are the services' business: the coordinator publishes
(``coordinator.publication.publish_front``) and the analysis service serves
(``analysis.service.serve_fronts``), both with the messages of :mod:`crystalbox.io.protocol`.
"""

from __future__ import annotations

import collections
import enum
import itertools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from .bus import Bus, Cancel, Declaration, ReplyOrigin
from ..errors import CrystalboxError, ProtocolError
from ..evaluation import Evaluation
from ..expression import ControlLaw
from .keys import eval_key, problem_key, worker_from_token_key, worker_token_key, workers_selector
from ..problem import Problem
from .protocol import (
    Candidate,
    ErrorCode,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    decode_message,
    problem_hash,
)

logger = logging.getLogger(__name__)

#: How many replier sessions are remembered as already warned about (least recently seen forgotten first).
WARNED_SESSIONS = 64
#: At most this many sessions are warned about by name per :data:`REJECTION_WARNING_PERIOD`
#: seconds; beyond that, rejections are logged at debug level and summed up once per period.
REJECTION_WARNINGS = 5
REJECTION_WARNING_PERIOD = 60.0


class DispatchError(CrystalboxError):
    """A batch cannot be completed: a task failed too often, or the deadline passed."""


class NoWorkers(DispatchError):
    """No usable worker was connected while evaluations waited: for ``DispatchSettings.worker_wait``
    seconds, or the caller's ``give_up()`` said to stop waiting (its message is this one's).

    ``idle_seconds`` is how long no usable worker had been connected (from the dispatcher's
    start, or from when the last one went), which may exceed ``worker_wait``. The batch is
    abandoned (nothing is left in flight) and the dispatcher stays usable: a later
    :meth:`Dispatcher.evaluate` starts afresh once workers are back.
    """

    def __init__(self, message: str, *, idle_seconds: float) -> None:
        super().__init__(message)
        self.idle_seconds = idle_seconds


@dataclass(frozen=True, slots=True, kw_only=True)
class DispatchSettings:
    """How work is cut and how long to wait.

    ``request_timeout`` bounds one request (seconds); ``idle_warning`` is the period of
    the "no worker connected" message, and of the questions to the router about workers
    whose token is contested or whose session it did not name; ``max_reply_bytes`` is
    checked before decoding; ``worker_wait`` (seconds, None: wait for ever) is how long
    evaluations may wait with no usable worker connected before :class:`NoWorkers` is
    raised; ``holder_timeout`` bounds the question to the router of which session holds a
    worker's token.
    """

    batch_size: int = 4
    credits: int = 2
    request_timeout: float = 60.0
    idle_warning: float = 5.0
    max_attempts: int = 5
    max_reply_bytes: int = 4 * 1024 * 1024
    worker_wait: float | None = None
    holder_timeout: float = 5.0

    def __post_init__(self) -> None:
        for name in ("batch_size", "credits", "max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"DispatchSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("request_timeout", "idle_warning", "holder_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DispatchSettings.{name} must be > 0, got {getattr(self, name)}")
        if self.worker_wait is not None and not self.worker_wait > 0:
            raise ValueError(f"DispatchSettings.worker_wait must be > 0 s or None, got {self.worker_wait}")


class WorkerEventKind(enum.StrEnum):
    """What happened to a worker, as the dispatcher saw it."""

    JOIN = "join"  # it became usable: its token appeared and the router answered (one holder, or none named)
    LEAVE = "leave"  # it stopped being usable (token withdrawn, or contested) with nothing in flight
    LOST = "lost"  # as leave, with requests in flight: their tasks were re-dispatched
    REDISPATCH = "redispatch"  # a request ended without a valid reply: its tasks were re-dispatched


@dataclass(frozen=True, slots=True, kw_only=True)
class WorkerEvent:
    """One worker event: kind, worker id, wall time (ns since the epoch), the tasks handed back.

    ``task_ids`` are the dispatcher's task ids re-queued by this event (empty for join and
    leave); ``request_ids`` the requests concerned; ``live`` the usable workers the
    dispatcher holds after the event (a worker whose token is contested, or about which
    the router has not answered yet, is not one); ``reason`` a sentence for lost and
    re-dispatched work, and for a worker left because its token became contested.
    """

    kind: WorkerEventKind
    worker: str
    time: int
    task_ids: tuple[int, ...] = ()
    request_ids: tuple[int, ...] = ()
    live: int
    reason: str | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class Outcome:
    """One task's evaluation, the worker that produced it and that request's duration (s)."""

    evaluation: Evaluation
    worker: str
    duration: float


class _Standing(enum.Enum):
    """What the router said about which session holds a worker's token."""

    UNCHECKED = "the router has not said yet which session holds its token"
    BOUND = "one session holds its token"  # its replies count from that session only
    UNNAMED = "no router names the session that holds its token"  # a result counts if one session alone answered
    CONTESTED = "several sessions hold its token"  # it gets no work

    @property
    def usable(self) -> bool:
        return self in (_Standing.BOUND, _Standing.UNNAMED)


@dataclass(slots=True)
class _Worker:
    cancel: Cancel = field(default_factory=Cancel)
    inflight: set[int] = field(default_factory=set)
    failures: int = 0
    cooldown_until: float = 0.0
    standing: _Standing = _Standing.UNCHECKED
    session: str | None = None  # BOUND: the session the router named
    holders: frozenset[str] = frozenset()  # CONTESTED: the sessions (or other routers) that hold its token
    asking: bool = False  # a question to the router is out
    recheck_at: float = 0.0  # CONTESTED, UNNAMED: when to ask the router again


@dataclass(slots=True)
class _Request:
    worker: str
    task_ids: tuple[int, ...]
    sent_at: float
    session: str | None  # the session that holds the worker's token, when the router said
    answered: bool = False
    released: bool = False  # its tasks were already handed back (worker lost, or contested)
    # For a worker whose session is unknown: the sessions that answered on its key, and
    # the first valid result, accepted when the request completes if one session alone answered.
    repliers: set[str | None] = field(default_factory=set)
    held: EvaluationResult | None = None


@dataclass(slots=True)
class _Task:
    index: int
    law: ControlLaw
    attempts: int = 0
    holders: int = 0  # requests in flight that contain it
    queued: bool = True
    refusal: str | None = None  # the last worker refusal of a request that held it ("worker w: code: message")


class Dispatcher:
    """Evaluates laws of one problem over the bus.

    Parameters
    ----------
    bus
        An open :class:`~crystalbox.io.bus.Bus` (a client, or the embedded router itself).
    problem
        The problem; it is served by hash for the workers to fetch.
    namespace
        Key prefix shared with the workers.
    settings
        Batching, credits, timeouts.
    on_send
        Called as ``on_send(worker, task_count)`` right after each request is sent
        (instrumentation for tests and benchmarks), on the dispatching thread.
    on_event
        Called with each :class:`WorkerEvent`, on the dispatching thread (the thread in
        :meth:`evaluate`; events that happen between batches are delivered at the next).
    endpoint
        The router's endpoint as workers connect to it, for the "no worker connected"
        message (``crystalbox worker --connect <endpoint>``); None when unknown.
    give_up
        Asked, on the dispatching thread, at every wake-up (at least once a second) while
        evaluations wait and no usable worker is connected: a message makes
        :meth:`evaluate` raise :class:`NoWorkers` with that message (say, every local
        worker died and none will be restarted); None keeps waiting.
    idle_detail
        Text appended to the periodic "no worker connected" warning and to the
        ``worker_wait`` :class:`NoWorkers` message (say, which local workers died and
        where their logs are).
    """

    def __init__(self, bus: Bus, problem: Problem, *, namespace: str = "",
                 settings: DispatchSettings = DispatchSettings(),
                 on_send: Callable[[str, int], None] | None = None,
                 on_event: Callable[[WorkerEvent], None] | None = None,
                 endpoint: str | None = None, give_up: Callable[[], str | None] | None = None,
                 idle_detail: Callable[[], str] | None = None) -> None:
        self.problem = problem
        self.problem_hash = problem_hash(problem)
        self.settings = settings
        self._bus = bus
        self._namespace = namespace
        self._on_send = on_send
        self._on_event = on_event
        self._endpoint = endpoint
        self._give_up = give_up
        self._idle_detail = idle_detail
        self._workerless_since: float | None = time.monotonic()  # no usable worker is connected yet
        self._rejected = 0
        # Replier sessions already warned about (bounded: a peer may rotate sessions), and
        # the rate limit of those warnings: the period's start, warnings given, what went to debug.
        self._warned_repliers: collections.OrderedDict[str | None, None] = collections.OrderedDict()
        self._warning_period_start = time.monotonic()
        self._warnings_in_period = 0
        self._quiet_rejections = 0
        self._quiet_sessions = 0
        self._events: queue.Queue = queue.Queue()
        self._view_changed = threading.Condition()  # guards the two views below, for other threads
        self._usable_view: frozenset[str] = frozenset()
        self._contested_view: frozenset[str] = frozenset()
        self._dispatching = False  # in _run: events go to on_event at once, else they wait for the next batch
        self._deferred: list[WorkerEvent] = []
        self._workers: dict[str, _Worker] = {}
        self._requests: dict[int, _Request] = {}
        self._request_ids = itertools.count(1)
        self._task_ids = itertools.count(1)
        self._tasks: dict[int, _Task] = {}
        self._pending: collections.deque[int] = collections.deque()
        self._outcomes: dict[int, Outcome] = {}
        self._busy = threading.Lock()  # held by whichever thread handles events: evaluate, or a wait
        self._rotation = 0
        announcement = ProblemAnnouncement.of(problem).to_bytes()
        self._declarations: list[Declaration] = [
            bus.serve(problem_key(self.problem_hash, namespace), lambda _payload: announcement),
            bus.watch_tokens(workers_selector(namespace), self._joined, self._left),
        ]

    def __enter__(self) -> Dispatcher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Withdraw the problem and the watcher and cancel whatever is still in flight."""
        for declaration in self._declarations:
            declaration.close()
        if self._declarations and self._rejected:
            self._sum_up_quiet_rejections(time.monotonic(), force=True)
            logger.warning("problem %s: %d repl%s rejected over the dispatcher's life (not from the assigned "
                           "worker's key and session)", self.problem_hash[:12], self._rejected,
                           "y" if self._rejected == 1 else "ies")
        self._declarations = []
        for worker in self._workers.values():
            worker.cancel.cancel()

    # ------------------------------------------------------------ callbacks: record only

    def _joined(self, key: str) -> None:
        try:
            worker = worker_from_token_key(key, self._namespace)
        except ProtocolError as error:
            logger.warning("ignoring liveliness token: %s", error)
            return
        self._events.put(("join", worker, time.time_ns(), time.monotonic()))

    def _left(self, key: str) -> None:
        try:
            worker = worker_from_token_key(key, self._namespace)
        except ProtocolError:
            return
        self._events.put(("leave", worker, time.time_ns(), time.monotonic()))

    # ------------------------------------------------------------ public

    def workers(self) -> frozenset[str]:
        """The usable workers: their tokens are present, the router answered, and no other session holds them.

        Up to date when no :meth:`evaluate` is running (what the callbacks recorded is
        handled first, on the calling thread); during one, as its thread last saw them. A
        worker whose token appeared a moment ago becomes usable once the router says who
        holds it (milliseconds): wait for workers with :meth:`wait_for_workers`.
        """
        self._handle_recorded(0.0)
        with self._view_changed:
            return self._usable_view

    def contested_workers(self) -> frozenset[str]:
        """The workers whose liveliness token several sessions hold (they get no work), as :meth:`workers` sees them."""
        self._handle_recorded(0.0)
        with self._view_changed:
            return self._contested_view

    @property
    def rejected_replies(self) -> int:
        """How many replies were dropped for not coming from the assigned worker's key and session."""
        return self._rejected

    def worker_session(self, worker: str) -> str | None:
        """The Zenoh session id the router says holds ``worker``'s token (None: unknown, not yet, or contested).

        As the dispatching thread last learnt it (events between batches arrive at the next).
        """
        state = self._workers.get(worker)
        return state.session if state is not None and state.standing is _Standing.BOUND else None

    def wait_for_workers(self, count: int, timeout: float) -> bool:
        """Wait until at least ``count`` workers are usable (:meth:`workers`); False if ``timeout`` s pass first."""
        return self.wait_for(lambda usable: len(usable) >= count, timeout)

    def wait_for(self, condition: Callable[[frozenset[str]], bool], timeout: float) -> bool:
        """Wait until ``condition(usable workers)`` holds; False if ``timeout`` s pass first.

        While no :meth:`evaluate` runs, the waiting thread handles the joins, leaves and
        the router's answers itself (their events are delivered at the next batch);
        otherwise the thread in :meth:`evaluate` does and wakes it.
        """
        deadline = time.monotonic() + timeout
        while True:
            if condition(self.workers()):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            if not self._handle_recorded(min(remaining, 0.25)):
                with self._view_changed:
                    self._view_changed.wait(min(remaining, 0.25))

    def evaluate(self, laws: Sequence[ControlLaw], *, timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on the workers; the evaluations in the order of ``laws``.

        Raises
        ------
        NoWorkers
            If no usable worker has been connected for ``settings.worker_wait`` seconds
            while evaluations were waiting, or ``give_up()`` said to stop waiting.
        DispatchError
            If ``timeout`` seconds pass, or a task fails ``max_attempts`` times.
        """
        return [outcome.evaluation for outcome in self.evaluate_outcomes(laws, timeout=timeout)]

    def evaluate_outcomes(self, laws: Sequence[ControlLaw], *, timeout: float | None = None) -> list[Outcome]:
        """As :meth:`evaluate`, with the worker and duration of each result."""
        with self._busy:
            return self._run(list(laws), timeout)

    # ------------------------------------------------------------ the dispatching thread

    def _handle_recorded(self, wait: float) -> bool:
        """Between batches: handle what the callbacks recorded (waiting up to ``wait`` s for it); False if busy.

        Handling a join asks the router about the worker (a send): only the thread that
        holds ``_busy`` sends. Events for ``on_event`` wait for the next batch.
        """
        if not self._busy.acquire(blocking=False):
            return False
        try:
            if wait > 0:
                try:
                    self._handle(self._events.get(timeout=wait))
                except queue.Empty:
                    pass
            self._drain()
            self._recheck(time.monotonic())
        finally:
            self._busy.release()
        return True

    def _run(self, laws: list[ControlLaw], timeout: float | None) -> list[Outcome]:
        started = time.monotonic()
        deadline = None if timeout is None else started + timeout
        self._tasks = {next(self._task_ids): _Task(index=i, law=law) for i, law in enumerate(laws)}
        self._pending = collections.deque(self._tasks)
        self._outcomes: dict[int, Outcome] = {}
        next_warning = started + self.settings.idle_warning
        worker_wait = self.settings.worker_wait
        self._dispatching = True
        try:
            deferred, self._deferred = self._deferred, []
            for event in deferred:  # what happened between batches, in order
                self._deliver(event)
            self._drain()  # joins and leaves since the last batch, before anything is judged
            while len(self._outcomes) < len(self._tasks):
                self._assign()
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    raise DispatchError(f"{len(self._tasks) - len(self._outcomes)} of {len(self._tasks)} "
                                        f"evaluations still missing after {timeout} s")
                idle = bool(self._pending) and self._workerless_since is not None
                if idle:
                    waited = now - self._workerless_since
                    if self._give_up is not None:
                        message = self._give_up()
                        if message:
                            raise NoWorkers(message, idle_seconds=waited)
                    if worker_wait is not None and waited >= worker_wait:
                        raise NoWorkers(f"no worker connected for {waited:.1f} s (worker_wait {worker_wait:g} s): "
                                        f"{len(self._pending)} of {len(self._tasks)} evaluations were waiting; "
                                        f"{self._start_hint()}{self._idle_details()}", idle_seconds=waited)
                    if now >= next_warning:
                        logger.warning("no worker connected for %.0f s (namespace %r): %d evaluations waiting; %s%s",
                                       waited, self._namespace, len(self._pending), self._start_hint(),
                                       self._idle_details())
                        next_warning = now + self.settings.idle_warning
                elif self._workerless_since is None:
                    next_warning = now + self.settings.idle_warning
                self._recheck(now)
                self._sum_up_quiet_rejections(now)
                wait = min(next_warning - now, 1.0)  # at most a second: give_up is asked at least that often
                cooling = [w.cooldown_until for w in self._workers.values() if w.cooldown_until > now]
                if self._pending and cooling:
                    wait = min(wait, min(cooling) - now)
                if deadline is not None:
                    wait = min(wait, deadline - now)
                if worker_wait is not None and idle:
                    wait = min(wait, self._workerless_since + worker_wait - now)
                try:
                    event = self._events.get(timeout=max(wait, 0.001))
                except queue.Empty:
                    self._expire_overdue()
                    continue
                self._handle(event)
                self._drain()  # what is already there, before sending again
            ordered: list[Outcome] = [None] * len(laws)  # type: ignore[list-item]
            for task_id, outcome in self._outcomes.items():
                ordered[self._tasks[task_id].index] = outcome
            return ordered
        finally:
            self._dispatching = False
            self._tasks = {}
            self._pending = collections.deque()

    def _drain(self) -> None:
        while True:
            try:
                self._handle(self._events.get_nowait())
            except queue.Empty:
                return

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "join":
            self._on_join(event[1])
        elif kind == "leave":
            self._on_leave(event[1], event[2], event[3])
        elif kind == "holders":
            self._on_holders(event[1], event[2], event[3])
        elif kind == "reply":
            self._on_reply(event[1], event[2], event[3])
        else:
            self._on_done(event[1], event[2])

    def _start_hint(self) -> str:
        namespace = f" --namespace {self._namespace}" if self._namespace else ""
        return f"start one with `crystalbox worker --connect {self._endpoint or '<router endpoint>'}{namespace}`"

    def _idle_details(self) -> str:
        """``; present but not usable: …`` and ``; <idle_detail()>``, for the no-worker warning and error."""
        text = ""
        unusable = sorted((name, state) for name, state in self._workers.items() if not state.standing.usable)
        if unusable:
            text += "; present but not usable: " + ", ".join(
                f"{name} (contested: {len(state.holders)} sessions hold its token: {', '.join(sorted(state.holders))})"
                if state.standing is _Standing.CONTESTED else f"{name} ({state.standing.value})"
                for name, state in unusable[:8]) + (f" and {len(unusable) - 8} more" if len(unusable) > 8 else "")
        if self._idle_detail is not None:
            try:
                detail = self._idle_detail()
            except Exception:  # a warning must not end the run
                logger.exception("idle_detail() failed")
                detail = ""
            if detail:
                text += f"; {detail}"
        return text

    def _usable_count(self) -> int:
        return sum(1 for state in self._workers.values() if state.standing.usable)

    def _update_views(self, at: float | None = None) -> None:
        """After a worker's standing changed: the views other threads read, and since when none is usable."""
        usable = frozenset(name for name, state in self._workers.items() if state.standing.usable)
        contested = frozenset(name for name, state in self._workers.items()
                              if state.standing is _Standing.CONTESTED)
        if usable:
            self._workerless_since = None
        elif self._workerless_since is None:
            self._workerless_since = time.monotonic() if at is None else at
        with self._view_changed:
            if usable != self._usable_view or contested != self._contested_view:
                self._usable_view, self._contested_view = usable, contested
                self._view_changed.notify_all()

    def _emit(self, kind: WorkerEventKind, worker: str, at: int | None = None, *, task_ids: Sequence[int] = (),
              request_ids: Sequence[int] = (), reason: str | None = None) -> None:
        if self._on_event is None:
            return
        event = WorkerEvent(kind=kind, worker=worker, time=time.time_ns() if at is None else at,
                            task_ids=tuple(task_ids), request_ids=tuple(request_ids), live=self._usable_count(),
                            reason=reason)
        if self._dispatching:
            self._deliver(event)
        else:
            self._deferred.append(event)

    def _deliver(self, event: WorkerEvent) -> None:
        if self._on_event is not None:
            self._on_event(event)

    def _on_join(self, worker: str) -> None:
        if worker not in self._workers:
            state = self._workers[worker] = _Worker()
            logger.debug("worker %s's token appeared; asking the router which session holds it", worker)
            self._ask_holders(worker, state)

    def _ask_holders(self, worker: str, state: _Worker) -> None:
        """Ask the router which session holds ``worker``'s token; the answer arrives as a "holders" event."""
        events = self._events
        state.asking = True
        try:
            self._bus.token_holders(worker_token_key(worker, self._namespace),
                                    on_result=lambda holders: events.put(("holders", worker, state, holders)),
                                    timeout=self.settings.holder_timeout)
        except Exception as error:  # Zenoh refused to ask: as if no router could say
            logger.debug("asking who holds worker %s's token failed: %s", worker, error)
            events.put(("holders", worker, state, None))

    def _on_holders(self, worker: str, state: _Worker, holders: frozenset[str] | None) -> None:
        if self._workers.get(worker) is not state:
            return  # it left (and maybe came back: that join asked again)
        state.asking = False
        was = state.standing
        now = time.monotonic()
        holders = holders or None  # no holder named is no answer
        if holders is not None and len(holders) > 1:
            state.standing, state.session, state.holders = _Standing.CONTESTED, None, holders
            state.recheck_at = now + self.settings.idle_warning
            logger.log(logging.WARNING if was is not _Standing.CONTESTED else logging.DEBUG,
                       "worker %s: %d sessions hold its liveliness token (%s): another session claims its id; "
                       "sending it nothing until one alone holds it", worker, len(holders), ", ".join(sorted(holders)))
            if was.usable:
                self._withdraw(worker, state, None, f"its liveliness token became contested ({len(holders)} "
                               "sessions hold it)")
            self._update_views()
            return
        state.holders = frozenset()
        if holders is None:
            state.standing, state.session = _Standing.UNNAMED, None
            state.recheck_at = now + self.settings.idle_warning
            if was is not _Standing.UNNAMED:
                logger.info("worker %s: no router says which session holds its token (no readable admin space, "
                            "or it is behind another router): its results count only when one session alone "
                            "answered a request that completed; asking again every %g s", worker,
                            self.settings.idle_warning)
        else:
            state.standing, state.session = _Standing.BOUND, next(iter(holders))
            logger.debug("worker %s is session %s", worker, state.session)
        if not was.usable:
            self._update_views()
            logger.info("worker %s joined (%d usable)", worker, self._usable_count())
            self._emit(WorkerEventKind.JOIN, worker)

    def _recheck(self, now: float) -> None:
        """Ask the router again about contested workers and those whose session it did not name."""
        for worker, state in self._workers.items():
            if (state.standing in (_Standing.CONTESTED, _Standing.UNNAMED) and not state.asking
                    and state.recheck_at <= now):
                state.recheck_at = now + self.settings.idle_warning
                self._ask_holders(worker, state)

    def _on_leave(self, worker: str, at: int, monotonic_at: float) -> None:
        state = self._workers.pop(worker, None)
        if state is None:
            return
        if state.standing.usable:
            self._withdraw(worker, state, at, None)
        else:
            state.cancel.cancel()
            logger.info("worker %s's token withdrawn (not in use: %s)", worker, state.standing.value)
        self._update_views(monotonic_at)

    def _withdraw(self, worker: str, state: _Worker, at: int | None, contested: str | None) -> None:
        """``worker`` stops being usable (its token went, or became contested): hand its work back, emit the event."""
        state.cancel.cancel()
        state.cancel = Cancel()  # for the requests of a worker that becomes usable again
        handed_back: list[int] = []
        # A request counts as in flight while one of its tasks has no result: Zenoh ends a
        # query a moment after its reply, and a worker that leaves in between lost nothing.
        inflight = sorted(request_id for request_id in state.inflight if request_id in self._requests
                          and any(t in self._tasks and t not in self._outcomes
                                  for t in self._requests[request_id].task_ids))
        for request_id in sorted(state.inflight):
            request = self._requests.get(request_id)
            if request is not None and not request.released:
                request.released = True
                handed_back += self._release(request)
        live = self._usable_count()
        if contested is None:
            logger.warning("worker %s lost with %d request(s) in flight; re-dispatching %d task(s) (%d live)",
                           worker, len(inflight), len(handed_back), live)
        else:
            logger.warning("worker %s is no longer used: %s; re-dispatching %d task(s) (%d live)", worker,
                           contested, len(handed_back), live)
        if not inflight:
            self._emit(WorkerEventKind.LEAVE, worker, at, reason=contested)
            return
        self._emit(WorkerEventKind.LOST, worker, at, task_ids=handed_back, request_ids=inflight,
                   reason=contested or f"liveliness token withdrawn with {len(inflight)} request(s) in flight")

    def _release(self, request: _Request) -> list[int]:
        """Hand a request's unfinished tasks back to the queue; the task ids re-queued."""
        requeued: list[int] = []
        for task_id in request.task_ids:
            task = self._tasks.get(task_id)
            if task is None:
                continue
            task.holders -= 1
            if task_id in self._outcomes or task.holders > 0 or task.queued:
                continue
            if task.attempts >= self.settings.max_attempts:
                refused = f"; last refusal: {task.refusal}" if task.refusal else ""
                raise DispatchError(f"candidate {task.index} failed on {task.attempts} attempts; last on "
                                    f"worker {request.worker}{refused}")
            task.queued = True
            self._pending.appendleft(task_id)
            requeued.append(task_id)
        return requeued

    def _reject(self, request_id: int, request: _Request, origin: ReplyOrigin | None, why: str) -> None:
        self._rejected += 1
        now = time.monotonic()
        self._sum_up_quiet_rejections(now)
        replier = None if origin is None else origin.session
        known = replier in self._warned_repliers
        if known:
            self._warned_repliers.move_to_end(replier)
        else:
            self._warned_repliers[replier] = None
            while len(self._warned_repliers) > WARNED_SESSIONS:
                self._warned_repliers.popitem(last=False)
        loud = not known and self._warnings_in_period < REJECTION_WARNINGS
        if loud:
            self._warnings_in_period += 1
        else:
            self._quiet_rejections += 1
            self._quiet_sessions += not known
        logger.log(logging.WARNING if loud else logging.DEBUG,
                   "rejected a reply to request %d for worker %s: %s (%d rejected so far%s)", request_id,
                   request.worker, why, self._rejected, "; further ones from this session are logged at debug level"
                   if loud else "")

    def _sum_up_quiet_rejections(self, now: float, *, force: bool = False) -> None:
        """Once per warning period (and at close): one line for the rejections logged at debug level."""
        if not force and now - self._warning_period_start < REJECTION_WARNING_PERIOD:
            return
        if self._quiet_sessions:
            logger.warning("%d more repl%s rejected in the last %.0f s, from %d session(s) not named above "
                           "(at most %d named per %.0f s; the rest at debug level)", self._quiet_rejections,
                           "y" if self._quiet_rejections == 1 else "ies", now - self._warning_period_start,
                           self._quiet_sessions, REJECTION_WARNINGS, REJECTION_WARNING_PERIOD)
        self._warning_period_start = now
        self._warnings_in_period = self._quiet_rejections = self._quiet_sessions = 0

    def _on_reply(self, request_id: int, payload: bytes, origin: ReplyOrigin) -> None:
        request = self._requests.get(request_id)
        if request is None:
            logger.debug("ignoring a late reply to request %d", request_id)
            return
        expected = eval_key(request.worker, self._namespace)
        if origin.key != expected:
            self._reject(request_id, request, origin, f"sent on {origin.key!r:.160}, not on the worker's key "
                         f"{expected!r} (from session {origin.session})")
            return
        bound = request.session
        if bound is not None and origin.session != bound:
            self._reject(request_id, request, origin, f"from session {origin.session}, not {bound} that holds the "
                         "worker's liveliness token")
            return
        request.repliers.add(origin.session)
        try:
            message = decode_message(payload, max_bytes=self.settings.max_reply_bytes,
                                     expect=(EvaluationResult, ErrorReply))
            if isinstance(message, ErrorReply):
                self._refused(request_id, request, message)
                return
            self._check_result(request_id, request, message)
        except ProtocolError as error:
            logger.warning("ignoring an invalid reply from worker %s to request %d: %s",
                           request.worker, request_id, error)
            return
        if bound is not None:
            self._accept(request, message)
        elif request.held is None:
            request.held = message  # judged when the request completes: who else answered?

    def _refused(self, request_id: int, request: _Request, reply: ErrorReply) -> None:
        """A worker's refusal: the request ends without a result and its tasks are re-dispatched (:meth:`_on_done`).

        ``BUSY`` (its inbox was full: the request was not even read) costs the tasks no
        attempt, only the worker a pause (its back-off); any other refusal counts as an
        attempt, and is named by the :class:`DispatchError` of a task that runs out of
        ``max_attempts`` (a problem or a request beyond every worker's limits so ends
        the batch with the workers' reason, after ``max_attempts`` requests).
        """
        if reply.code is ErrorCode.BUSY:
            logger.info("worker %s is busy (request %d not read): sending its task(s) again", request.worker,
                        request_id)
            for task_id in request.task_ids:
                task = self._tasks.get(task_id)
                if task is not None and task.attempts > 0:
                    task.attempts -= 1
            return
        logger.warning("worker %s refused request %d: %s: %s", request.worker, request_id, reply.code.value,
                       reply.message)
        for task_id in request.task_ids:
            task = self._tasks.get(task_id)
            if task is not None:
                task.refusal = f"worker {request.worker}: {reply.code.value}: {reply.message}"[:1000]

    def _check_result(self, request_id: int, request: _Request, result: EvaluationResult) -> None:
        if result.request_id != request_id or result.problem_hash != self.problem_hash:
            raise ProtocolError(f"reply is for request {result.request_id} of problem {result.problem_hash[:12]}")
        if result.worker != request.worker:
            raise ProtocolError(f"reply names worker {result.worker!r}")
        if sorted(r.task_id for r in result.results) != sorted(request.task_ids):
            raise ProtocolError("reply does not answer exactly the request's tasks")
        size = self.problem.network.size
        n_costs = len(self.problem.objectives.costs)
        for item in result.results:
            if len(item.costs) != n_costs or len(item.omega) != size or len(item.amplitude) != size:
                raise ProtocolError(f"task {item.task_id}: wrong number of costs, frequencies or amplitudes")

    def _accept(self, request: _Request, result: EvaluationResult) -> None:
        request.answered = True
        for item in result.results:
            task = self._tasks.get(item.task_id)
            if task is None or item.task_id in self._outcomes:
                continue  # a duplicate, or a task of an earlier batch
            # The worker it was sent to, not the name the reply gives itself (checked equal anyway).
            self._outcomes[item.task_id] = Outcome(
                evaluation=item.evaluation(task.law), worker=request.worker, duration=result.duration)

    def _judge_held(self, request_id: int, request: _Request, done_at: float) -> None:
        """An unnamed worker's result: accepted only if the request completed and one session alone answered.

        Completed: Zenoh ended the query because every session it reached had finished,
        before its timeout. A query that timed out (or was cancelled: the worker went or
        became contested) may have left a slower session unheard, so its one answer
        proves nothing.
        """
        timed_out = done_at - request.sent_at >= self.settings.request_timeout
        if request.released or timed_out:
            self._reject(request_id, request, None, "its worker's session is not named by any router and the "
                         "request " + ("was withdrawn" if request.released else
                                       f"timed out after {self.settings.request_timeout:g} s") +
                         " before every session it reached had finished: a later answer would have gone unseen")
        elif len(request.repliers) == 1:
            self._accept(request, request.held)
        else:
            self._reject(request_id, request, None, f"{len(request.repliers)} sessions answered on the worker's "
                         f"key ({', '.join(sorted(map(str, request.repliers)))}) and no router says which "
                         "holds its token")

    def _on_done(self, request_id: int, done_at: float) -> None:
        request = self._requests.pop(request_id, None)
        if request is None:
            return
        if request.held is not None:
            self._judge_held(request_id, request, done_at)
        state = self._workers.get(request.worker)
        if state is not None:
            state.inflight.discard(request_id)
            if request.answered:
                state.failures = 0
            else:
                state.failures += 1
                state.cooldown_until = time.monotonic() + min(0.05 * 2 ** state.failures, 2.0)
        if request.released:
            return
        request.released = True
        requeued = self._release(request)
        if not request.answered and requeued:
            logger.warning("no valid reply from worker %s to request %d (timed out, refused, invalid, or over "
                           "max_message_size and dropped): re-dispatching %d task(s)",
                           request.worker, request_id, len(requeued))
            self._emit(WorkerEventKind.REDISPATCH, request.worker, task_ids=requeued, request_ids=(request_id,),
                       reason="no valid reply (timed out, refused, invalid, or dropped as too large)")

    def _expire_overdue(self) -> None:
        """A request whose completion never came (should not happen): treat it as done (timed out)."""
        limit = time.monotonic() - self.settings.request_timeout - 5.0
        for request_id, request in list(self._requests.items()):
            if request.sent_at < limit:
                logger.warning("request %d to worker %s never completed; giving it up", request_id, request.worker)
                self._on_done(request_id, math.inf)

    def _assign(self) -> None:
        now = time.monotonic()
        while self._pending:
            ready = [name for name, w in self._workers.items()
                     if w.standing.usable and len(w.inflight) < self.settings.credits and w.cooldown_until <= now]
            if not ready:
                return
            ready.sort()
            self._rotation += 1
            offset = self._rotation % len(ready)
            ready = ready[offset:] + ready[:offset]
            worker = min(ready, key=lambda name: len(self._workers[name].inflight))
            share = math.ceil(len(self._pending) / (self._usable_count() * self.settings.credits))
            count = max(1, min(self.settings.batch_size, share))
            task_ids = tuple(self._pending.popleft() for _ in range(min(count, len(self._pending))))
            self._send(worker, task_ids)

    def _send(self, worker: str, task_ids: tuple[int, ...]) -> None:
        request_id = next(self._request_ids)
        for task_id in task_ids:
            task = self._tasks[task_id]
            task.queued = False
            task.holders += 1
            task.attempts += 1
        request = EvaluationRequest(
            request_id=request_id, problem_hash=self.problem_hash,
            candidates=tuple(Candidate.of(task_id, self._tasks[task_id].law) for task_id in task_ids),
        )
        state = self._workers[worker]
        self._requests[request_id] = _Request(worker=worker, task_ids=task_ids, sent_at=time.monotonic(),
                                              session=state.session if state.standing is _Standing.BOUND else None)
        state.inflight.add(request_id)
        events = self._events
        try:
            self._bus.request(
                eval_key(worker, self._namespace), request.to_bytes(),
                on_reply=lambda payload, origin: events.put(("reply", request_id, payload, origin)),
                on_done=lambda: events.put(("done", request_id, time.monotonic())),
                timeout=self.settings.request_timeout, cancel=state.cancel,
            )
        except Exception as error:  # Zenoh refused to send: handle it as a request without reply
            logger.warning("sending request %d to worker %s failed: %s", request_id, worker, error)
            events.put(("done", request_id, math.inf))
        if self._on_send is not None:
            self._on_send(worker, len(task_ids))


class DispatchedEvaluator:
    """The :class:`~crystalbox.evaluator.Evaluator` of a bus: laws go to whichever workers are connected.

    One :class:`Dispatcher` per problem, opened on the problem's first batch and kept
    (its problem stays served, its watcher keeps the workers known) until :meth:`close`,
    or until ``open_problems`` others have been used since (the analysis sweeps hundreds
    of variants of a problem; each open dispatcher holds bus declarations)::

        with Bus.client(endpoint) as bus, DispatchedEvaluator(bus, timeout=600.0) as evaluator:
            evaluations = evaluator.evaluate(problem, laws)

    Parameters
    ----------
    bus
        An open bus (a client, or the embedded router); it must outlive this evaluator.
    namespace
        Key prefix shared with the workers.
    settings
        Batching, credits, timeouts of each dispatcher; ``settings.worker_wait`` makes an
        evaluation with no usable worker connected for that long raise :class:`NoWorkers`.
    timeout
        The deadline of one :meth:`evaluate` call when it gives none (None: no deadline;
        with no worker the dispatcher then waits, warning every ``settings.idle_warning`` s).
    on_send, on_event, endpoint, give_up, idle_detail
        Handed to each dispatcher (see :class:`Dispatcher`); ``endpoint`` is the router's,
        named in the "no worker connected" message; ``give_up()`` can end a wait for
        workers with :class:`NoWorkers` (say, when every local worker is dead for good),
        ``idle_detail()`` adds to that message and its warning (which workers died, their logs).
    open_problems
        How many problems' dispatchers stay open; the least recently used one is closed
        beyond that.
    """

    def __init__(self, bus: Bus, *, namespace: str = "", settings: DispatchSettings = DispatchSettings(),
                 timeout: float | None = None, on_send: Callable[[str, int], None] | None = None,
                 on_event: Callable[[WorkerEvent], None] | None = None, open_problems: int = 4,
                 endpoint: str | None = None, give_up: Callable[[], str | None] | None = None,
                 idle_detail: Callable[[], str] | None = None) -> None:
        if timeout is not None and not timeout > 0:
            raise ValueError(f"timeout must be > 0 s or None, got {timeout}")
        if open_problems < 1:
            raise ValueError(f"open_problems must be >= 1, got {open_problems}")
        self._open_problems = open_problems
        self._bus = bus
        self._namespace = namespace
        self._settings = settings
        self._timeout = timeout
        self._on_send = on_send
        self._on_event = on_event
        self._endpoint = endpoint
        self._give_up = give_up
        self._idle_detail = idle_detail
        self._dispatchers: collections.OrderedDict[str, Dispatcher] = collections.OrderedDict()
        self._rejected_closed = 0  # rejected replies of the dispatchers closed so far

    def __enter__(self) -> DispatchedEvaluator:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def dispatcher(self, problem: Problem) -> Dispatcher:
        """The dispatcher of ``problem`` (opened now if it is not yet): to wait for workers, say."""
        key = problem_hash(problem)
        if key in self._dispatchers:
            self._dispatchers.move_to_end(key)
            return self._dispatchers[key]
        while len(self._dispatchers) >= self._open_problems:
            _, oldest = self._dispatchers.popitem(last=False)
            self._rejected_closed += oldest.rejected_replies
            oldest.close()
        dispatcher = self._dispatchers[key] = Dispatcher(self._bus, problem, namespace=self._namespace,
                                                         settings=self._settings, on_send=self._on_send,
                                                         on_event=self._on_event, endpoint=self._endpoint,
                                                         give_up=self._give_up, idle_detail=self._idle_detail)
        return dispatcher

    @property
    def rejected_replies(self) -> int:
        """Replies rejected by every dispatcher so far (:attr:`Dispatcher.rejected_replies`)."""
        return self._rejected_closed + sum(d.rejected_replies for d in self._dispatchers.values())

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on the workers; the evaluations in the order of ``laws``.

        Raises
        ------
        NoWorkers
            If no usable worker has been connected for ``settings.worker_wait`` seconds, or
            ``give_up()`` said to stop waiting.
        DispatchError
            If the deadline (``timeout``, else the evaluator's) passes, or a task keeps failing.
        """
        return self.dispatcher(problem).evaluate(laws, timeout=self._timeout if timeout is None else timeout)

    def close(self) -> None:
        """Close every dispatcher (withdraw the problems, cancel what is in flight)."""
        dispatchers, self._dispatchers = self._dispatchers, collections.OrderedDict()
        for dispatcher in dispatchers.values():
            self._rejected_closed += dispatcher.rejected_replies
            dispatcher.close()
