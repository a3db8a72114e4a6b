"""Work on what a peer sent, in a child process that is killed at a deadline.

A published front's laws are the publisher's choice, and sympy's time grows steeply with
a tree (a 500-node law takes minutes to simplify); nothing stops sympy from another
thread. The analysis service therefore studies each received law in a child process
(:func:`run_isolated`) and kills it at the deadline: the law's stage that was running
fails ("deadline of 600 s exceeded"), the other laws and fronts go on.

The child is forked from multiprocessing's *forkserver* (or spawned where there is none),
never from the service itself, which holds a Zenoh session and its threads. The
forkserver imports :attr:`Isolation.preload` once (sympy, the kernel, the command's
callables), so that a child starts in milliseconds rather than seconds. A child ends as
soon as the service is gone (it watches the service's sentinel); the forkserver ends with
its last child.

What crosses the pipe from the child is JSON, one event a message, checked on receipt
(:class:`Outcome`): progress and log lines, a stage started (its name and title), a stage
finished (:meth:`~analysis.study.StageResult.to_json`), the result (a JSON map the task
defines) or an error. Nothing the child sends is unpickled; the task itself goes to the
child through multiprocessing's pickling between our own processes.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import resource
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from crystalbox.records import json_number
from crystalbox.terminal import printable

from .study import Progress, Stage, StageResult, StageStatus

logger = logging.getLogger(__name__)

#: Largest event a child may send (a law's record with its continuation branches is a few MB).
MAX_EVENT_BYTES = 64 * 1024 * 1024
#: Seconds a child that has sent its result is given to exit before it is killed.
_EXIT_GRACE = 10.0
_LOG_TEXT = 2000
#: The memory a law's process may allocate by default, in MiB: the paper's pair needs
#: under 400 (sympy, the kernel, matplotlib and the simulations included).
DEFAULT_MAX_MEMORY_MB = 2048


@dataclass(frozen=True, slots=True, kw_only=True)
class Isolation:
    """How the analysis of a received law is isolated: deadlines and the child's preloaded modules.

    Parameters
    ----------
    law_deadline
        Seconds one law's whole analysis (and the Arnold tongue of a front) may take,
        from the child's start to its result.
    simplification_deadline
        Seconds the simplification stage of a law may take (sympy; the paper's laws
        take well under one).
    front_deadline
        Seconds the analysis of a whole front (its laws and the Arnold tongue) may take:
        each child's deadline is the smaller of ``law_deadline`` and what is left of it,
        and the laws not reached are reported as not analysed.
    max_memory_mb
        The memory each child may allocate, in MiB (``RLIMIT_DATA``: its heap and
        anonymous mappings, which is what numpy and sympy allocate; shared libraries
        are not counted). An allocation beyond it fails in the child, and the law's
        running stage fails with "memory limit of … MiB exceeded".
    preload
        Modules the forkserver imports once for every child (the command's callables,
        sympy, the kernel); names that fail to import are ignored by multiprocessing.
    """

    law_deadline: float = 600.0
    simplification_deadline: float = 60.0
    front_deadline: float = 7200.0
    max_memory_mb: int = DEFAULT_MAX_MEMORY_MB
    preload: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("law_deadline", "simplification_deadline", "front_deadline"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")
        if isinstance(self.max_memory_mb, bool) or not isinstance(self.max_memory_mb, int) or self.max_memory_mb < 1:
            raise ValueError(f"max_memory_mb must be an integer >= 1, got {self.max_memory_mb!r}")

    @property
    def stage_deadlines(self) -> dict[Stage, float]:
        """The deadlines of single stages (the simplification's)."""
        return {Stage.SIMPLIFICATION: self.simplification_deadline}


class Channel(Protocol):
    """What a task reports through while it runs (in a child: events on the pipe)."""

    def progress(self, text: str) -> None: ...

    def started(self, stage: Stage, title: str) -> None: ...

    def finished(self, result: StageResult) -> None: ...


#: A task: picklable (a module-level function or a frozen dataclass with ``__call__``), run
#: with a :class:`Channel`; it returns a JSON-able map.
Task = Callable[[Channel], Mapping[str, Any]]


@dataclass(frozen=True, slots=True, kw_only=True)
class Outcome:
    """How an isolated task ended.

    Attributes
    ----------
    value
        The task's result (a JSON map), None when it did not finish.
    finished
        The stages it reported finished, in order.
    running
        ``(stage, title)`` of the stage running when it stopped (None if none was).
    failure
        Why it did not finish ("" when it did): a deadline exceeded, an error, or the
        process ending early.
    seconds
        Wall time.
    """

    value: Mapping[str, Any] | None
    finished: tuple[StageResult, ...] = ()
    running: tuple[Stage, str] | None = None
    failure: str = ""
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.value is not None

    def failed_stage(self, fallback: tuple[Stage, str]) -> StageResult:
        """The FAILED result of the stage the task stopped in (``fallback`` when none was running)."""
        stage, title = self.running or fallback
        return StageResult(stage=stage, title=title, status=StageStatus.FAILED, message=self.failure,
                           seconds=self.seconds)


# ------------------------------------------------------------------------- in-process


@dataclass(frozen=True, slots=True)
class _LocalChannel:
    say: Progress

    def progress(self, text: str) -> None:
        self.say(text)

    def started(self, stage: Stage, title: str) -> None:
        pass

    def finished(self, result: StageResult) -> None:
        pass


def run_here(task: Task, *, progress: Progress | None = None) -> Outcome:
    """Run ``task`` in this process, without deadlines (an operator's own data); its errors propagate."""
    started = time.perf_counter()
    value = task(_LocalChannel(progress or (lambda text: None)))
    return Outcome(value=dict(value), seconds=time.perf_counter() - started)


# ------------------------------------------------------------------------------ child


def _context() -> multiprocessing.context.BaseContext:
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return multiprocessing.get_context(method)


def start_forkserver(preload: tuple[str, ...]) -> None:
    """Start the forkserver now, importing ``preload``, so that the first law does not wait for it.

    Call it once, before the first :func:`run_isolated` (the preload list is fixed when
    the forkserver starts); a no-op where there is no forkserver.
    """
    context = _context()
    if context.get_start_method() != "forkserver":
        return
    from multiprocessing import forkserver

    context.set_forkserver_preload(list(preload))
    forkserver.ensure_running()


def _die_with_parent() -> None:
    """End this process at once when the process that started it (the service) dies.

    A thread waits on multiprocessing's sentinel of the parent (readable when it is gone)
    and exits the process, whatever the main thread is doing in sympy. Not
    ``PR_SET_PDEATHSIG``: a forkserver child's parent is the forkserver, which lives as
    long as its children do.
    """
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="crystalbox-parent-watch", daemon=True).start()


