"""One GP run end to end: embedded router, local workers, the evolution, ``front.json``.

::

    result = run(load_config("examples/sync.toml"), out_dir="out")

The run hosts a Zenoh router (``tcp/127.0.0.1:7447`` or ``listen``), starts ``workers``
processes of ``python -m workers.service --connect <endpoint>`` (none with
``no_workers=True``: remote workers connect to the endpoint instead), and evaluates each
generation's new laws through :class:`~crystalbox.io.dispatch.Dispatcher` behind the run's
:class:`~coordinator.cache.EvaluationCache`. ``workers=0`` evaluates in this process
with ``local_evaluator(problem)`` instead (no bus), the same function the workers run.
Worker processes are stopped in a ``finally``: at the end, on Ctrl-C and on errors.

Files written to ``out_dir``: ``front.json`` (byte-identical for the same settings),
``front.txt`` (the table), ``logs/worker-<i>.log`` and ``run.mcap``, the run log
(:mod:`coordinator.runlog`, ``docs/log-format.md``), flushed after every generation and
finished in a ``finally``. ``resume=OLD/run.mcap`` continues a killed run from its last
complete generation: the population with its costs, the random state, the generation
counter and the cache are restored from the log, whose history is copied into the new
log, and the front is byte-identical to the uninterrupted run's.

As the search ends, with ``trajectory_function`` given, each final-front law's x(t),
ẋ(t) and r(t) go to ``/trajectory`` (computed here, in the coordinator process, by the
injected function: the coordinator does not import the workers); dispatcher events go
to ``/worker`` as they happen. A run over the bus then publishes its final front on
``crystalbox/front`` (:func:`crystalbox.io.dispatch.publish_front`) before the router closes,
so that a running analysis service picks it up.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from crystalbox import ControlLaw, CostKind, Evaluation, Problem, ProblemConfig
from crystalbox.io.bus import DEFAULT_ROUTER_ENDPOINT, Bus
from crystalbox.config import search_problem
from crystalbox.io.dispatch import Dispatcher, DispatchSettings, WorkerEvent, publish_front
from crystalbox.errors import CrystalboxError
from crystalbox.io.processes import stop_processes
from crystalbox.io.protocol import FrontPublication, FrontReceipt, FrontSource, problem_hash

from .cache import CacheStats, EvaluationCache
from .evolution import Evolution, Scored
from .front import front_json, front_records, front_table
from .replay import ResumeState, read_run_log, resume_state
from .runlog import (
    RunLogWriter,
    TrajectoryLike,
    evaluation_record,
    generation_record,
    run_record,
    trajectory_records,
    worker_record,
)

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
WORKER_START_TIMEOUT = 60.0  # a cold numba cache compiles for ~7 s per process; cores may be shared
WORKER_STOP_TIMEOUT = 10.0
PROGRESS_CHUNKS = 4  # a generation is dispatched in this many slices, with a progress report after each
MIN_SLICE = 64
TRAJECTORY_POINTS = 2000  # samples of each final-front law's trajectory kept in /trajectory
PREVIEW_POINTS = 200  # and in /trajectory/preview
PUBLISH_TIMEOUT = 5.0  # seconds to wait for receivers' receipts of the final front

TrajectoryFunction = Callable[[Problem], Callable[[ControlLaw], TrajectoryLike]]


class RunError(CrystalboxError):
    """A run cannot proceed: no worker came up, or all local workers died."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Progress:
    """A progress report: after each dispatched slice of a generation."""

    generation: int
    done: int  # evaluations of this generation answered (cache hits included)
    total: int  # laws this generation asks for
    per_second: float  # fresh evaluations per second over this generation so far
    workers_alive: int
    best_first_cost: float | None  # None until the first generation is told
    cache_hits: int  # of this generation so far


@dataclass(frozen=True, slots=True, kw_only=True)
class GenerationRecord:
    """One generation: laws asked, cache statistics, best first cost, front size, seconds."""

    generation: int
    asked: int
    cache_hits: int
    evaluated: int
    best_first_cost: float
    front_size: int
    seconds: float

    @property
    def hit_rate(self) -> float:
        return self.cache_hits / self.asked if self.asked else 0.0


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


def _spawn_workers(count: int, connect: str, log_dir: Path) -> list[tuple[subprocess.Popen, object]]:
    log_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    started = []
    try:
        for i in range(count):
            log = open(log_dir / f"worker-{i}.log", "wb")  # a file, not a pipe: a full pipe blocks the worker
            command = [sys.executable, "-m", "workers.service", "--connect", connect, "--procs", "1"]
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       env=env)
            started.append((process, log))
    except BaseException:
        _stop_workers(started)
        raise
    return started


