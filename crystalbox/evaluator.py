"""The evaluator protocol: what scores a batch of laws of one problem, wherever it runs.

::

    evaluations = evaluator.evaluate(problem, laws, timeout=60.0)

Two implementations, one per place the work can be done:

- in this process, with the compiled kernel and the workers' own constant fit:
  :class:`workers.LocalEvaluator` (the coordinator's ``workers=0``, ``crystalbox
  analyze`` without ``--connect``);
- on the workers of a bus: :class:`crystalbox.io.dispatch.DispatchedEvaluator` (one
  dispatcher per problem, a deadline per batch).

Both return the evaluations in the order of ``laws`` and are deterministic per law: the
same problem and law give the same :class:`~crystalbox.evaluation.Evaluation` whichever
implementation, worker or batch produced it, which is what makes a run's front the same
whatever the number of workers. The callers (the coordinator's ask/tell loop, the
analysis' studies) are written against this protocol and know neither the kernel nor the
bus.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

from .evaluation import Evaluation
from .expression import ControlLaw
from .problem import Problem


@runtime_checkable
class Evaluator(Protocol):
    """Scores laws of a problem; the evaluations come back in the order of the laws."""

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        """Evaluate ``laws`` on ``problem`` (constants fitted as ``problem.constant_fit`` says).

        Parameters
        ----------
        problem
            The problem; its hash identifies it to remote workers.
        laws
            The laws, valid for ``problem.primitives``.
        timeout
            Seconds the whole batch may take before it is given up (None: the
            implementation's default). An in-process evaluator computes and never waits,
            so it has no use for it.

        Returns
        -------
        list[Evaluation]
            One per law, in the order of ``laws``; each ``evaluation.law`` carries the
            constants it was scored with.

        Raises
        ------
        crystalbox.errors.CrystalboxError
            If the batch cannot be completed (e.g. ``DispatchError`` past the deadline).
        """
        ...


def evaluate_pairs(evaluator: Evaluator, pairs: Sequence[tuple[Problem, ControlLaw]], *,
                   timeout: float | None = None) -> list[Evaluation]:
    """Evaluate ``(problem, law)`` pairs of several problems: one batch per problem, results in the order given.

    The analysis asks for laws of many variants of a problem at once (a parameter sweep);
    grouping keeps one kernel set-up or one dispatcher per problem.

    Raises
    ------
    ValueError
        If the evaluator returns another number of evaluations than it was given laws.
    """
    groups: dict[Problem, list[int]] = {}
    for index, (problem, _law) in enumerate(pairs):
        groups.setdefault(problem, []).append(index)
    results: list[Evaluation | None] = [None] * len(pairs)
    for problem, indices in groups.items():
        evaluations = evaluator.evaluate(problem, [pairs[i][1] for i in indices], timeout=timeout)
        if len(evaluations) != len(indices):
            raise ValueError(f"the evaluator returned {len(evaluations)} results for {len(indices)} laws")
        for index, evaluation in zip(indices, evaluations, strict=True):
            results[index] = evaluation
    return results  # type: ignore[return-value]