def _plain(value: object) -> object:
    """JSON for a numpy scalar (``json_data`` has already made every float finite or a string)."""
    item = getattr(value, "item", None)
    if item is None:
        raise TypeError(f"{type(value).__name__} is not JSON data")
    plain = item()
    return json_number(plain) if isinstance(plain, float) else plain


class _PipeChannel:
    """The child's side: every event one JSON message on the pipe."""

    def __init__(self, connection) -> None:
        self._connection = connection

    def send(self, kind: str, **fields: object) -> None:
        data = json.dumps({"kind": kind, **fields}, allow_nan=False, default=_plain)
        self._connection.send_bytes(data.encode("utf-8"))

    def progress(self, text: str) -> None:
        self.send("progress", text=str(text)[:_LOG_TEXT])

    def started(self, stage: Stage, title: str) -> None:
        self.send("started", stage=str(stage), title=title)

    def finished(self, result: StageResult) -> None:
        self.send("finished", result=result.to_json())


class _PipeHandler(logging.Handler):
    def __init__(self, channel: _PipeChannel) -> None:
        super().__init__()
        self._channel = channel

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._channel.send("log", level=record.levelno, name=record.name[:200],
                               text=record.getMessage()[:_LOG_TEXT])
        except (OSError, ValueError, TypeError):
            pass


