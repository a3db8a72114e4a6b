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

Files written to ``out_dir``: ``front.json`` (byte-identical for the same settings,
whatever evaluates), ``front.txt`` (the table), ``logs/worker-<i>.log`` and ``run.mcap``,
the run log (:mod:`coordinator.runlog`, ``docs/log-format.md``), written by a
:class:`~coordinator.observers.RunLogObserver` and finished in a ``finally``.
``resume=OLD/run.mcap`` continues a killed run from its last complete generation: the
population with its costs, the random state, the generation counter and the cache are
restored from the log, whose history is copied into the new log, and the front is
byte-identical to the uninterrupted run's.

As the search ends, with ``trajectory`` given, each final-front law's x(t), ẋ(t) and r(t)
go to ``/trajectory`` (computed here by the injected function, prepared in a background
thread as the run starts). A run over the bus then publishes its final front on
``crystalbox/front`` (:func:`coordinator.publication.publish_front`) before the router
closes, so that a running analysis service picks it up.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from crystalbox.evaluator import Evaluator
from crystalbox.expression import ControlLaw
from crystalbox.io.bus import DEFAULT_ROUTER_ENDPOINT, Bus
from crystalbox.io.dispatch import DispatchedEvaluator
from crystalbox.io.protocol import FrontPublication, FrontReceipt, FrontSource
from crystalbox.problem import CostKind, Problem

from .evolution import Scored
from .front import front_json, front_table
from .observers import Broadcast, GenerationRecord, Progress, ProgressObserver, RunLogObserver, SearchObserver
from .pool import WORKER_START_TIMEOUT, PoolEvaluator, WorkerPool
from .publication import publish_front
from .replay import ResumeState, read_run_log, resume_state
from .runlog import RunLogWriter, TrajectoryLike, run_record
from .search import SearchOutcome, search
from .settings import RunSettings, SearchConfig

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
        on_send: Callable[[str, int], None] | None = None) -> RunResult:
    """Run the GP search of ``config`` as ``settings`` say and write its front.

    Parameters
    ----------
    config
        The problem and its ``[gp]`` (:func:`coordinator.settings.load_search_config`).
    settings
        Where and how: the run directory, workers, overrides, router, resume, log.
    evaluator
        The in-process evaluator, for ``settings.workers == 0`` (and only then): e.g.
        ``workers.LocalEvaluator()``. Runs over the bus build their own.
    progress
        Called with a :class:`~coordinator.observers.Progress` after each evaluated slice of a generation.
    trajectory
        ``problem -> trajectory(law)``: the final front's trajectories for ``/trajectory``
        (``workers.fast.fast_trajectory``; None logs none). It is called in a background
        thread as the run starts; the function it returns must be thread-safe.
    observers
        More observers of the loop, told after the log and the progress.
    on_send
        Handed to the dispatcher (instrumentation for tests and benchmarks).

    Returns
    -------
    RunResult

    Raises
    ------
    coordinator.pool.RunError
        If no local worker comes up within ``WORKER_START_TIMEOUT`` or all of them die.
    coordinator.replay.RunLogError
        If ``settings.resume`` is not a run log of this problem with a complete generation.
    ValueError
        If ``evaluator`` is missing for ``workers=0``, or given for a run over the bus.
    """
    started = time.perf_counter()
    if settings.in_process and evaluator is None:
        raise ValueError("workers=0 evaluates in this process: pass evaluator= (e.g. workers.LocalEvaluator())")
    if evaluator is not None and not settings.in_process:
        raise ValueError("an evaluator is for workers=0; a run over the bus dispatches to its workers")
    config = settings.applied(config)
    problem = config.search_problem
    out = settings.out_dir
    out.mkdir(parents=True, exist_ok=True)
    # Read before run.mcap is replaced (resume may be out_dir/run.mcap itself).
    resumed = None if settings.resume is None else resume_state(read_run_log(settings.resume, analysis=False),
                                                                problem, config.gp)
    run_id = uuid.uuid4().hex
    log_path = out / "run.mcap" if settings.log else None
    # Prepared in the background (a kernel load takes a while), overlapping the search.
    preparing = None
    if log_path is not None and trajectory is not None:
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="trajectories")
        preparing = pool.submit(trajectory, problem)
        pool.shutdown(wait=False)
    resumed_from = None if resumed is None else {"path": str(settings.resume.resolve()), "run_id": resumed.run_id,
                                                  "generation": resumed.generation}
    writer = contextlib.nullcontext(None) if log_path is None else RunLogWriter(log_path, run_record(
        config, problem, run_id=run_id, config_toml=settings.config_toml, resumed_from=resumed_from))
    logger.info("run of %s: seed %d, population %d, %d generations, %s", problem.name, config.gp.seed,
                config.gp.population, config.gp.generations,
                "in process" if settings.in_process else "remote workers" if settings.no_workers
                else f"{settings.worker_count} local workers")
    receipts: tuple[FrontReceipt, ...] = ()
    with writer as log_writer:
        watching: list[SearchObserver] = []
        if log_writer is not None:
            watching.append(RunLogObserver(log_writer, run_id=run_id, trajectories=preparing,
                                           points=settings.trajectory_points,
                                           preview_points=settings.preview_points))
        if progress is not None:
            watching.append(ProgressObserver(progress))
        observer = Broadcast([*watching, *observers])
        if evaluator is not None:
            outcome = search(problem, config.gp, evaluator, observer=observer, resumed=resumed)
        else:
            outcome, receipts = _over_bus(config, problem, settings, observer, resumed, on_send, run_id, log_path)
    front = tuple(outcome.evolution.front())
    json_path, table_path = out / "front.json", out / "front.txt"
    json_path.write_text(front_json(front), encoding="utf-8")
    costs = problem.objectives.costs
    paper_costs = len(costs) == 2 and costs[1] is CostKind.LENGTH and not problem.objectives.needs_trajectory
    table_path.write_text(front_table(front, None if paper_costs else [kind.value for kind in costs]),
                          encoding="utf-8")
    records = outcome.records
    return RunResult(
        front=front, generations=records, stopped_early=outcome.evolution.stopped_early, seed=config.gp.seed,
        evaluations=sum(r.evaluated for r in records), cache_hits=sum(r.cache_hits for r in records),
        seconds=time.perf_counter() - started, front_json=json_path, front_table=table_path, run_log=log_path,
        receipts=receipts, log_seconds=0.0 if log_writer is None else log_writer.seconds,
    )