def _stop_workers(started: Sequence[tuple[subprocess.Popen, object]]) -> None:
    stop_processes([process for process, _log in started], WORKER_STOP_TIMEOUT)
    for _process, log in started:
        log.close()


def _settings(config: ProblemConfig, population: int | None, generations: int | None,
              seed: int | None) -> ProblemConfig:
    changes = {name: value for name, value in
               (("population", population), ("generations", generations), ("seed", seed)) if value is not None}
    if population is not None and population < 2:
        raise ValueError(f"population must be >= 2, got {population}")
    if generations is not None and generations < 0:
        raise ValueError(f"generations must be >= 0, got {generations}")
    return dataclasses.replace(config, gp=dataclasses.replace(config.gp, **changes))


def run(config: ProblemConfig, *, out_dir: str | Path, workers: int | None = None, population: int | None = None,
        generations: int | None = None, seed: int | None = None, listen: str | None = None,
        no_workers: bool = False, progress: Callable[[Progress], None] | None = None,
        local_evaluator: Callable[[Problem], Callable[[Sequence[ControlLaw]], list[Evaluation]]] | None = None,
        dispatch_settings: DispatchSettings = DispatchSettings(),
        on_send: Callable[[str, int], None] | None = None, resume: str | Path | None = None,
        config_toml: str | None = None, trajectory_function: TrajectoryFunction | None = None,
        trajectory_points: int = TRAJECTORY_POINTS, preview_points: int = PREVIEW_POINTS,
        log: bool = True, publish: bool = True) -> RunResult:
    """Run the GP search of ``config`` and write its front.

    Parameters
    ----------
    config
        The loaded configuration; its ``[gp]`` table drives the search and the constant fit.
    out_dir
        Directory for ``front.json``, ``front.txt`` and worker logs (created).
    workers
        Local worker processes to start; None means one per core; 0 evaluates in this
        process with ``local_evaluator`` (no router).
    population, generations, seed
        Override ``[gp]``'s values.
    listen
        The embedded router's endpoint (default ``tcp/127.0.0.1:7447``).
    no_workers
        Start no local worker: serve the router for remote ones. With ``workers`` given,
        wait (up to ``WORKER_START_TIMEOUT``) until that many are connected before the
        first generation; otherwise start at once (the dispatcher warns while none is there).
    progress
        Called with a :class:`Progress` after each dispatched slice of a generation.
    local_evaluator
        ``problem -> evaluate(laws)`` for ``workers=0``; the command passes
        ``workers.service.fast_evaluator`` (the coordinator does not import the workers).
    dispatch_settings, on_send
        Passed to the dispatcher (batching; instrumentation for tests).
    resume
        A killed run's ``run.mcap``: continue from its last complete generation (same
        configuration and overrides; it may be ``out_dir/run.mcap`` itself, it is read first).
    config_toml
        The configuration's TOML text, recorded in the log as given (the command passes it).
    trajectory_function
        ``problem -> trajectory(law)``: the final front's trajectories for ``/trajectory``
        (the command passes ``workers.fast.fast_trajectory``; None logs none). It is
        called in a background thread as the run starts; the function it returns must be
        thread-safe (the front's trajectories are computed concurrently).
    trajectory_points, preview_points
        Samples kept per trajectory in ``/trajectory`` and in ``/trajectory/preview``.
    log
        Write ``run.mcap`` (False: none, for measuring the logging overhead).
    publish
        A run over the bus publishes its final front on ``crystalbox/front`` as it ends
        (a :class:`~crystalbox.io.protocol.FrontPublication`; the analysis service takes it).

    Returns
    -------
    RunResult

    Raises
    ------
    RunError
        If no local worker comes up within ``WORKER_START_TIMEOUT`` or all of them die.
    coordinator.replay.RunLogError
        If ``resume`` is not a run log of this problem with a complete generation.
    ValueError
        On an invalid override, or ``workers=0`` without ``local_evaluator``.
    """
    started = time.perf_counter()
    config = _settings(config, population, generations, seed)
    problem = search_problem(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    count = (os.cpu_count() or 1) if workers is None else workers
    if count < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    in_process = count == 0 and not no_workers
    if in_process and local_evaluator is None:
        raise ValueError("workers=0 needs local_evaluator (e.g. workers.service.fast_evaluator)")
    # Read before run.mcap is replaced (resume may be out_dir/run.mcap itself).
    resumed = None if resume is None else resume_state(read_run_log(resume, analysis=False), problem, config.gp)
    for name, value in (("trajectory_points", trajectory_points), ("preview_points", preview_points)):
        if value < 2:
            raise ValueError(f"{name} must be >= 2, got {value}")
    run_id = uuid.uuid4().hex
    resumed_from = None if resumed is None else {"path": str(Path(resume).resolve()), "run_id": resumed.run_id,
                                                  "generation": resumed.generation}
    log_path = out / "run.mcap" if log else None
    # Prepared in the background (a kernel load takes a while), overlapping the search.
    preparing = None
    if log_path is not None and trajectory_function is not None:
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="trajectories")
        preparing = pool.submit(trajectory_function, problem)
        pool.shutdown(wait=False)
    writer = contextlib.nullcontext(None) if log_path is None else RunLogWriter(log_path, run_record(
        config, problem, run_id=run_id, config_toml=config_toml, resumed_from=resumed_from))
    receipts: tuple[FrontReceipt, ...] = ()
    with writer as log_writer:
        def finish(evolution: Evolution, records: Sequence[GenerationRecord], bus: Bus | None) -> None:
            nonlocal receipts
            front = evolution.front()
            if log_writer is not None:
                with log_writer.timed():
                    if preparing is not None:
                        _log_trajectories(log_writer, front, run_id, preparing.result(), trajectory_points,
                                          preview_points)
                    log_writer.write("/front", {"front": front_records(front)})
            if bus is not None and publish:
                publication = FrontPublication.of(
                    run_id=run_id, problem=problem, generation=records[-1].generation if records else -1,
                    source=FrontSource.RUN, run_log=None if log_path is None else str(log_path.resolve()),
                    laws=[(m.law, m.costs, () if m.evaluation is None else m.evaluation.flags) for m in front])
                try:
                    receipts = publish_front(bus, publication, timeout=PUBLISH_TIMEOUT)
                except Exception as error:  # the front is on disk either way; a bus failure must not lose it
                    logger.warning("publishing the final front failed: %s", error)

        evolution, records = _run(config, problem, out, workers, count, in_process, local_evaluator, listen,
                                  no_workers, progress, dispatch_settings, on_send, log_writer, resumed, finish)
        front = evolution.front()
    json_path, table_path = out / "front.json", out / "front.txt"
    json_path.write_text(front_json(front), encoding="utf-8")
    costs = problem.objectives.costs
    paper_costs = len(costs) == 2 and costs[1] is CostKind.LENGTH and not problem.objectives.needs_trajectory
    table_path.write_text(front_table(front, None if paper_costs else [kind.value for kind in costs]),
                          encoding="utf-8")
    return RunResult(
        front=front, generations=tuple(records), stopped_early=evolution.stopped_early, seed=config.gp.seed,
        evaluations=sum(r.evaluated for r in records), cache_hits=sum(r.cache_hits for r in records),
        seconds=time.perf_counter() - started, front_json=json_path, front_table=table_path, run_log=log_path,
        receipts=receipts, log_seconds=0.0 if log_writer is None else log_writer.seconds,
    )