def memory_limit_text(megabytes: int) -> str:
    """The failure of a stage that needed more than the child's memory limit."""
    return f"memory limit of {megabytes} MiB exceeded (--max-memory); the analysis process was stopped"


def _limit_memory(megabytes: int) -> None:
    """Cap what this process may allocate (``RLIMIT_DATA``; never above a hard limit already set)."""
    _, hard = resource.getrlimit(resource.RLIMIT_DATA)
    wanted = megabytes * 2**20
    if hard != resource.RLIM_INFINITY:
        wanted = min(wanted, hard)
    resource.setrlimit(resource.RLIMIT_DATA, (wanted, hard))


def _child(connection, task: Task, level: int, max_memory_mb: int | None = None) -> None:
    """The child process: run ``task`` within ``max_memory_mb``, send its result or its error, exit."""
    _die_with_parent()
    channel = _PipeChannel(connection)
    root = logging.getLogger()
    root.handlers[:] = [_PipeHandler(channel)]
    root.setLevel(level)
    if max_memory_mb is not None:
        _limit_memory(max_memory_mb)
    try:
        value = task(channel)
        channel.send("result", value=value)
    except MemoryError:  # what failed to allocate is freed: the message fits
        channel.send("error", text=memory_limit_text(max_memory_mb) if max_memory_mb is not None else "MemoryError")
    except Exception as error:  # the parent records it as the failure of the running stage
        channel.send("error", text=f"{type(error).__name__}: {error}"[:_LOG_TEXT])
    finally:
        connection.close()


# ----------------------------------------------------------------------------- parent


@dataclass(slots=True)
class _Watch:
    """The parent's view of a running child, built from the events it sent."""

    started: float
    finished: list[StageResult] = field(default_factory=list)
    running: tuple[Stage, str] | None = None
    running_since: float = 0.0
    value: Mapping[str, Any] | None = None
    error: str = ""


def _event(data: bytes) -> dict:
    event = json.loads(data.decode("utf-8"))
    if not isinstance(event, dict) or not isinstance(event.get("kind"), str):
        raise ValueError("an event is a map with a kind")
    return event


def _text(event: dict, key: str = "text") -> str:
    value = event.get(key)
    if not isinstance(value, str):
        raise ValueError(f"a {event['kind']} event's {key} is a string")
    return value[:_LOG_TEXT]


def _take(event: dict, watch: _Watch, progress: Progress) -> None:
    """Apply one checked event to ``watch``; ValueError on anything malformed."""
    kind = event["kind"]
    if kind == "progress":
        progress(printable(_text(event)))
    elif kind == "log":
        level = event.get("level")
        level = level if isinstance(level, int) and not isinstance(level, bool) else logging.WARNING
        logger.log(min(max(level, logging.DEBUG), logging.CRITICAL), "%s: %s",
                   printable(_text(event, "name"), max_chars=200), printable(_text(event)))
    elif kind == "started":
        watch.running = (Stage(_text(event, "stage")), _text(event, "title"))
        watch.running_since = time.monotonic()
    elif kind == "finished":
        watch.finished.append(StageResult.from_json(event.get("result")))
        watch.running = None
    elif kind == "result":
        if not isinstance(event.get("value"), dict):
            raise ValueError("a result event's value is a map")
        watch.value = event["value"]
    elif kind == "error":
        watch.error = _text(event)
    else:
        raise ValueError(f"unknown event kind {printable(kind, max_chars=40)!r}")


def _deadline_text(seconds: float, what: str) -> str:
    return f"deadline of {seconds:g} s exceeded ({what}); the analysis process was stopped"


