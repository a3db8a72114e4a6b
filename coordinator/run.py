"""One GP run end to end: the evaluator, the observers, the ask/tell loop, ``front.json``.

::

    from coordinator import RunSettings, load_search_config, run
    from workers import LocalEvaluator

    config = load_search_config("examples/sync.toml")
    result = run(config, RunSettings(out_dir="out", workers=2))                   # over the bus
    result = run(config, RunSettings(out_dir="out", workers=0), evaluator=LocalEvaluator())  # in process

Over the bus (``workers`` not 0, or ``no_workers``) the run hosts a Zenoh router
(``tcp/127.0.0.1:7447`` or ``listen``), starts ``workers`` processes of ``crystalbox
worker --connect <endpoint> --procs 1`` through the installed command
(:func:`crystalbox.io.processes.start_crystalbox`; none with ``no_workers``: remote workers
connect to the endpoint instead) and evaluates through a
:class:`~crystalbox.io.dispatch.DispatchedEvaluator`. With ``workers=0`` it evaluates in
this process through the :class:`~crystalbox.evaluator.Evaluator` it is given
(``workers.LocalEvaluator``, the function the workers run; the coordinator does not import
the workers). Either way the loop is :func:`coordinator.search.search`, behind the run's
:class:`~coordinator.cache.EvaluationCache`. Worker processes are stopped as the bus
closes: at the end, on Ctrl-C and on errors.

The run holds ``out_dir`` for its whole length (:class:`crystalbox.io.rundir.RunDirectory`:
an exclusive lock on ``out_dir/.lock``; a second run on it fails at once, naming the
holder). Files written to it: ``front.json`` (byte-identical for the same settings,
whatever evaluates), ``front.txt`` (the table), ``logs/worker-<i>.log`` and ``run.mcap``,
the run log (:mod:`coordinator.runlog`, ``docs/log-format.md``), written by a
:class:`~coordinator.observers.RunLogObserver`. The log is written as
``run.mcap.partial`` and renamed onto ``run.mcap`` once the first evaluations are back
(the router and the workers are up, a resumed history is copied); a run that fails to
start (a busy port, no worker, Ctrl-C) removes it and leaves an old ``run.mcap``
untouched. As the search ends, ``front.json`` and then ``front.txt`` are replaced
atomically, before the log's trajectories and ``/front``. A failed write (disk full, I/O
error) is an :class:`~crystalbox.io.rundir.OutputWriteError` naming the file, what the log
holds and the resume command; the log is then cut back to its last complete generation,
so that it resumes as a killed run's does. Any other failure finishes the log as it is.

``resume=OLD/run.mcap`` continues a killed run from its last complete generation: the
population with its costs, the random state, the generation counter and the cache are
restored from the log, whose history is copied into the new log, and the front is
byte-identical to the uninterrupted run's. A log with no complete generation (killed in
generation 0) restarts the run from its configuration and seed (a fresh run's front);
one damaged where a resume reads is refused first, whatever generations are left
(:func:`coordinator.replay.check_resumable`: damage may be what cost them), and either
way the run must be the logged one (:func:`coordinator.replay.check_same_run`).
:func:`logged_search_config` gives a logged run's configuration, for a resume without
the configuration file (``crystalbox run --resume LOG --out DIR``).

Over the bus, ``worker_wait`` bounds the time the run waits with no worker connected;
then it fails with a :class:`~coordinator.pool.RunError` naming the endpoint, the local
workers that exited with their logs, and the resume command.

As the search ends, with ``trajectory`` given, each final-front law's x(t), ẋ(t) and r(t)
go to ``/trajectory`` (computed here by the injected function, prepared in a background
thread as the run starts). A run over the bus then publishes its final front on
``crystalbox/front`` (:func:`coordinator.publication.publish_front`) before the router
closes, so that a running analysis service picks it up.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import signal
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from crystalbox.evaluator import Evaluator
from crystalbox.expression import ControlLaw
from crystalbox.io.bus import DEFAULT_ROUTER_ENDPOINT, Bus
from crystalbox.io.dispatch import DispatchedEvaluator, NoWorkers
from crystalbox.io.limits import WorkerLimits
from crystalbox.io.protocol import FrontPublication, FrontReceipt, FrontSource
from crystalbox.problem import Problem

from .evolution import Scored
from .observers import (Broadcast, FrontFilesObserver, GenerationRecord, LogPromotionObserver, Progress,
                        ProgressObserver, RunLogObserver, SearchObserver)
from .pool import WORKER_START_TIMEOUT, PoolEvaluator, RunError, WorkerPool
from .publication import publish_front
from .replay import ResumeState, check_resumable, check_same_run, read_run_log, resume_state
from crystalbox.io.rundir import OutputWriteError, RunDirectory, resume_command, sync_file
from .runlog import RunLogWriter, TrajectoryLike, run_record
from .search import SearchOutcome, search
from .settings import RunSettings, SearchConfig
from .settings import logged_search_config as settings_logged_search_config

logger = logging.getLogger(__name__)

PUBLISH_TIMEOUT = 5.0  # seconds to wait for receivers' receipts of the final front

TrajectoryFunction = Callable[[Problem], Callable[[ControlLaw], TrajectoryLike]]


@dataclass(frozen=True, slots=True, kw_only=True)
class RunResult:
    """A finished run: the front (canonical order), per-generation records, totals and files."""

    front: tuple[Scored, ...]
    generations: tuple[GenerationRecord, ...]
    stopped_early: bool
    seed: int
    evaluations: int  # fresh evaluations (cache misses)
    cache_hits: int
    seconds: float
    front_json: Path
    front_table: Path
    run_log: Path | None  # run.mcap, or None with log=False
    log_seconds: float = 0.0  # spent building and writing the log (trajectories included), on the run's thread
    receipts: tuple[FrontReceipt, ...] = ()  # receivers that took the published front (runs over the bus)


def run(config: SearchConfig, settings: RunSettings, *, evaluator: Evaluator | None = None,
        progress: Callable[[Progress], None] | None = None, trajectory: TrajectoryFunction | None = None,
        observers: Sequence[SearchObserver] = (),
        on_send: Callable[[str, int], None] | None = None,
        directory: RunDirectory | None = None) -> RunResult:
    """Run the GP search of ``config`` as ``settings`` say and write its front.

    Parameters
    ----------
    config
        The problem and its ``[gp]`` (:func:`coordinator.settings.load_search_config`; for
        a resume without the file, :func:`logged_search_config`).
    settings
        Where and how: the run directory, workers, overrides, router, resume, log.
    evaluator
        The in-process evaluator, for ``settings.workers == 0`` (and only then): e.g.
        ``workers.LocalEvaluator()``. Runs over the bus build their own.
    progress
        Called with a :class:`~coordinator.observers.Progress` after each evaluated slice of
        a generation, and when the number of connected workers changes.
    trajectory
        ``problem -> trajectory(law)``: the final front's trajectories for ``/trajectory``
        (``workers.fast.fast_trajectory``; None logs none). It is called in a background
        thread as the run starts; the function it returns must be thread-safe.
    observers
        More observers of the loop, told after the log and the progress.
    on_send
        Handed to the dispatcher (instrumentation for tests and benchmarks).
    directory
        ``settings.out_dir`` already held by the caller (``crystalbox run`` holds it before
        it starts the analysis service, whose log is in it); None: the run holds it itself.

    Returns
    -------
    RunResult

    Raises
    ------
    crystalbox.io.rundir.RunDirectoryBusy
        If another run holds ``settings.out_dir``.
    crystalbox.io.rundir.OutputWriteError
        If the log or a front file cannot be written (disk full, I/O error): the message
        names the file, says what the log holds and gives the resume command.
    coordinator.pool.RunError
        If no local worker comes up within ``WORKER_START_TIMEOUT``, all of them die, or
        no worker is connected for ``settings.worker_wait`` seconds (with the resume command).
    crystalbox.io.runlog.CorruptLogError
        If ``settings.resume`` is damaged where a resume reads (also when it holds no
        complete generation: the damage may have held some), naming the last good generation.
    coordinator.replay.RunLogError
        If ``settings.resume`` is not a run log of this problem and these settings.
    ValueError
        If ``evaluator`` is missing for ``workers=0``, or given for a run over the bus, or
        ``directory`` is not ``settings.out_dir`` held.
    """
    if settings.in_process and evaluator is None:
        raise ValueError("workers=0 evaluates in this process: pass evaluator= (e.g. workers.LocalEvaluator())")
    if evaluator is not None and not settings.in_process:
        raise ValueError("an evaluator is for workers=0; a run over the bus dispatches to its workers")
    if directory is not None and (not directory.locked
                                  or directory.path.resolve() != settings.out_dir.resolve()):
        raise ValueError(f"directory= must be {settings.out_dir} held (RunDirectory as a context manager)")
    with contextlib.ExitStack() as stack:
        held = directory if directory is not None else stack.enter_context(RunDirectory(settings.out_dir))
        return _run_in(held, config, settings, evaluator=evaluator, progress=progress, trajectory=trajectory,
                       observers=observers, on_send=on_send)


def logged_search_config(path: str | Path) -> tuple[SearchConfig, str | None]:
    """The configuration of the run logged at ``path`` (overrides included) and its TOML text as logged.

    For ``crystalbox run --resume LOG`` without the configuration file: the configuration
    is rebuilt from the log's ``/run`` record (:func:`coordinator.settings.logged_search_config`).
    Damage elsewhere in the log is not this function's concern: the resume itself refuses
    a log damaged where it reads, with the last good generation
    (:func:`coordinator.replay.check_resumable`).

    Raises
    ------
    crystalbox.io.runlog.CorruptLogError
        If the /run record is lost to damage.
    coordinator.replay.RunLogError
        If the file is not a run log.
    crystalbox.errors.ConfigError
        If its configuration does not rebuild.
    OSError
        If it cannot be read.
    """
    log = read_run_log(path, analysis=False)
    return settings_logged_search_config(log.run, str(path)), log.config_toml


def _run_in(directory: RunDirectory, config: SearchConfig, settings: RunSettings, *, evaluator: Evaluator | None,
            progress: Callable[[Progress], None] | None, trajectory: TrajectoryFunction | None,
            observers: Sequence[SearchObserver], on_send: Callable[[str, int], None] | None) -> RunResult:
    """:func:`run` in its held directory."""
    started = time.perf_counter()
    config = settings.applied(config)
    problem = config.search_problem
    # Read before anything is written: the resume log may be out_dir/run.mcap itself.
    resumed = _resume_from(settings.resume, problem, config)
    run_id = settings.run_id or uuid.uuid4().hex
    # Prepared in the background (a kernel load takes a while, a cold compile tens of
    # seconds), overlapping the search; in a daemon thread, which an interrupted run does
    # not wait for at exit (an executor's thread it would).
    preparing = None if not settings.log or trajectory is None else _in_background(trajectory, problem)
    resumed_from = None if resumed is None else {"path": str(settings.resume.resolve()), "run_id": resumed.run_id,
                                                  "generation": resumed.generation}
    logger.info("run of %s: seed %d, population %d, %d generations, %s", problem.name, config.gp.seed,
                config.gp.population, config.gp.generations,
                "in process" if settings.in_process else "remote workers" if settings.no_workers
                else f"{settings.worker_count} local workers")
    front_files = FrontFilesObserver(directory, problem)
    log = None if not settings.log else _RunLogFile(directory, settings, run_record(
        config, problem, run_id=run_id, config_toml=settings.config_toml, resumed_from=resumed_from))
    watching: list[SearchObserver] = [front_files]  # first: the front is on disk before the log's end
    if log is not None:
        watching += [RunLogObserver(log.writer, run_id=run_id, trajectories=preparing,
                                    points=settings.trajectory_points, preview_points=settings.preview_points,
                                    directory=directory),
                     log.promotion]
    if progress is not None:
        watching.append(ProgressObserver(progress))
    observer = Broadcast([*watching, *observers])
    hint = (lambda: "the run keeps no log (log=False)") if log is None else log.hint
    receipts: tuple[FrontReceipt, ...] = ()
    try:
        if evaluator is not None:
            outcome = search(problem, config.gp, evaluator, observer=observer, resumed=resumed)
        else:
            outcome, receipts = _over_bus(config, problem, settings, observer, resumed, on_send, run_id,
                                          None if log is None else directory.log, hint)
    except OutputWriteError as error:
        if log is not None:
            log.close_after_failure(cut=log.holds(error.path))
        raise error.explained(_after_failed_write(error, front_files, hint)) from error.error
    except KeyboardInterrupt:
        if log is not None:
            log.close_after_failure(cut=False)
        logger.warning("interrupted: %s", hint())
        raise
    except BaseException:
        if log is not None:
            log.close_after_failure(cut=False)
        raise
    if log is not None:
        log.close(front_files)
    records = outcome.records
    front = tuple(outcome.evolution.front())
    return RunResult(
        front=front, generations=records, stopped_early=outcome.evolution.stopped_early, seed=config.gp.seed,
        evaluations=sum(r.evaluated for r in records), cache_hits=sum(r.cache_hits for r in records),
        seconds=time.perf_counter() - started, front_json=front_files.json_path, front_table=front_files.table_path,
        run_log=None if log is None else directory.log, receipts=receipts,
        log_seconds=0.0 if log is None else log.writer.seconds,
    )


def _in_background(function: Callable, *arguments: object) -> concurrent.futures.Future:
    """``function(*arguments)`` in a daemon thread, its result or exception in the future returned."""
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work() -> None:
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(function(*arguments))
        except BaseException as error:  # handed to whoever waits on the future
            future.set_exception(error)

    threading.Thread(target=work, name="trajectories", daemon=True).start()
    return future


def _resume_from(path: Path | None, problem: Problem, config: SearchConfig) -> ResumeState | None:
    """The state to continue from ``path``; None for a fresh run, or a log with no complete generation.

    A log with no complete generation (killed in generation 0) holds nothing to continue:
    the run starts again from the configuration and seed, which must be the logged ones,
    and gives the front of a fresh run.
    """
    if path is None:
        return None
    log = read_run_log(path, analysis=False)
    if log.generations:
        return resume_state(log, problem, config.gp)  # which makes the two checks below first
    # No generation left: damage may have cost them, and a log whose only generations were
    # lost must be refused, not restarted (in place, that would drop them).
    check_resumable(log)
    check_same_run(log, problem, config.gp)
    logger.warning("%s holds no complete generation: the run starts again from its configuration and seed %d",
                   path, config.gp.seed)
    return None


def _after_failed_write(error: OutputWriteError, front_files: FrontFilesObserver,
                        hint: Callable[[], str]) -> str:
    """What a failed write leaves and how to go on, for the one-line error."""
    done = list(front_files.written)
    said = f"{' and '.join(done)} {'is' if len(done) == 1 else 'are'} written; " if done else ""
    if error.path.name in ("front.json", "front.txt"):
        kept = f"{error.path} is unchanged; " if error.path.exists() else ""
        return f"{kept}{said}{hint()} (it writes the front)"
    return f"{said}{hint()}"


class _RunLogFile:
    """The run's log from opening to closing: ``run.mcap.partial``, promoted, cut back after a failed write."""

    def __init__(self, directory: RunDirectory, settings: RunSettings, record: dict) -> None:
        self.directory = directory
        self.resume_source = settings.resume
        self.out_dir = settings.out_dir
        try:
            self.writer = RunLogWriter(directory.partial_log, record)
        except OSError as error:
            directory.discard_log()
            raise OutputWriteError(directory.partial_log, error, self.hint()) from error
        self.promotion = LogPromotionObserver(directory)

    def holds(self, path: Path) -> bool:
        """Whether ``path`` is this log's file (its partial name or its place)."""
        return path in (self.directory.partial_log, self.directory.log)

    def hint(self) -> str:
        """What the log holds now and the command that goes on from it."""
        directory = self.directory
        if directory.promoted:
            command = resume_command(directory.log, self.out_dir)
            if self.promotion.last_generation is None:
                return (f"the log {directory.log} holds no complete generation: `{command}` starts the run again "
                        f"from its configuration and seed")
            return (f"the log {directory.log} holds the run up to generation {self.promotion.last_generation}: "
                    f"resume with `{command}`")
        if self.resume_source is not None:
            return (f"nothing of this run was logged and {self.resume_source} is unchanged: resume with "
                    f"`{resume_command(self.resume_source, self.out_dir)}`")
        return "nothing of this run was logged: start it again"

    def close(self, front_files: FrontFilesObserver) -> None:
        """Finish the log of a search that ended, in place (promoted now if no generation ran).

        Raises
        ------
        OutputWriteError
            If finishing fails: the log is cut back to its last complete generation.
        """
        try:
            self.writer.close()
            self.promotion.promote()
            sync_file(self.directory.current_log)
        except (OSError, OutputWriteError) as error:
            self._cut_back()
            failed = error if isinstance(error, OutputWriteError) else OutputWriteError(self.directory.current_log,
                                                                                         error)
            self._finish_failed()
            raise failed.explained(_after_failed_write(failed, front_files, self.hint)) \
                from error
        logger.info("run log finished: %s", self.directory.log)

    def close_after_failure(self, *, cut: bool) -> None:
        """Finish the log of a search that failed, without letting a second error hide the first.

        ``cut``: the failure was a write of this log; it is cut back to its last complete generation.
        """
        try:
            self.writer.close()
        except Exception as error:  # noqa: BLE001 - after a failed write, the writer may fail in any way
            # (the MCAP library on a stream whose flush failed): the first error is the one to report.
            logger.warning("cannot finish %s (%s): cutting it back to its last complete generation",
                           self.directory.current_log,
                           (error.strerror if isinstance(error, OSError) else None) or repr(error))
            cut = True
        if cut:
            self._cut_back()
        self._finish_failed()

    def _cut_back(self) -> None:
        self.directory.cut_log(self.promotion.complete_size)

    def _finish_failed(self) -> None:
        if not self.directory.promoted:
            self.directory.discard_log()


