"""Observers of the ask/tell loop: what happens in a search, told to whoever records or shows it.

The loop (:func:`coordinator.search.search`) notifies each observer, in order, of

- ``resumed(state)``: the run continues a logged one (once, before anything else);
- ``generation_asked(asked)``: the laws of a generation, with how many the cache knows;
- ``evaluations_done(done)``: fresh evaluations of the generation so far (after each slice);
- ``worker_event(event)``: a worker joined, left, was lost or had work re-dispatched;
- ``generation_told(told)``: the generation's evaluations, its record and the state after it;
- ``front_final(front)``: the search is over (the bus, if any, is still open).

:class:`RunLogObserver` writes ``run.mcap`` from these (the log is an observer, not part
of the loop); :class:`ProgressObserver` turns them into :class:`Progress` reports for a
display. An observer that raises stops the run (``KeyboardInterrupt`` from a display,
say); the log is finished in the run's ``finally`` either way.
"""

from __future__ import annotations

import dataclasses

import concurrent.futures
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from crystalbox.evaluation import Evaluation
from crystalbox.expression import ControlLaw
from crystalbox.io.dispatch import WorkerEvent

from .evolution import EvolutionSnapshot, Scored
from .front import front_records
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
    workers_alive: int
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
                            workers_alive=0, best_first_cost=None, cache_hits=asked.cache_hits)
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
    """

    def __init__(self, writer: RunLogWriter, *, run_id: str,
                 trajectories: concurrent.futures.Future | None = None,
                 points: int, preview_points: int) -> None:
        self.writer = writer
        self.run_id = run_id
        self._trajectories = trajectories
        self._points = points
        self._preview_points = preview_points
        self._generation: int | None = None

    def resumed(self, state: ResumeState) -> None:
        # The old log's history goes in unchanged, so that the new log is complete and resumable in turn.
        for message in state.history:
            self.writer.write_bytes(message.topic, message.data, log_time=message.log_time,
                                    publish_time=message.publish_time)
        self.writer.end_generation()

    def generation_asked(self, asked: GenerationAsked) -> None:
        self._generation = asked.generation

    def worker_event(self, event: WorkerEvent) -> None:
        with self.writer.timed():
            self.writer.write("/worker", worker_record(event, self._generation), log_time=event.time)

    def generation_told(self, told: GenerationTold) -> None:
        with self.writer.timed():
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
        with self.writer.timed():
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
