"""Observers of the ask/tell loop: what happens in a search, told to whoever records or shows it.

The loop (:func:`coordinator.search.search`) notifies each observer, in order, of

- ``resumed(state)``: the run continues a logged one (once, before anything else);
- ``generation_asked(asked)``: the laws of a generation, with how many the cache knows;
- ``evaluations_done(done)``: fresh evaluations of the generation so far (after each slice);
- ``worker_event(event)``: a worker joined, left, was lost or had work re-dispatched;
- ``generation_told(told)``: the generation's evaluations, its record and the state after it;
- ``front_final(front)``: the search is over (the bus, if any, is still open).

:class:`RunLogObserver` writes ``run.mcap`` from these (the log is an observer, not part
of the loop); :class:`LogPromotionObserver` puts it in place once the run is running
(:mod:`crystalbox.io.rundir`); :class:`FrontFilesObserver` writes ``front.json`` and
``front.txt`` as the search ends, placed before the log so that they are on disk before
the log's trajectories and ``/front``; :class:`ProgressObserver` turns them into
:class:`Progress` reports for a display. An observer that raises stops the run
(``KeyboardInterrupt`` from a display, say); the log is finished in the run's ``finally``
either way. A failed write of the log or of the front files is an
:class:`~crystalbox.io.rundir.OutputWriteError` naming the file.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from crystalbox.evaluation import Evaluation
from crystalbox.expression import ControlLaw
from crystalbox.io.dispatch import WorkerEvent
from crystalbox.io.rundir import OutputWriteError, RunDirectory
from crystalbox.problem import CostKind, Problem

from .evolution import EvolutionSnapshot, Scored
from .front import front_json, front_records, front_table
from .replay import ResumeState
from .runlog import (
    RunLogWriter,
    TrajectoryLike,
    evaluation_record,
    generation_record,
    trajectory_records,
    worker_record,
)

logger = logging.getLogger(__name__)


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
class GenerationAsked:
    """A generation's laws, about to be evaluated (cache hits first)."""

    generation: int
    laws: tuple[ControlLaw, ...]
    cache_hits: int  # laws the cache answers, a repeat within the generation included
    started: float  # time.perf_counter() as the generation began


@dataclass(frozen=True, slots=True, kw_only=True)
class EvaluationsDone:
    """Progress inside a generation: fresh evaluations answered so far."""

    generation: int
    done: int  # fresh evaluations (cache misses) answered so far
    workers_alive: int  # 0 in process


@dataclass(frozen=True, slots=True, kw_only=True)
class GenerationTold:
    """A generation told to the evolution: what was asked, what came back, the state after it."""

    generation: int
    laws: tuple[ControlLaw, ...]
    evaluations: tuple[Evaluation, ...]  # in the order of ``laws``
    cached_before: frozenset[tuple]  # (tokens, constants) keys the cache held before this generation
    record: GenerationRecord
    penalised_unsent: int
    snapshot: EvolutionSnapshot
    front: tuple[Scored, ...]
    workers: int | None  # workers live as it was told; None in process


@dataclass(frozen=True, slots=True, kw_only=True)
class Progress:
    """A progress report: after each evaluated slice of a generation."""

    generation: int
    done: int  # evaluations of this generation answered (cache hits included)
    total: int  # laws this generation asks for
    per_second: float  # fresh evaluations per second over this generation so far
    workers_alive: int  # 0 in process; over the bus, 0 means no worker is connected
    best_first_cost: float | None  # None until the first generation is told
    cache_hits: int  # of this generation so far
    best_costs: tuple[float, ...] | None = None  # each cost's minimum over the population; None likewise
    told: bool = False  # the generation's last report: it is told, the best costs include it