def _over_bus(config: SearchConfig, problem: Problem, settings: RunSettings, observer: SearchObserver,
              resumed: ResumeState | None, on_send: Callable[[str, int], None] | None, run_id: str,
              log_path: Path | None, hint: Callable[[], str]) -> tuple[SearchOutcome, tuple[FrontReceipt, ...]]:
    """The search through the embedded router and its workers; the final front published before it closes."""
    endpoint = settings.listen or DEFAULT_ROUTER_ENDPOINT
    count = settings.worker_count
    logs = settings.out_dir / "logs"
    dispatch = settings.dispatch if settings.worker_wait is None else dataclasses.replace(
        settings.dispatch, worker_wait=settings.worker_wait)
    # The run's own workers admit its problem whatever its size; remote ones apply their own limits.
    pool = WorkerPool(0 if settings.no_workers else count, endpoint, logs, limits=WorkerLimits().admitting(problem))
    with (Bus.router(endpoint, insecure=settings.insecure) as bus,
          DispatchedEvaluator(bus, settings=dispatch, on_send=on_send, on_event=observer.worker_event,
                              endpoint=endpoint, give_up=pool.give_up_reason,
                              idle_detail=lambda: _local_workers(pool, endpoint) if pool.processes else "") as dispatched,
          pool):
        dispatcher = dispatched.dispatcher(problem)
        try:
            if pool.processes:
                pool.wait_until_up(dispatcher)
            elif settings.workers:  # remote workers: wait for as many as asked for, then go with those present
                if not dispatcher.wait_for_workers(count, WORKER_START_TIMEOUT):
                    logger.warning("%d of %d remote workers connected after %.0f s; going on",
                                   len(dispatcher.workers()), count, WORKER_START_TIMEOUT)
            outcome = search(problem, config.gp, PoolEvaluator(dispatched, dispatcher, pool), observer=observer,
                             resumed=resumed, workers_alive=lambda: len(dispatcher.workers()))
        except NoWorkers as error:  # its message names the endpoint and, through idle_detail, the local workers
            raise RunError(f"{error}; {hint()}") from error
        except RunError as error:
            raise RunError(f"{error}; {hint()}") from error
        receipts: tuple[FrontReceipt, ...] = ()
        if settings.publish:
            records = outcome.records
            publication = FrontPublication.of(
                run_id=run_id, problem=problem, generation=records[-1].generation if records else -1,
                source=FrontSource.RUN, run_log=None if log_path is None else str(log_path.resolve()),
                laws=[(m.law, m.costs, () if m.evaluation is None else m.evaluation.flags)
                      for m in outcome.evolution.front()])
            try:
                receipts = publish_front(bus, publication, timeout=PUBLISH_TIMEOUT)
            except Exception as error:  # the front is on disk either way; a bus failure must not lose it
                logger.warning("publishing the final front failed: %s", error)
        return outcome, receipts


def _local_workers(pool: WorkerPool, endpoint: str) -> str:
    """The run's local workers as the no-worker message names them: which exited, how, and their logs."""
    if not pool.processes:
        return f"start workers with `crystalbox worker --connect {endpoint}`"
    described = []
    for index, process in enumerate(pool.processes):
        code = process.poll()
        log = pool.log_dir / f"worker-{index}.log"
        if code is None:
            described.append(f"worker-{index} running but not connected (log {log})")
        elif code < 0:
            described.append(f"worker-{index} killed by {_signal_name(-code)} (log {log})")
        else:
            described.append(f"worker-{index} exited with code {code} (log {log})")
    return "local workers: " + ", ".join(described)


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"
