"""Child processes at the edges: starting crystalbox sub-commands, keeping them running, stopping them.

Every place that starts a process (the coordinator's local worker pool, ``crystalbox
worker --procs N``, the analysis service beside ``crystalbox run --analyze``) goes
through :func:`start_crystalbox`, so that a child runs the *installed* command with the
same interpreter and no ``PYTHONPATH`` set up by hand: what runs in the child is what
``pip install`` put in place, whatever the parent's working directory.

Children do not outlive their parent. Each one inherits the read end of a *lifeline*
pipe whose write end only the parent holds (it is not inheritable, and nobody writes to
it); the kernel closes it when the parent dies, however it dies (SIGKILL included), and
a child that called :func:`exit_with_parent` at start-up reads end-of-file and stops
itself: SIGTERM first (a worker withdraws its token and finishes or abandons the request
in hand), ``os._exit`` if it still runs some seconds later. A pipe rather than
``prctl(PR_SET_PDEATHSIG)``: the death signal fires when the *thread* that forked the child
ends, and a supervisor restarts children from a thread of its own; a pipe lives as long
as the process, and works on every POSIX system.

:class:`Supervisor` keeps ``count`` children running: a child that dies is logged with
its exit code or signal and restarted after a backoff that doubles with each consecutive
death; after :attr:`RestartPolicy.max_crashes` deaths in a row (a child that ran for
:attr:`RestartPolicy.healthy_after` seconds resets the count) its slot is given up.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

#: The environment variable that hands a child the descriptor of its parent's lifeline.
LIFELINE_ENV = "CRYSTALBOX_PARENT_LIFELINE"
#: Seconds a child gives itself, after the SIGTERM it sends itself when its parent died, before it exits anyway.
ORPHAN_GRACE = 10.0

_lifeline_lock = threading.Lock()
_lifeline: tuple[int, int] | None = None  # (read end, for the children; write end, held until this process ends)


def crystalbox_command() -> list[str]:
    """The command that runs ``crystalbox``: the console script beside ``sys.executable`` if present.

    Otherwise ``[sys.executable, "-m", "crystalbox.cli"]``, the same program run by the
    same interpreter (an install without scripts, e.g. ``pip install --no-deps -t``).
    """
    script = Path(sys.executable).with_name("crystalbox")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "crystalbox.cli"]


def _lifeline_read_end() -> int:
    """The read end of this process's lifeline, made on first use (both ends close only with the process)."""
    global _lifeline
    with _lifeline_lock:
        if _lifeline is None:
            _lifeline = os.pipe()  # neither end inheritable: pass_fds hands the read end to each child alone
        return _lifeline[0]


def start_crystalbox(arguments: Sequence[str], *, log: str | Path | None = None,
                     environment: Mapping[str, str] | None = None, append: bool = False) -> subprocess.Popen:
    """Start ``crystalbox <arguments>`` as a child process, tied to this one by its lifeline.

    Parameters
    ----------
    arguments
        The sub-command and its options, e.g. ``["worker", "--connect", endpoint, "--procs", "1"]``.
    log
        A file for the child's stdout and stderr (created with its directory, truncated
        unless ``append``). A file, not a pipe: nobody drains a pipe, and a full one blocks
        the child. None: the child writes to this process's stdout and stderr.
    environment
        Variables set for the child on top of this process's environment.
    append
        Append to ``log`` (a restarted child after the output of the one that died).

    Returns
    -------
    subprocess.Popen
        The child; stdin is ``/dev/null``; with a ``log``, in a process group of its own
        (a terminal's Ctrl-C is this process's to pass on). Stop it with :func:`stop_processes`. A child
        that calls :func:`exit_with_parent` stops when this process dies.

    Raises
    ------
    OSError
        If the log file cannot be created or the command cannot be started.
    """
    command = [*crystalbox_command(), *arguments]
    lifeline = _lifeline_read_end()
    env = {**os.environ, **(environment or {}), LIFELINE_ENV: str(lifeline)}
    if log is None:  # it shares the terminal, and so this process group (a background group may not write there)
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, env=env, pass_fds=(lifeline,))
    # A child with its own log gets its own process group: a Ctrl-C at the terminal reaches
    # this process alone, which then stops its children in order.
    path = Path(log)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The child holds its own copy of the descriptor: ours is closed as soon as it has started.
    with open(path, "ab" if append else "wb") as output:
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT, env=env,
                                pass_fds=(lifeline,), process_group=0)