def _log_trajectories(log: RunLogWriter, front: Sequence[Scored], run_id: str,
                      trajectory: Callable[[ControlLaw], TrajectoryLike], points: int, preview_points: int) -> None:
    """/trajectory and /trajectory/preview for each law of the final front (fitted constants).

    The simulations run on one thread per core (a trajectory function must be thread-safe;
    the compiled kernel releases the GIL); the records are written in front order.
    """
    started = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(min(len(front), os.cpu_count() or 1) or 1,
                                               thread_name_prefix="trajectories") as pool:
        trajectories = list(pool.map(trajectory, [member.law for member in front]))
    for index, (member, simulated) in enumerate(zip(front, trajectories, strict=True)):
        full, preview = trajectory_records(run_id=run_id, index=index, law=member.law, trajectory=simulated,
                                           points=points, preview_points=preview_points)
        log.write("/trajectory", full)
        log.write("/trajectory/preview", preview)
    logger.info("trajectories of %d front law(s) logged in %.2f s", len(front), time.perf_counter() - started)


class _WorkerLog:
    """The dispatcher's worker events into /worker, stamped with the generation in progress."""

    def __init__(self, log: RunLogWriter | None) -> None:
        self.log = log
        self.generation: int | None = None

    def __call__(self, event: WorkerEvent) -> None:
        if self.log is not None:
            with self.log.timed():
                self.log.write("/worker", worker_record(event, self.generation), log_time=event.time)