class SearchObserver:
    """Receives the loop's notifications; each method does nothing unless overridden.

    Notifications arrive on the run's thread, in the order the module docstring lists.
    """

    def resumed(self, state: ResumeState) -> None:
        """The run continues ``state`` (its history is already in the evolution and the cache)."""

    def generation_asked(self, asked: GenerationAsked) -> None:
        """A generation's laws are about to be evaluated."""

    def evaluations_done(self, done: EvaluationsDone) -> None:
        """More of the generation's fresh evaluations have come back."""

    def worker_event(self, event: WorkerEvent) -> None:
        """A dispatcher event (runs over the bus only)."""

    def generation_told(self, told: GenerationTold) -> None:
        """A generation is told to the evolution."""

    def front_final(self, front: tuple[Scored, ...]) -> None:
        """The search is over; ``front`` is the final front in canonical order."""


class Broadcast(SearchObserver):
    """Several observers as one: each notification to each of them, in order."""

    def __init__(self, observers: Sequence[SearchObserver]) -> None:
        self.observers = tuple(observers)

    def resumed(self, state: ResumeState) -> None:
        for observer in self.observers:
            observer.resumed(state)

    def generation_asked(self, asked: GenerationAsked) -> None:
        for observer in self.observers:
            observer.generation_asked(asked)

    def evaluations_done(self, done: EvaluationsDone) -> None:
        for observer in self.observers:
            observer.evaluations_done(done)

    def worker_event(self, event: WorkerEvent) -> None:
        for observer in self.observers:
            observer.worker_event(event)

    def generation_told(self, told: GenerationTold) -> None:
        for observer in self.observers:
            observer.generation_told(told)

    def front_final(self, front: tuple[Scored, ...]) -> None:
        for observer in self.observers:
            observer.front_final(front)


class ProgressObserver(SearchObserver):
    """:class:`Progress` reports for a display: one after each evaluated slice of a generation."""

    def __init__(self, report: Callable[[Progress], None]) -> None:
        self._report = report
        self._asked: GenerationAsked | None = None
        self._best: float | None = None
        self._best_costs: tuple[float, ...] | None = None
        self._last: Progress | None = None

    def generation_asked(self, asked: GenerationAsked) -> None:
        self._asked = asked

    def worker_event(self, event: WorkerEvent) -> None:
        # Workers come and go while a slice is out, when no evaluation comes back to report: the
        # display learns from the event (the last worker gone is "no worker connected" at once).
        asked, last = self._asked, self._last
        if asked is None or (last is not None and last.generation == asked.generation
                             and last.workers_alive == event.live):
            return
        if last is None or last.generation != asked.generation:
            last = Progress(generation=asked.generation, done=asked.cache_hits, total=len(asked.laws),
                            per_second=0.0, workers_alive=event.live, best_first_cost=self._best,
                            cache_hits=asked.cache_hits, best_costs=self._best_costs)
        self._last = dataclasses.replace(last, workers_alive=event.live)
        self._report(self._last)

    def evaluations_done(self, done: EvaluationsDone) -> None:
        asked = self._asked
        assert asked is not None and asked.generation == done.generation, "evaluations before their generation"
        elapsed = max(time.perf_counter() - asked.started, 1e-9)
        self._last = Progress(generation=done.generation, done=asked.cache_hits + done.done, total=len(asked.laws),
                              per_second=done.done / elapsed, workers_alive=done.workers_alive,
                              best_first_cost=self._best, cache_hits=asked.cache_hits,
                              best_costs=self._best_costs)
        self._report(self._last)

    def generation_told(self, told: GenerationTold) -> None:
        self._best = told.record.best_first_cost
        population = told.snapshot.population
        if population:
            self._best_costs = tuple(min(member.costs[j] for member in population)
                                     for j in range(len(population[0].costs)))
        asked, last = self._asked, self._last
        if asked is None or asked.generation != told.record.generation:
            return
        if last is None or last.generation != asked.generation:  # every law was a cache hit
            last = Progress(generation=asked.generation, done=len(asked.laws), total=len(asked.laws), per_second=0.0,
                            workers_alive=told.workers or 0, best_first_cost=None, cache_hits=asked.cache_hits)
        self._report(dataclasses.replace(last, best_first_cost=self._best, best_costs=self._best_costs, told=True))