def _over_bus(config: SearchConfig, problem: Problem, settings: RunSettings, observer: SearchObserver,
              resumed: ResumeState | None, on_send: Callable[[str, int], None] | None, run_id: str,
              log_path: Path | None) -> tuple[SearchOutcome, tuple[FrontReceipt, ...]]:
    """The search through the embedded router and its workers; the final front published before it closes."""
    endpoint = settings.listen or DEFAULT_ROUTER_ENDPOINT
    count = settings.worker_count
    logs = settings.out_dir / "logs"
    with (Bus.router(endpoint) as bus,
          DispatchedEvaluator(bus, settings=settings.dispatch, on_send=on_send,
                              on_event=observer.worker_event) as dispatched,
          WorkerPool(0 if settings.no_workers else count, endpoint, logs) as pool):
        dispatcher = dispatched.dispatcher(problem)
        if pool.processes:
            pool.wait_until_up(dispatcher)
        elif settings.workers:  # remote workers: wait for as many as asked for, then go with those present
            if not dispatcher.wait_for_workers(count, WORKER_START_TIMEOUT):
                logger.warning("%d of %d remote workers connected after %.0f s; going on",
                               len(dispatcher.workers()), count, WORKER_START_TIMEOUT)
        outcome = search(problem, config.gp, PoolEvaluator(dispatched, dispatcher, pool), observer=observer,
                         resumed=resumed, workers_alive=lambda: len(dispatcher.workers()))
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