def exit_with_parent(grace: float = ORPHAN_GRACE) -> bool:
    """In a child of :func:`start_crystalbox`: stop this process when its parent dies.

    A daemon thread blocks on the lifeline the parent handed over; at end-of-file (the
    parent is gone) it sends this process SIGTERM, so that its own handlers stop it
    cleanly, and calls ``os._exit(1)`` if the process still runs ``grace`` seconds later.
    Call it first thing in a long-running command. The variable is removed from the
    environment, so that a grandchild is tied to its own parent, not to this one's.

    Returns
    -------
    bool
        Whether this process was started with a lifeline (False: nothing to watch).
    """
    value = os.environ.pop(LIFELINE_ENV, None)
    if not value:
        return False
    try:
        descriptor = int(value)
        if not stat.S_ISFIFO(os.fstat(descriptor).st_mode):
            raise ValueError("not a pipe")
        os.set_inheritable(descriptor, False)
    except (ValueError, OSError) as error:
        logger.warning("ignoring %s=%r: %s", LIFELINE_ENV, value[:20], error)
        return False
    threading.Thread(target=_watch_lifeline, args=(descriptor, grace), name="lifeline", daemon=True).start()
    return True


def _watch_lifeline(descriptor: int, grace: float) -> None:
    try:
        while os.read(descriptor, 1):  # nobody writes: this returns only at end-of-file
            pass
    except OSError as error:
        logger.warning("lifeline read failed (%s): treating the parent as gone", error)
    logger.warning("process %d: the parent process is gone; stopping", os.getpid())
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace)  # a deadline for the process's own clean stop, not a synchronisation
    logger.error("process %d: still running %.0f s after its parent died; exiting", os.getpid(), grace)
    os._exit(1)


def stop_processes(processes: Sequence[subprocess.Popen], timeout: float) -> list[int]:
    """SIGTERM every process still running, wait for each, SIGKILL any that outlives ``timeout``.

    SIGTERM first so that a worker can withdraw its liveliness token and close its
    session; SIGKILL only for one that hangs.

    Returns
    -------
    list[int]
        The exit codes, in the order of ``processes``.
    """
    for process in processes:
        if process.poll() is None:
            process.terminate()
    for process in processes:
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            logger.warning("process %d did not stop in %.0f s: killing it", process.pid, timeout)
            process.kill()
            process.wait()
    return [process.returncode for process in processes]