class RunLogObserver(SearchObserver):
    """Writes the search into ``run.mcap`` (:mod:`coordinator.runlog`, ``docs/log-format.md``).

    Each generation's ``/evaluation`` and ``/generation`` messages are flushed once it is
    told; ``/worker`` events as they happen, stamped with the generation in progress; at
    the end the final front's trajectories (when ``trajectories`` is given) and ``/front``.
    Time spent here is counted in ``writer.seconds``.

    Parameters
    ----------
    writer
        The open log.
    run_id
        The run's id, recorded in each ``/trajectory``.
    trajectories
        A future of ``law -> trajectory`` (prepared in the background as the run starts),
        or None to log no trajectory.
    points, preview_points
        Samples kept per trajectory in ``/trajectory`` and ``/trajectory/preview``.
    directory
        The held run directory whose log ``writer`` writes (``run.mcap.partial``, renamed
        onto ``run.mcap`` by :class:`LogPromotionObserver`): a failed write names the log
        where it is then, ``run.mcap`` once promoted. None: the writer's path.
    """

    def __init__(self, writer: RunLogWriter, *, run_id: str,
                 trajectories: concurrent.futures.Future | None = None,
                 points: int, preview_points: int, directory: RunDirectory | None = None) -> None:
        self.writer = writer
        self.run_id = run_id
        self._directory = directory
        self._trajectories = trajectories
        self._points = points
        self._preview_points = preview_points
        self._generation: int | None = None

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """Time the block; a failed write (disk full, I/O error) as an :class:`OutputWriteError` naming the log."""
        try:
            with self.writer.timed():
                yield
        except OSError as error:
            # The writer still has the name it opened (the partial one): after the rename the
            # file the user has, and the one the resume command names, is run.mcap.
            path = self.writer.path if self._directory is None else self._directory.current_log
            raise OutputWriteError(path, error) from error

    def resumed(self, state: ResumeState) -> None:
        # The old log's history goes in unchanged, so that the new log is complete and resumable in turn.
        with self._writing():
            for message in state.history:
                self.writer.write_bytes(message.topic, message.data, log_time=message.log_time,
                                        publish_time=message.publish_time)
            self.writer.end_generation()

    def generation_asked(self, asked: GenerationAsked) -> None:
        self._generation = asked.generation

    def worker_event(self, event: WorkerEvent) -> None:
        with self._writing():
            self.writer.write("/worker", worker_record(event, self._generation), log_time=event.time)

    def generation_told(self, told: GenerationTold) -> None:
        with self._writing():
            first: set[tuple] = set()
            for candidate, (law, evaluation) in enumerate(zip(told.laws, told.evaluations, strict=True)):
                key = (law.tokens, law.constants)
                # The same accounting as EvaluationCache: a repeat within the generation is a hit too.
                self.writer.write("/evaluation", evaluation_record(
                    generation=told.generation, candidate=candidate, sent=law, evaluation=evaluation,
                    cache_hit=key in told.cached_before or key in first))
                first.add(key)
            record = told.record
            self.writer.write("/generation", generation_record(
                generation=told.generation, asked=record.asked, cache_hits=record.cache_hits,
                evaluated=record.evaluated, penalised_unsent=told.penalised_unsent, seconds=record.seconds,
                snapshot=told.snapshot, front=told.front, workers=told.workers))
            self.writer.end_generation()

    def front_final(self, front: tuple[Scored, ...]) -> None:
        with self._writing():
            if self._trajectories is not None:
                self._log_trajectories(front, self._trajectories.result())
            self.writer.write("/front", {"front": front_records(front)})

    def _log_trajectories(self, front: Sequence[Scored], trajectory: Callable[[ControlLaw], TrajectoryLike]) -> None:
        """/trajectory and /trajectory/preview for each law of the final front (fitted constants).

        The simulations run on one thread per core (a trajectory function must be
        thread-safe; the compiled kernel releases the GIL); the records are written in
        front order.
        """
        started = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(min(len(front), os.cpu_count() or 1) or 1,
                                                   thread_name_prefix="trajectories") as pool:
            simulated = list(pool.map(trajectory, [member.law for member in front]))
        for index, (member, result) in enumerate(zip(front, simulated, strict=True)):
            full, preview = trajectory_records(run_id=self.run_id, index=index, law=member.law, trajectory=result,
                                               points=self._points, preview_points=self._preview_points)
            self.writer.write("/trajectory", full)
            self.writer.write("/trajectory/preview", preview)
        logger.info("trajectories of %d front law(s) logged in %.2f s", len(front), time.perf_counter() - started)