def run_isolated(
    task: Task,
    *,
    deadline: float,
    stage_deadlines: Mapping[Stage, float] | None = None,
    max_memory_mb: int | None = None,
    progress: Progress | None = None,
) -> Outcome:
    """Run ``task`` in a child process, killed at ``deadline`` seconds (or a stage's own deadline).

    Parameters
    ----------
    task
        A picklable task (see :data:`Task`).
    deadline
        Seconds from the child's start to its result.
    stage_deadlines
        Seconds a single stage may run, by stage (the simplification's), within ``deadline``.
    max_memory_mb
        The child's memory limit (see :attr:`Isolation.max_memory_mb`); None: none.
    progress
        Receives the child's progress lines, shown through
        :func:`~crystalbox.terminal.printable`; its log records are logged here the same way.

    Returns
    -------
    Outcome
        Never raises for what the child does: a deadline, an error, a crash, a malformed
        event are an outcome without a value and with the failure's text.
    """
    say = progress or (lambda text: None)
    stage_deadlines = dict(stage_deadlines or {})
    context = _context()
    receiving, sending = context.Pipe(duplex=False)
    process = context.Process(target=_child,
                              args=(sending, task, logging.getLogger().getEffectiveLevel(), max_memory_mb),
                              name="crystalbox-analysis", daemon=True)
    watch = _Watch(started=time.monotonic())
    try:
        process.start()
    except BaseException:
        receiving.close()
        sending.close()
        raise
    try:
        sending.close()  # ours: the child holds its own end, and EOF tells us it is gone
        failure = _follow(process, receiving, watch, deadline, stage_deadlines, say, max_memory_mb)
    finally:
        receiving.close()
        if process.is_alive():
            process.kill()
        process.join(5.0)
    if watch.value is not None and not failure:
        return Outcome(value=watch.value, finished=tuple(watch.finished), seconds=time.monotonic() - watch.started)
    return Outcome(value=None, finished=tuple(watch.finished), running=watch.running,
                   failure=failure or "the analysis process ended without a result",
                   seconds=time.monotonic() - watch.started)


def _follow(process, receiving, watch: _Watch, deadline: float, stage_deadlines: Mapping[Stage, float],
            say: Progress, max_memory_mb: int | None = None) -> str:
    """Read the child's events until its result, its end or a deadline; the failure's text ("" if none)."""
    while True:
        now = time.monotonic()
        limit, seconds, what = watch.started + deadline, deadline, "the whole analysis"
        if watch.running is not None and watch.running[0] in stage_deadlines:
            own = stage_deadlines[watch.running[0]]
            if watch.running_since + own < limit:
                limit, seconds, what = watch.running_since + own, own, f"the stage '{watch.running[1]}'"
        if now >= limit:
            process.kill()
            text = _deadline_text(seconds, what)
            logger.warning("analysis process %s killed: %s", process.pid, text)
            return text
        if not receiving.poll(min(limit - now, 1.0)):
            continue
        try:
            data = receiving.recv_bytes(MAX_EVENT_BYTES)
        except EOFError:  # the child is gone
            process.join(_EXIT_GRACE)
            if watch.error:
                return watch.error
            code = process.exitcode
            if max_memory_mb is not None and code in (-signal.SIGSEGV, -signal.SIGABRT, -signal.SIGKILL):
                # Compiled code that cannot allocate aborts or faults instead of raising; the
                # kernel's OOM killer sends SIGKILL.
                return (f"the analysis process ended with exit status {code} before its result "
                        f"(probably: {memory_limit_text(max_memory_mb)})")
            return f"the analysis process ended with exit status {code} before its result"
        except OSError as error:  # an event beyond MAX_EVENT_BYTES
            process.kill()
            return f"the analysis process sent an oversized event: {error}"
        try:
            _take(_event(data), watch, say)
        except (ValueError, UnicodeDecodeError) as error:
            process.kill()
            return f"the analysis process sent a malformed event: {printable(error, max_chars=200)}"
        if watch.value is not None:
            process.join(_EXIT_GRACE)
            return ""
        if watch.error:
            process.join(_EXIT_GRACE)
            return watch.error


__all__ = ["DEFAULT_MAX_MEMORY_MB", "Channel", "Isolation", "Outcome", "Task", "memory_limit_text", "run_here",
           "run_isolated", "start_forkserver"]
