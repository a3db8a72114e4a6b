"""The ask/tell loop: the evolution, the cache and an evaluator, with observers told as it goes.

::

    outcome = search(problem, gp, LocalEvaluator(), observer=Broadcast([log, progress]))

Per generation: ask the evolution for laws, answer the ones the cache knows, evaluate the
others through the :class:`~crystalbox.evaluator.Evaluator` in slices (a progress
notification after each), tell the evolution, notify. The loop knows neither the bus nor
the log: both are the caller's (``coordinator.run``) and the observers'.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from crystalbox.evaluation import Evaluation
from crystalbox.evaluator import Evaluator
from crystalbox.expression import ControlLaw
from crystalbox.io.protocol import problem_hash
from crystalbox.problem import Problem

from .cache import EvaluationCache
from .evolution import Evolution
from .observers import EvaluationsDone, GenerationAsked, GenerationRecord, GenerationTold, SearchObserver
from .replay import ResumeState
from .settings import GPSettings

logger = logging.getLogger(__name__)

PROGRESS_SLICES = 4  # a generation is evaluated in this many slices, with a notification after each
MIN_SLICE = 64  # never so small that remote workers idle at each slice's tail


@dataclass(frozen=True, slots=True, kw_only=True)
class SearchOutcome:
    """The loop's end: the evolution (done) and one record per generation, resumed ones included."""

    evolution: Evolution
    records: tuple[GenerationRecord, ...]


def search(problem: Problem, gp: GPSettings, evaluator: Evaluator, *, observer: SearchObserver = SearchObserver(),
           resumed: ResumeState | None = None,
           workers_alive: Callable[[], int] | None = None) -> SearchOutcome:
    """Run the evolution of ``problem`` to its end, evaluating through ``evaluator``.

    Parameters
    ----------
    problem
        The search problem (with its constant fit).
    gp
        The GP settings.
    evaluator
        Scores each generation's new laws (in process or over the bus).
    observer
        Told of each step (:mod:`coordinator.observers`); :class:`~coordinator.observers.Broadcast`
        for several.
    resumed
        Continue from a logged run's state: the evolution's snapshot, the cache, the records.
    workers_alive
        The number of live workers, for the notifications; None in process.

    Returns
    -------
    SearchOutcome
    """
    cache = EvaluationCache(problem_hash(problem))
    records: list[GenerationRecord] = []
    if resumed is None:
        evolution = Evolution(problem, gp)
    else:
        evolution = Evolution.restore(problem, gp, resumed.snapshot)
        logged = {(law.tokens, law.constants): evaluation for law, evaluation in resumed.evaluations}
        cache.evaluate([law for law, _ in resumed.evaluations],
                       lambda fresh: [logged[(law.tokens, law.constants)] for law in fresh])
        for message in resumed.history:
            if message.topic == "/generation":
                r = message.record
                records.append(GenerationRecord(generation=r["generation"], asked=r["asked"],
                                                cache_hits=r["cache_hits"], evaluated=r["evaluated"],
                                                best_first_cost=float(r["best_first_cost"]),
                                                front_size=r["front_size"], seconds=r["seconds"]))
        observer.resumed(resumed)
        logger.info("resumed after generation %d: %d evaluations cached", resumed.generation, len(cache))
    alive = workers_alive or (lambda: 0)
    while not evolution.done:
        started = time.perf_counter()
        generation = evolution.generation
        laws = evolution.ask()
        cached_before = frozenset(cache.seen(laws))
        misses = len({(law.tokens, law.constants) for law in laws} - cached_before)
        observer.generation_asked(GenerationAsked(generation=generation, laws=tuple(laws),
                                                  cache_hits=len(laws) - misses, started=started))

        def evaluate(fresh: Sequence[ControlLaw], *, generation: int = generation) -> list[Evaluation]:
            size = max(-(-len(fresh) // PROGRESS_SLICES), MIN_SLICE)
            results: list[Evaluation] = []
            for begin in range(0, len(fresh), size):
                results += evaluator.evaluate(problem, fresh[begin:begin + size])
                observer.evaluations_done(EvaluationsDone(generation=generation, done=len(results),
                                                          workers_alive=alive()))
            return results

        evaluations, stats = cache.evaluate(laws, evaluate)
        if stats.evaluated == 0:
            observer.evaluations_done(EvaluationsDone(generation=generation, done=0, workers_alive=alive()))
        summary = evolution.tell(evaluations)
        record = GenerationRecord(generation=summary.generation, asked=stats.asked, cache_hits=stats.hits,
                                  evaluated=stats.evaluated, best_first_cost=summary.best_first_cost,
                                  front_size=summary.front_size, seconds=time.perf_counter() - started)
        records.append(record)
        observer.generation_told(GenerationTold(
            generation=generation, laws=tuple(laws), evaluations=tuple(evaluations), cached_before=cached_before,
            record=record, penalised_unsent=summary.penalised_unsent, snapshot=evolution.snapshot(),
            front=tuple(evolution.front()), workers=None if workers_alive is None else workers_alive()))
        logger.info("generation %d: %d laws, %d evaluated, cache hit rate %.0f %%, best Γ1 %.6g, front %d, %.1f s",
                    record.generation, record.asked, record.evaluated, 100 * record.hit_rate,
                    record.best_first_cost, record.front_size, record.seconds)
    observer.front_final(tuple(evolution.front()))
    return SearchOutcome(evolution=evolution, records=tuple(records))
