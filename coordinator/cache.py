"""The run's evaluation cache: a (tree, constants, problem) pair is evaluated at most once.

A result is a pure function of the law and the problem (the worker fits constants from
the problem's fixed start), so a cached evaluation is exactly what a new one would be.
The key is the law's prefix token tuple (the canonical form every codec round-trips;
commutative variants such as ``a+b`` / ``b+a`` are different trees with different infix
and are kept apart), its constants as sent, and the problem hash.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from crystalbox import ControlLaw, Evaluation

Evaluate = Callable[[Sequence[ControlLaw]], list[Evaluation]]


@dataclass(frozen=True, slots=True, kw_only=True)
class CacheStats:
    """One lookup batch: laws asked for, answered from the cache, and sent out (distinct misses)."""

    asked: int
    hits: int
    evaluated: int

    @property
    def hit_rate(self) -> float:
        return self.hits / self.asked if self.asked else 0.0


class EvaluationCache:
    """Evaluations by (tokens, constants, problem hash); misses are evaluated once, in candidate order."""

    def __init__(self, problem_hash: str) -> None:
        self.problem_hash = problem_hash
        self._entries: dict[tuple, Evaluation] = {}

    def _key(self, law: ControlLaw) -> tuple:
        return (law.tokens, law.constants, self.problem_hash)

    def __len__(self) -> int:
        return len(self._entries)

    def seen(self, laws: Sequence[ControlLaw]) -> set[tuple]:
        """The ``(tokens, constants)`` of those ``laws`` already in the cache."""
        return {(law.tokens, law.constants) for law in laws if self._key(law) in self._entries}

    def evaluate(self, laws: Sequence[ControlLaw], evaluate: Evaluate) -> tuple[list[Evaluation], CacheStats]:
        """Evaluations of ``laws`` (in order), calling ``evaluate`` only on distinct unseen laws.

        A law repeated within the batch counts as a hit after its first occurrence.
        """
        misses: dict[tuple, ControlLaw] = {}
        for law in laws:
            key = self._key(law)
            if key not in self._entries and key not in misses:
                misses[key] = law
        if misses:
            evaluations = evaluate(list(misses.values()))
            if len(evaluations) != len(misses):
                raise ValueError(f"the evaluator returned {len(evaluations)} evaluations for {len(misses)} laws")
            self._entries.update(zip(misses, evaluations, strict=True))
        results = [self._entries[self._key(law)] for law in laws]
        return results, CacheStats(asked=len(laws), hits=len(laws) - len(misses), evaluated=len(misses))
