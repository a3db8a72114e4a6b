"""Evaluation in this process: the compiled kernel with the workers' constant fit, no bus.

:class:`LocalEvaluator` implements :class:`crystalbox.evaluator.Evaluator` with exactly
the function a worker process runs for each request (:func:`fast_evaluator`), so a law
scored here and one scored by a worker are the same :class:`~crystalbox.evaluation.Evaluation`.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence

from crystalbox.evaluation import Evaluation
from crystalbox.expression import ControlLaw
from crystalbox.problem import Problem

from .constants import fit_many
from .fast import FastEvaluator

CACHED_PROBLEMS = 8  # kernels kept set up; an analysis sweep visits a few variants of one problem at a time

BatchEvaluator = Callable[[Sequence[ControlLaw]], list[Evaluation]]


def fast_evaluator(problem: Problem) -> BatchEvaluator:
    """The compiled kernel's batch evaluator for ``problem``, constants fitted per ``problem.constant_fit``.

    Results carry the fitted constants (a worker sends ``evaluation.law``'s back).
    """
    evaluator = FastEvaluator(problem)
    return lambda laws: fit_many(evaluator, laws)


class LocalEvaluator:
    """The :class:`~crystalbox.evaluator.Evaluator` of this process: one kernel set-up per problem (LRU).

    Not thread-safe: one caller at a time (the coordinator's loop, an analysis study).
    """

    def __init__(self, *, cached_problems: int = CACHED_PROBLEMS) -> None:
        if cached_problems < 1:
            raise ValueError(f"cached_problems must be >= 1, got {cached_problems}")
        self._size = cached_problems
        self._evaluators: collections.OrderedDict[Problem, BatchEvaluator] = collections.OrderedDict()

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on ``problem`` here; the evaluations in the order of ``laws``.

        ``timeout`` is accepted for the protocol: nothing here waits, the batch is computed.
        """
        if problem in self._evaluators:
            self._evaluators.move_to_end(problem)
            evaluate = self._evaluators[problem]
        else:
            evaluate = self._evaluators[problem] = fast_evaluator(problem)
            while len(self._evaluators) > self._size:
                self._evaluators.popitem(last=False)
        return evaluate(list(laws))
