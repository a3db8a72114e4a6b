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
- *Faults*: when a worker's token disappears its in-flight requests are cancelled (one
  Zenoh cancellation token per worker) and their tasks re-dispatched at once; a request
  that ends without a valid reply (timeout, error reply, invalid reply, or a reply Zenoh
  dropped for exceeding ``max_message_size``) is re-dispatched too, and that worker
  backs off briefly. Results are accepted once per task id; late and duplicate replies
  are ignored. A task that failed ``max_attempts`` times raises :class:`DispatchError`.
- *No worker*: a warning is logged every ``idle_warning`` seconds instead of a silent hang.
- *Events*: ``on_event`` receives a :class:`WorkerEvent` for each worker joining, leaving,
  lost with requests in flight, and each request re-dispatched (the coordinator logs them
  to ``/worker``). Liveliness changes are stamped when Zenoh reports them and handed over
  on the dispatching thread, so a callback may write to a log that thread owns.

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

from .bus import Bus, Cancel, Declaration
from ..errors import CrystalboxError, ProtocolError
from ..evaluation import Evaluation
from ..expression import ControlLaw
from .keys import eval_key, problem_key, worker_from_token_key, workers_selector
from ..problem import Problem
from .protocol import (
    Candidate,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    decode_message,
    problem_hash,
)

logger = logging.getLogger(__name__)


class DispatchError(CrystalboxError):
    """A batch cannot be completed: a task failed too often, or the deadline passed."""