class LogPromotionObserver(SearchObserver):
    """Puts the run's log in place once the run is running; remembers where its last complete generation ends.

    The log is written as ``run.mcap.partial`` and renamed onto ``run.mcap``
    (:meth:`~crystalbox.io.rundir.RunDirectory.promote_log`) after the first evaluations come
    back, or the first generation is told (every law a cache hit): by then the router and
    the workers are up and a resumed history is in the file. Told after
    :class:`RunLogObserver`, so that what it measures is flushed.

    Parameters
    ----------
    directory
        The held run directory whose ``run.mcap.partial`` holds the open log (its /run written).
    """

    def __init__(self, directory: RunDirectory) -> None:
        self.directory = directory
        self.complete_size = directory.current_log.stat().st_size  # /run, flushed as the writer opened
        self.last_generation: int | None = None  # the log's last complete generation

    def resumed(self, state: ResumeState) -> None:
        self.last_generation = state.generation
        self._mark()

    def evaluations_done(self, done: EvaluationsDone) -> None:
        self.promote()

    def generation_told(self, told: GenerationTold) -> None:
        self.last_generation = told.generation
        self._mark()
        self.promote()

    def promote(self) -> None:
        """Rename the log into place now (idempotent).

        Raises
        ------
        OutputWriteError
            If the fsync or the rename fails (``run.mcap`` unchanged).
        """
        if self.directory.promoted:
            return
        try:
            self.directory.promote_log()
        except OSError as error:
            raise OutputWriteError(self.directory.log, error) from error

    def _mark(self) -> None:
        self.complete_size = self.directory.current_log.stat().st_size


class FrontFilesObserver(SearchObserver):
    """Writes ``front.json`` and then ``front.txt`` as the search ends, each replaced atomically.

    Told before :class:`RunLogObserver`, so that the front is on disk before the log's
    trajectories and its ``/front`` (a disk that fills at the end loses neither file to
    the log). ``front.json`` first: it is the data; the table is derived from it.

    Parameters
    ----------
    directory
        The held run directory.
    problem
        The search problem: its costs name the table's columns.

    Raises
    ------
    OutputWriteError
        From :meth:`front_final`, naming the file that could not be written (it is then
        unchanged; ``front.txt`` is not attempted after a failed ``front.json``).
    """

    def __init__(self, directory: RunDirectory, problem: Problem) -> None:
        self.directory = directory
        costs = problem.objectives.costs
        paper_costs = len(costs) == 2 and costs[1] is CostKind.LENGTH and not problem.objectives.needs_trajectory
        self._cost_names = None if paper_costs else [kind.value for kind in costs]
        self.written: list[str] = []  # file names written, in order

    @property
    def json_path(self) -> Path:
        return self.directory.path / "front.json"

    @property
    def table_path(self) -> Path:
        return self.directory.path / "front.txt"

    def front_final(self, front: tuple[Scored, ...]) -> None:
        for path, text in ((self.json_path, lambda: front_json(front)),
                           (self.table_path, lambda: front_table(front, self._cost_names))):
            try:
                self.directory.write_text(path.name, text())
            except OSError as error:
                raise OutputWriteError(path, error) from error
            self.written.append(path.name)