def describe_exit(code: int) -> str:
    """``exit code 3`` or ``killed by SIGKILL``, from a :attr:`subprocess.Popen.returncode`."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


@dataclass(frozen=True, slots=True, kw_only=True)
class RestartPolicy:
    """When a :class:`Supervisor` restarts a child that died, and when it gives up.

    Parameters
    ----------
    first_delay
        Seconds between a first death and its restart; each consecutive death doubles it.
    max_delay
        The most seconds between a death and its restart.
    max_crashes
        Consecutive deaths after which the child is not restarted again.
    healthy_after
        A child that ran this many seconds before it died was healthy: its death counts
        as the first of a new series (so a long-lived worker killed once a day is always restarted).
    """

    first_delay: float = 1.0
    max_delay: float = 30.0
    max_crashes: int = 5
    healthy_after: float = 60.0

    def __post_init__(self) -> None:
        if not 0 <= self.first_delay <= self.max_delay:
            raise ValueError(f"RestartPolicy needs 0 <= first_delay <= max_delay, got {self.first_delay}, "
                             f"{self.max_delay}")
        if self.max_crashes < 1:
            raise ValueError(f"RestartPolicy.max_crashes must be >= 1, got {self.max_crashes}")
        if not self.healthy_after >= 0:
            raise ValueError(f"RestartPolicy.healthy_after must be >= 0, got {self.healthy_after}")

    def delay(self, crashes: int) -> float:
        """Seconds before the restart that follows the ``crashes``-th consecutive death."""
        return min(self.first_delay * 2 ** (crashes - 1), self.max_delay)


@dataclasses.dataclass
class _Slot:
    index: int
    log: Path | None
    process: subprocess.Popen
    started: float
    crashes: int = 0
    restart_at: float | None = None  # set while the slot waits out its backoff
    given_up: bool = False
    last_exit: str = ""


class Supervisor:
    """Keeps ``count`` children of ``crystalbox <arguments>`` running until :meth:`stop`.

    A thread of its own polls the children (every ``poll`` seconds); each death is logged
    (a warning with the exit code or signal, how long the child ran, when it restarts),
    each restart too, and each given-up slot as an error. Use it as a context manager, or
    :meth:`start` and :meth:`stop`.

    Parameters
    ----------
    arguments
        The sub-command and its options for every child.
    count
        How many children to keep (0: none).
    name
        What the children are, for the log ("local worker", "worker process").
    log_dir
        One log per child slot, ``<log_dir>/worker-<i>.log`` (a restart appends to it);
        None: the children write to this process's stdout and stderr.
    environment
        Variables set for the children (:func:`start_crystalbox`).
    policy
        Backoff and give-up rules.
    """

    def __init__(self, arguments: Sequence[str], count: int, *, name: str = "child", log_dir: Path | None = None,
                 environment: Mapping[str, str] | None = None, policy: RestartPolicy = RestartPolicy(),
                 poll: float = 0.2) -> None:
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        self.arguments = list(arguments)
        self.count = count
        self.name = name
        self.log_dir = log_dir
        self.environment = dict(environment or {})
        self.policy = policy
        self._poll = poll
        self._slots: list[_Slot] = []
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _log_path(self, index: int) -> Path | None:
        return None if self.log_dir is None else self.log_dir / f"worker-{index}.log"

    def start(self) -> None:
        """Start every child and the thread that watches them.

        Raises
        ------
        OSError
            If a child cannot be started (those already started are stopped).
        """
        try:
            for index in range(self.count):
                log = self._log_path(index)
                process = start_crystalbox(self.arguments, log=log, environment=self.environment)
                self._slots.append(_Slot(index=index, log=log, process=process, started=time.monotonic()))
        except BaseException:
            stop_processes([slot.process for slot in self._slots], 10.0)
            raise
        if self._slots:
            self._thread = threading.Thread(target=self._watch, name="supervisor", daemon=True)
            self._thread.start()

    def stop_restarting(self) -> None:
        """Restart no child from now on: the deaths that follow are the stop's (a signal the
        children share with this process, or the one it passes on), expected, and neither
        restarted nor warned about.

        Only sets an event: safe to call from a signal handler.
        """
        self._stopping.set()

    def stop(self, timeout: float = 10.0) -> list[int]:
        """Stop watching, then stop every child (:func:`stop_processes`).

        Returns
        -------
        list[int]
            The exit codes of the children that were stopped here: a slot given up, or
            waiting out its backoff, had no child running, and its last death (already
            logged) is not the stop's.
        """
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            running = [slot for slot in self._slots if not slot.given_up and slot.restart_at is None]
            stop_processes([slot.process for slot in self._slots], timeout)
            return [slot.process.returncode for slot in running]

    @property
    def processes(self) -> list[subprocess.Popen]:
        """The current child of each slot (a dead one until its restart)."""
        with self._lock:
            return [slot.process for slot in self._slots]

    @property
    def exhausted(self) -> bool:
        """Whether every slot was given up: no child runs, and none will be started again."""
        with self._lock:
            return bool(self._slots) and all(slot.given_up for slot in self._slots)

    def failures(self) -> list[str]:
        """One line per slot that was given up: which, how its last child ended, its log."""
        with self._lock:
            return [f"{self.name} {slot.index}: {slot.last_exit}" + (f" (log {slot.log})" if slot.log else "")
                    for slot in self._slots if slot.given_up]

    def _watch(self) -> None:
        while not self._stopping.wait(self._poll):
            with self._lock:
                if self._stopping.is_set():
                    return
                for slot in self._slots:
                    if slot.given_up:
                        continue
                    if slot.restart_at is None:
                        code = slot.process.poll()
                        if code is not None:
                            self._died(slot, code)
                    elif time.monotonic() >= slot.restart_at:
                        self._restart(slot)

    def _died(self, slot: _Slot, code: int) -> None:
        ran = time.monotonic() - slot.started
        if ran >= self.policy.healthy_after:
            slot.crashes = 0
        slot.crashes += 1
        slot.last_exit = describe_exit(code)
        where = f"; log {slot.log}" if slot.log else ""
        if slot.crashes >= self.policy.max_crashes:
            slot.given_up = True
            logger.error("%s %d (pid %d) died after %.1f s: %s; %d deaths in a row, not restarting it%s",
                         self.name, slot.index, slot.process.pid, ran, slot.last_exit, slot.crashes, where)
            return
        delay = self.policy.delay(slot.crashes)
        slot.restart_at = time.monotonic() + delay
        logger.warning("%s %d (pid %d) died after %.1f s: %s; restarting it in %.0f s (death %d of %d in a row)%s",
                       self.name, slot.index, slot.process.pid, ran, slot.last_exit, delay, slot.crashes,
                       self.policy.max_crashes, where)

    def _restart(self, slot: _Slot) -> None:
        slot.restart_at = None
        try:
            if slot.log is not None:
                with open(slot.log, "ab") as log:
                    log.write(f"--- crystalbox: {self.name} {slot.index} restarted after {slot.last_exit} "
                              f"---\n".encode())
            slot.process = start_crystalbox(self.arguments, log=slot.log, environment=self.environment,
                                            append=True)
        except OSError as error:
            logger.warning("%s %d could not be restarted: %s", self.name, slot.index, error)
            slot.started = time.monotonic()
            self._died(slot, 1)  # counts as a death: the backoff grows, the slot is given up in the end
            return
        slot.started = time.monotonic()
        self.restarts += 1
        logger.warning("%s %d restarted as pid %d", self.name, slot.index, slot.process.pid)