def _run(config: ProblemConfig, problem: Problem, out: Path, workers: int | None, count: int, in_process: bool,
         local_evaluator: Callable[[Problem], Callable[[Sequence[ControlLaw]], list[Evaluation]]] | None,
         listen: str | None, no_workers: bool, progress: Callable[[Progress], None] | None,
         dispatch_settings: DispatchSettings, on_send: Callable[[str, int], None] | None,
         log: RunLogWriter | None, resumed: ResumeState | None,
         finish: Callable[[Evolution, Sequence[GenerationRecord], Bus | None], None]
         ) -> tuple[Evolution, list[GenerationRecord]]:
    """The search with its evaluator: in process, or through the router and workers (stopped in a finally).

    ``finish(evolution, records, bus)`` runs once the search is done, while the bus (None
    in process) is still open.
    """
    logger.info("run of %s: seed %d, population %d, %d generations, %s", problem.name, config.gp.seed,
                config.gp.population, config.gp.generations,
                "in process" if in_process else "remote workers" if no_workers else f"{count} local workers")
    if in_process:
        assert local_evaluator is not None
        evaluate = local_evaluator(problem)
        def local(laws: Sequence[ControlLaw], report: Callable[[int], None]) -> list[Evaluation]:
            results = evaluate(laws)
            report(len(results))
            return results

        evolution, records = _search(problem, config, local, lambda: 0, progress, log, resumed)
        finish(evolution, records, None)
        return evolution, records
    else:
        endpoint = listen or DEFAULT_ROUTER_ENDPOINT
        processes: list = []
        worker_log = _WorkerLog(log)
        with Bus.router(endpoint) as bus, Dispatcher(bus, problem, settings=dispatch_settings,
                                                     on_send=on_send, on_event=worker_log) as dispatcher:
            try:
                if not no_workers:
                    processes = _spawn_workers(count, endpoint, out / "logs")
                    deadline = time.monotonic() + WORKER_START_TIMEOUT
                    # One-second waits on the liveliness event, so that dead processes are noticed too.
                    while not dispatcher.wait_for(lambda live: len(live) >= count, 1.0):
                        if _all_dead(processes):
                            raise RunError(f"all local workers exited (logs in {out / 'logs'})")
                        if time.monotonic() >= deadline:
                            if dispatcher.workers():
                                break
                            raise RunError(f"no worker came up within {WORKER_START_TIMEOUT} s "
                                           f"(logs in {out / 'logs'})")
                    logger.info("%d of %d workers up", len(dispatcher.workers()), count)
                elif workers:  # remote workers: wait for as many as asked for, then go with those present
                    if not dispatcher.wait_for_workers(count, WORKER_START_TIMEOUT):
                        logger.warning("%d of %d remote workers connected after %.0f s; going on",
                                       len(dispatcher.workers()), count, WORKER_START_TIMEOUT)

                def dispatched(laws: Sequence[ControlLaw], report: Callable[[int], None]) -> list[Evaluation]:
                    if processes and _all_dead(processes) and not dispatcher.workers():
                        raise RunError(f"all local workers exited (logs in {out / 'logs'})")
                    # Slices only for progress reports; never so small that workers idle at each slice's tail.
                    size = max(-(-len(laws) // PROGRESS_CHUNKS), MIN_SLICE)
                    results: list[Evaluation] = []
                    for begin in range(0, len(laws), size):
                        results += dispatcher.evaluate(laws[begin:begin + size])
                        report(len(results))
                    return results

                evolution, records = _search(problem, config, dispatched, lambda: len(dispatcher.workers()),
                                             progress, log, resumed, worker_log)
                finish(evolution, records, bus)
                return evolution, records
            finally:
                _stop_workers(processes)


def _all_dead(processes: Sequence[tuple[subprocess.Popen, object]]) -> bool:
    return bool(processes) and all(process.poll() is not None for process, _ in processes)


def _search(problem: Problem, config: ProblemConfig,
            evaluate: Callable[[Sequence[ControlLaw], Callable[[int], None]], list[Evaluation]],
            alive: Callable[[], int], progress: Callable[[Progress], None] | None,
            log: RunLogWriter | None = None, resumed: ResumeState | None = None,
            worker_log: _WorkerLog | None = None) -> tuple[Evolution, list[GenerationRecord]]:
    """The ask/tell loop with the cache; ``evaluate(laws, report)`` calls ``report(done)`` as it goes.

    Each generation's evaluations and state go to ``log``, flushed once the generation is
    told. With ``resumed``, the loop starts from its snapshot and cache, and its history is
    first copied into ``log`` unchanged (so the new log is complete and resumable in turn).
    """
    cache = EvaluationCache(problem_hash(problem))
    records: list[GenerationRecord] = []
    if resumed is None:
        evolution = Evolution(problem, config.gp)
    else:
        evolution = Evolution.restore(problem, config.gp, resumed.snapshot)
        logged = {(law.tokens, law.constants): evaluation for law, evaluation in resumed.evaluations}
        cache.evaluate([law for law, _ in resumed.evaluations],
                       lambda fresh: [logged[(law.tokens, law.constants)] for law in fresh])
        for message in resumed.history:
            if log is not None:
                log.write_bytes(message.topic, message.data, log_time=message.log_time,
                                publish_time=message.publish_time)
            if message.topic == "/generation":
                r = message.record
                records.append(GenerationRecord(generation=r["generation"], asked=r["asked"],
                                                cache_hits=r["cache_hits"], evaluated=r["evaluated"],
                                                best_first_cost=float(r["best_first_cost"]),
                                                front_size=r["front_size"], seconds=r["seconds"]))
        if log is not None:
            log.end_generation()
        logger.info("resumed after generation %d: %d evaluations cached", resumed.generation, len(cache))
    best: float | None = None
    while not evolution.done:
        generation_started = time.perf_counter()
        generation = evolution.generation
        if worker_log is not None:
            worker_log.generation = generation
        laws = evolution.ask()
        seen = cache.seen(laws)
        misses = len({(law.tokens, law.constants) for law in laws} - seen)
        hits = len(laws) - misses

        def report(done: int, *, generation: int = evolution.generation, total: int = len(laws),
                   hits: int = hits, t0: float = generation_started) -> None:
            if progress is not None:
                elapsed = max(time.perf_counter() - t0, 1e-9)
                progress(Progress(generation=generation, done=hits + done, total=total, per_second=done / elapsed,
                                  workers_alive=alive(), best_first_cost=best, cache_hits=hits))

        evaluations, stats = cache.evaluate(laws, lambda fresh: evaluate(fresh, report))
        if stats.evaluated == 0:
            report(0)
        summary = evolution.tell(evaluations)
        best = summary.best_first_cost
        record = _record(summary.generation, stats, summary.best_first_cost, summary.front_size,
                         time.perf_counter() - generation_started)
        records.append(record)
        if log is not None:
            with log.timed():
                _log_generation(log, generation, laws, evaluations, seen, evolution, record,
                                summary.penalised_unsent, None if worker_log is None else alive())
        logger.info("generation %d: %d laws, %d evaluated, cache hit rate %.0f %%, best Γ1 %.6g, front %d, %.1f s",
                    record.generation, record.asked, record.evaluated, 100 * record.hit_rate,
                    record.best_first_cost, record.front_size, record.seconds)
    return evolution, records


def _log_generation(log: RunLogWriter, generation: int, laws: Sequence[ControlLaw],
                    evaluations: Sequence[Evaluation], seen: set[tuple], evolution: Evolution,
                    record: GenerationRecord, penalised_unsent: int, workers: int | None) -> None:
    """One generation's /evaluation messages and its /generation message, then a flush."""
    first: set[tuple] = set()
    for candidate, (law, evaluation) in enumerate(zip(laws, evaluations, strict=True)):
        key = (law.tokens, law.constants)
        # The same accounting as EvaluationCache: a repeat within the batch is a hit too.
        log.write("/evaluation", evaluation_record(generation=generation, candidate=candidate, sent=law,
                                                    evaluation=evaluation, cache_hit=key in seen or key in first))
        first.add(key)
    log.write("/generation", generation_record(
        generation=generation, asked=record.asked, cache_hits=record.cache_hits, evaluated=record.evaluated,
        penalised_unsent=penalised_unsent, seconds=record.seconds, snapshot=evolution.snapshot(),
        front=evolution.front(), workers=workers))
    log.end_generation()


def _record(generation: int, stats: CacheStats, best: float, front_size: int, seconds: float) -> GenerationRecord:
    return GenerationRecord(generation=generation, asked=stats.asked, cache_hits=stats.hits,
                            evaluated=stats.evaluated, best_first_cost=best, front_size=front_size, seconds=seconds)