@dataclass(frozen=True, slots=True, kw_only=True)
class DispatchSettings:
    """How work is cut and how long to wait.

    ``request_timeout`` bounds one request (seconds); ``idle_warning`` is the period of
    the "no worker connected" message; ``max_reply_bytes`` is checked before decoding.
    """

    batch_size: int = 4
    credits: int = 2
    request_timeout: float = 60.0
    idle_warning: float = 5.0
    max_attempts: int = 5
    max_reply_bytes: int = 4 * 1024 * 1024

    def __post_init__(self) -> None:
        for name in ("batch_size", "credits", "max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"DispatchSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("request_timeout", "idle_warning"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DispatchSettings.{name} must be > 0, got {getattr(self, name)}")


class WorkerEventKind(enum.StrEnum):
    """What happened to a worker, as the dispatcher saw it."""

    JOIN = "join"  # its liveliness token appeared
    LEAVE = "leave"  # its token went with nothing in flight
    LOST = "lost"  # its token went with requests in flight: their tasks were re-dispatched
    REDISPATCH = "redispatch"  # a request ended without a valid reply: its tasks were re-dispatched


@dataclass(frozen=True, slots=True, kw_only=True)
class WorkerEvent:
    """One worker event: kind, worker id, wall time (ns since the epoch), the tasks handed back.

    ``task_ids`` are the dispatcher's task ids re-queued by this event (empty for join and
    leave); ``request_ids`` the requests concerned; ``live`` the workers the dispatcher
    holds after the event; ``reason`` a sentence for lost and re-dispatched work.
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


@dataclass(slots=True)
class _Worker:
    cancel: Cancel = field(default_factory=Cancel)
    inflight: set[int] = field(default_factory=set)
    failures: int = 0
    cooldown_until: float = 0.0


@dataclass(slots=True)
class _Request:
    worker: str
    task_ids: tuple[int, ...]
    sent_at: float
    answered: bool = False
    released: bool = False  # its tasks were already handed back (worker lost)


@dataclass(slots=True)
class _Task:
    index: int
    law: ControlLaw
    attempts: int = 0
    holders: int = 0  # requests in flight that contain it
    queued: bool = True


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
    """

    def __init__(self, bus: Bus, problem: Problem, *, namespace: str = "",
                 settings: DispatchSettings = DispatchSettings(),
                 on_send: Callable[[str, int], None] | None = None,
                 on_event: Callable[[WorkerEvent], None] | None = None) -> None:
        self.problem = problem
        self.problem_hash = problem_hash(problem)
        self.settings = settings
        self._bus = bus
        self._namespace = namespace
        self._on_send = on_send
        self._on_event = on_event
        self._events: queue.Queue = queue.Queue()
        self._live: set[str] = set()
        self._live_changed = threading.Condition()
        self._workers: dict[str, _Worker] = {}
        self._requests: dict[int, _Request] = {}
        self._request_ids = itertools.count(1)
        self._task_ids = itertools.count(1)
        self._tasks: dict[int, _Task] = {}
        self._pending: collections.deque[int] = collections.deque()
        self._outcomes: dict[int, Outcome] = {}
        self._busy = threading.Lock()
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
        with self._live_changed:
            self._live.add(worker)
            self._live_changed.notify_all()
        self._events.put(("join", worker, time.time_ns()))

    def _left(self, key: str) -> None:
        try:
            worker = worker_from_token_key(key, self._namespace)
        except ProtocolError:
            return
        with self._live_changed:
            self._live.discard(worker)
            self._live_changed.notify_all()
        self._events.put(("leave", worker, time.time_ns()))

    # ------------------------------------------------------------ public

    def workers(self) -> frozenset[str]:
        """The workers whose liveliness tokens are present now."""
        with self._live_changed:
            return frozenset(self._live)

    def wait_for_workers(self, count: int, timeout: float) -> bool:
        """Wait until at least ``count`` workers are live; False if ``timeout`` s pass first."""
        return self.wait_for(lambda live: len(live) >= count, timeout)

    def wait_for(self, condition: Callable[[frozenset[str]], bool], timeout: float) -> bool:
        """Wait until ``condition(live workers)`` holds; False if ``timeout`` s pass first."""
        with self._live_changed:
            return self._live_changed.wait_for(lambda: condition(frozenset(self._live)), timeout=timeout)

    def evaluate(self, laws: Sequence[ControlLaw], *, timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on the workers; the evaluations in the order of ``laws``.

        Raises
        ------
        DispatchError
            If ``timeout`` seconds pass, or a task fails ``max_attempts`` times.
        """
        return [outcome.evaluation for outcome in self.evaluate_outcomes(laws, timeout=timeout)]

    def evaluate_outcomes(self, laws: Sequence[ControlLaw], *, timeout: float | None = None) -> list[Outcome]:
        """As :meth:`evaluate`, with the worker and duration of each result."""
        with self._busy:
            return self._run(list(laws), timeout)

    # ------------------------------------------------------------ the dispatching thread

    def _run(self, laws: list[ControlLaw], timeout: float | None) -> list[Outcome]:
        started = time.monotonic()
        deadline = None if timeout is None else started + timeout
        self._tasks = {next(self._task_ids): _Task(index=i, law=law) for i, law in enumerate(laws)}
        self._pending = collections.deque(self._tasks)
        self._outcomes: dict[int, Outcome] = {}
        next_warning = started + self.settings.idle_warning
        try:
            while len(self._outcomes) < len(self._tasks):
                self._assign()
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    raise DispatchError(f"{len(self._tasks) - len(self._outcomes)} of {len(self._tasks)} "
                                        f"evaluations still missing after {timeout} s")
                if self._pending and not self._workers:
                    if now >= next_warning:
                        logger.warning("no worker connected (namespace %r): %d evaluations waiting; start one "
                                       "with `crystalbox worker --connect <router endpoint>`",
                                       self._namespace, len(self._pending))
                        next_warning = now + self.settings.idle_warning
                elif self._workers:
                    next_warning = now + self.settings.idle_warning
                wait = min(next_warning - now, 1.0)
                cooling = [w.cooldown_until for w in self._workers.values() if w.cooldown_until > now]
                if self._pending and cooling:
                    wait = min(wait, min(cooling) - now)
                if deadline is not None:
                    wait = min(wait, deadline - now)
                try:
                    event = self._events.get(timeout=max(wait, 0.001))
                except queue.Empty:
                    self._expire_overdue()
                    continue
                self._handle(event)
                while True:  # drain what is already there before sending again
                    try:
                        self._handle(self._events.get_nowait())
                    except queue.Empty:
                        break
            ordered: list[Outcome] = [None] * len(laws)  # type: ignore[list-item]
            for task_id, outcome in self._outcomes.items():
                ordered[self._tasks[task_id].index] = outcome
            return ordered
        finally:
            self._tasks = {}
            self._pending = collections.deque()

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "join":
            self._on_join(event[1], event[2])
        elif kind == "leave":
            self._on_leave(event[1], event[2])
        elif kind == "reply":
            self._on_reply(event[1], event[2])
        else:
            self._on_done(event[1])

    def _emit(self, kind: WorkerEventKind, worker: str, at: int | None = None, *, task_ids: Sequence[int] = (),
              request_ids: Sequence[int] = (), reason: str | None = None) -> None:
        if self._on_event is not None:
            self._on_event(WorkerEvent(kind=kind, worker=worker, time=time.time_ns() if at is None else at,
                                       task_ids=tuple(task_ids), request_ids=tuple(request_ids),
                                       live=len(self._workers), reason=reason))

    def _on_join(self, worker: str, at: int) -> None:
        if worker not in self._workers:
            self._workers[worker] = _Worker()
            logger.info("worker %s joined (%d live)", worker, len(self._workers))
            self._emit(WorkerEventKind.JOIN, worker, at)

    def _on_leave(self, worker: str, at: int) -> None:
        state = self._workers.pop(worker, None)
        if state is None:
            return
        state.cancel.cancel()
        handed_back: list[int] = []
        for request_id in sorted(state.inflight):
            request = self._requests.get(request_id)
            if request is not None and not request.released:
                request.released = True
                handed_back += self._release(request)
        logger.warning("worker %s lost with %d request(s) in flight; re-dispatching %d task(s) (%d live)",
                       worker, len(state.inflight), len(handed_back), len(self._workers))
        if not state.inflight:
            self._emit(WorkerEventKind.LEAVE, worker, at)
            return
        self._emit(WorkerEventKind.LOST, worker, at, task_ids=handed_back, request_ids=sorted(state.inflight),
                   reason=f"liveliness token withdrawn with {len(state.inflight)} request(s) in flight")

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
                raise DispatchError(f"candidate {task.index} failed on {task.attempts} attempts; last on "
                                    f"worker {request.worker}")
            task.queued = True
            self._pending.appendleft(task_id)
            requeued.append(task_id)
        return requeued

    def _on_reply(self, request_id: int, payload: bytes) -> None:
        request = self._requests.get(request_id)
        if request is None:
            logger.debug("ignoring a late reply to request %d", request_id)
            return
        try:
            message = decode_message(payload, max_bytes=self.settings.max_reply_bytes,
                                     expect=(EvaluationResult, ErrorReply))
            if isinstance(message, ErrorReply):
                logger.warning("worker %s refused request %d: %s: %s", request.worker, request_id,
                               message.code.value, message.message)
                return
            self._accept(request_id, request, message)
        except ProtocolError as error:
            logger.warning("ignoring an invalid reply from worker %s to request %d: %s",
                           request.worker, request_id, error)

    def _accept(self, request_id: int, request: _Request, result: EvaluationResult) -> None:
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
        request.answered = True
        for item in result.results:
            task = self._tasks.get(item.task_id)
            if task is None or item.task_id in self._outcomes:
                continue  # a duplicate, or a task of an earlier batch
            self._outcomes[item.task_id] = Outcome(
                evaluation=item.evaluation(task.law), worker=result.worker, duration=result.duration)

    def _on_done(self, request_id: int) -> None:
        request = self._requests.pop(request_id, None)
        if request is None:
            return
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
        """A request whose completion never came (should not happen): treat it as done."""
        limit = time.monotonic() - self.settings.request_timeout - 5.0
        for request_id, request in list(self._requests.items()):
            if request.sent_at < limit:
                logger.warning("request %d to worker %s never completed; giving it up", request_id, request.worker)
                self._on_done(request_id)

    def _assign(self) -> None:
        now = time.monotonic()
        while self._pending:
            ready = [name for name, w in self._workers.items()
                     if len(w.inflight) < self.settings.credits and w.cooldown_until <= now]
            if not ready:
                return
            ready.sort()
            self._rotation += 1
            offset = self._rotation % len(ready)
            ready = ready[offset:] + ready[:offset]
            worker = min(ready, key=lambda name: len(self._workers[name].inflight))
            share = math.ceil(len(self._pending) / (len(self._workers) * self.settings.credits))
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
        self._requests[request_id] = _Request(worker=worker, task_ids=task_ids, sent_at=time.monotonic())
        state.inflight.add(request_id)
        events = self._events
        try:
            self._bus.request(
                eval_key(worker, self._namespace), request.to_bytes(),
                on_reply=lambda payload: events.put(("reply", request_id, payload)),
                on_done=lambda: events.put(("done", request_id)),
                timeout=self.settings.request_timeout, cancel=state.cancel,
            )
        except Exception as error:  # Zenoh refused to send: handle it as a request without reply
            logger.warning("sending request %d to worker %s failed: %s", request_id, worker, error)
            events.put(("done", request_id))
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
        Batching, credits, timeouts of each dispatcher.
    timeout
        The deadline of one :meth:`evaluate` call when it gives none (None: no deadline;
        with no worker the dispatcher then waits, warning every ``settings.idle_warning`` s).
    on_send, on_event
        Handed to each dispatcher (see :class:`Dispatcher`).
    open_problems
        How many problems' dispatchers stay open; the least recently used one is closed
        beyond that.
    """

    def __init__(self, bus: Bus, *, namespace: str = "", settings: DispatchSettings = DispatchSettings(),
                 timeout: float | None = None, on_send: Callable[[str, int], None] | None = None,
                 on_event: Callable[[WorkerEvent], None] | None = None, open_problems: int = 4) -> None:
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
        self._dispatchers: collections.OrderedDict[str, Dispatcher] = collections.OrderedDict()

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
            oldest.close()
        dispatcher = self._dispatchers[key] = Dispatcher(self._bus, problem, namespace=self._namespace,
                                                         settings=self._settings, on_send=self._on_send,
                                                         on_event=self._on_event)
        return dispatcher

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on the workers; the evaluations in the order of ``laws``.

        Raises
        ------
        DispatchError
            If the deadline (``timeout``, else the evaluator's) passes, or a task keeps failing.
        """
        return self.dispatcher(problem).evaluate(laws, timeout=self._timeout if timeout is None else timeout)

    def close(self) -> None:
        """Close every dispatcher (withdraw the problems, cancel what is in flight)."""
        dispatchers, self._dispatchers = self._dispatchers, collections.OrderedDict()
        for dispatcher in dispatchers.values():
            dispatcher.close()
