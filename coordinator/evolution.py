"""NSGA-II genetic programming on DEAP, in ask/tell form.

::

    evolution = Evolution(problem, gp)
    while not evolution.done:
        laws = evolution.ask()                 # the candidates whose costs are needed
        evolution.tell(evaluate(laws))         # their evaluations, in the same order
    front = evolution.front()

One generation, mu + lambda style (the paper's table ``tab:setup``; every number from
:class:`~coordinator.settings.GPSettings`)::

    generation 0:  P = genHalfAndHalf(min_height, max_height) × population; evaluate P
                   P = selNSGA2(P, population)            # ranks and crowding distances
    generation g:  parents = selTournament(P, population, tournament_size)
                   O = varOr(parents, population, crossover_probability, mutation_probability)
                       mate   = cxOnePoint,                      staticLimit(height, crossover_max_height)
                       mutate = mutUniform(genFull(0, 2)),        staticLimit(height, mutation_max_height)
                   evaluate the offspring whose fitness varOr invalidated
                   P = selNSGA2(P + O, population)
    stop after ``generations`` bred generations, or as soon as min Γ1 <= ``target``.

``selTournament`` on a multi-objective fitness compares lexicographically (Γ1 first,
then length), which is DEAP's behaviour and what the paper's setup names.

Randomness: DEAP draws from the global :mod:`random`. The global generator is seeded
from ``gp.seed`` here, and its state is saved after every ``ask``/``tell`` and restored
before the next, so the evolution depends only on the seed and on the costs told back,
whatever else in the process draws from :mod:`random` in between (a second run, a
library). Costs that are not finite (an unmeasured frequency) and laws beyond the
problem's tree limits get the problem's penalty cost, so NSGA-II never sorts NaN.
"""

from __future__ import annotations

import logging
import math
import operator
import random
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from deap import base, gp, tools
from deap.algorithms import varOr

from crystalbox import (ControlLaw, Evaluation, Problem, deap_primitive_set, law_from_deap, law_to_deap,
                        to_infix)
from crystalbox.errors import ExpressionError
from crystalbox.evaluation import costs_of
from crystalbox.expression import TreeLimits

from .individuals import individual_class
from .settings import GPSettings

logger = logging.getLogger(__name__)

MUTATION_MIN_HEIGHT = 0  # mutUniform's replacement subtrees: genFull with heights 0..2
MUTATION_MAX_HEIGHT = 2
_UNBOUNDED = TreeLimits(max_nodes=10**9, max_height=10**6, max_bytes=10**12)


@dataclass(frozen=True, slots=True, kw_only=True)
class GenerationSummary:
    """What one ``tell`` did: the generation, how many laws were told, the best first cost."""

    generation: int
    told: int
    penalised_unsent: int  # laws beyond the tree limits, penalised without evaluation
    best_first_cost: float
    front_size: int


@dataclass(frozen=True, slots=True, kw_only=True)
class Scored:
    """A law with the costs NSGA-II used (finite) and the evaluation behind them (None if unsent)."""

    law: ControlLaw
    costs: tuple[float, ...]
    evaluation: Evaluation | None

    @property
    def flags(self) -> tuple[str, ...]:
        if self.evaluation is None:
            return ("beyond_tree_limits",)
        penalty = () if self.evaluation.penalty is None else (f"penalty:{self.evaluation.penalty}",)
        return self.evaluation.flags + penalty


@dataclass(frozen=True, slots=True, kw_only=True)
class EvolutionSnapshot:
    """An :class:`Evolution` between two generations, as plain values: enough to continue it exactly.

    ``random_state`` is :func:`random.getstate`'s tuple ``(version, (625 ints), gauss_next)``;
    ``population`` is in the evolution's order (tournament selection draws indices into it).

    ``same_as[i]`` is the first slot holding the same individual as slot ``i`` (``i`` itself
    if none before does). It is part of the state: DEAP's ``varOr`` reproduces an
    individual by reference, so one individual can fill several slots, and NSGA-II's
    ``assignCrowdingDist`` then writes one crowding distance for all of them (the last
    slot's), which decides the order of the next selection among equal costs. An
    evolution restored with those slots as separate individuals selects differently.
    """

    generation: int  # the next generation to ask for
    done: bool
    stopped_early: bool
    random_state: tuple
    population: tuple[Scored, ...]
    same_as: tuple[int, ...]


def distinct_slots(size: int) -> tuple[int, ...]:
    """``same_as`` of a population of ``size`` separate individuals (a log written before ``same_as``)."""
    return tuple(range(size))


def check_same_as(same_as: object, population: Sequence[Scored]) -> tuple[int, ...]:
    """``same_as`` of ``population`` validated (it comes from a file): each slot names its first occurrence.

    Raises
    ------
    ValueError
        If it is not one int per slot, ``same_as[i]`` is not a first slot at or before
        ``i``, or two slots said to hold one individual hold different laws or costs.
    """
    if not isinstance(same_as, (tuple, list)) or len(same_as) != len(population):
        raise ValueError(f"same_as must list one slot per population member ({len(population)})")
    for i, first in enumerate(same_as):
        if not isinstance(first, int) or isinstance(first, bool) or not 0 <= first <= i or same_as[first] != first:
            raise ValueError(f"same_as[{i}] must be the first slot of its individual, at or before {i}: {first!r}")
        a, b = population[i], population[first]
        if (a.law.tokens, a.law.constants, a.costs) != (b.law.tokens, b.law.constants, b.costs):
            raise ValueError(f"same_as[{i}] = {first}, but the two slots hold different laws or costs")
    return tuple(same_as)


def check_random_state(state: object) -> tuple:
    """``state`` as a :func:`random.setstate` tuple, validated (it comes from a file).

    Raises
    ------
    ValueError
        If it is not ``(3, 625 ints in [0, 2**32), None or a float)`` with the last int <= 624.
    """
    if not isinstance(state, (tuple, list)) or len(state) != 3:
        raise ValueError("a random state must be [version, internal state, gauss_next]")
    version, internal, gauss_next = state
    if version != 3 or isinstance(version, bool):
        raise ValueError(f"random state version must be 3, got {version!r}")
    if (not isinstance(internal, (tuple, list)) or len(internal) != 625
            or not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2**32 for x in internal)
            or internal[-1] > 624):
        raise ValueError("a random state's internal state must be 624 words in [0, 2**32) and an index <= 624")
    if gauss_next is not None and not isinstance(gauss_next, float):
        raise ValueError(f"gauss_next must be None or a float, got {type(gauss_next).__name__}")
    return (3, tuple(internal), gauss_next)


class Evolution:
    """The GP search as an ask/tell object.

    Parameters
    ----------
    problem
        What the laws are built from (primitives), the tree limits and the penalty.
    gp_settings
        Population, generations, operators and their probabilities, seed, target.

    Raises
    ------
    ValueError
        If the problem has no costs.
    """

    def __init__(self, problem: Problem, gp_settings: GPSettings) -> None:
        self.problem = problem
        self.settings = gp_settings
        self._individual = individual_class(len(problem.objectives.costs))
        self._pset = deap_primitive_set(problem.primitives)
        toolbox = base.Toolbox()
        toolbox.register("expr", gp.genHalfAndHalf, pset=self._pset,
                         min_=gp_settings.min_height, max_=gp_settings.max_height)
        toolbox.register("individual", tools.initIterate, self._individual, toolbox.expr)
        toolbox.register("mate", gp.cxOnePoint)
        toolbox.register("mutation_subtree", gp.genFull, min_=MUTATION_MIN_HEIGHT, max_=MUTATION_MAX_HEIGHT)
        toolbox.register("mutate", gp.mutUniform, expr=toolbox.mutation_subtree, pset=self._pset)
        height = operator.attrgetter("height")
        toolbox.decorate("mate", gp.staticLimit(key=height, max_value=gp_settings.crossover_max_height))
        toolbox.decorate("mutate", gp.staticLimit(key=height, max_value=gp_settings.mutation_max_height))
        self._toolbox = toolbox
        self._random_state = random.Random(gp_settings.seed).getstate()
        self.generation = 0
        self.population: list[Any] = []
        self._offspring: list[Any] | None = None
        self._asked: list[Any] = []
        self.done = False
        self.stopped_early = False

    @contextmanager
    def _random(self) -> Iterator[None]:
        """DEAP's global generator, in this evolution's state for the duration of the block."""
        saved = random.getstate()
        random.setstate(self._random_state)
        try:
            yield
        finally:
            self._random_state = random.getstate()
            random.setstate(saved)

    def _law(self, individual: Any, limits: TreeLimits) -> ControlLaw:
        return law_from_deap(individual, self.problem.primitives, limits=limits,
                             default_constant=self.settings.initial_constant)

    def ask(self) -> list[ControlLaw]:
        """The laws whose evaluations :meth:`tell` needs next, in a fixed order.

        Raises
        ------
        RuntimeError
            If the evolution is done, or the previous ask was not told.
        """
        if self.done:
            raise RuntimeError("the evolution is done: nothing to ask")
        if self._offspring is not None:
            raise RuntimeError("tell() the previous ask's evaluations first")
        with self._random():
            if self.generation == 0:
                offspring = [self._toolbox.individual() for _ in range(self.settings.population)]
            else:
                parents = tools.selTournament(self.population, len(self.population),
                                              tournsize=self.settings.tournament_size)
                offspring = varOr(parents, self._toolbox, self.settings.population,
                                  self.settings.crossover_probability, self.settings.mutation_probability)
        self._offspring = offspring
        self._asked = []
        laws = []
        self._unsent = 0
        for individual in offspring:
            if individual.fitness.valid:  # reproduced unchanged by varOr: its costs are known
                continue
            try:
                law = self._law(individual, self.problem.limits)
            except ExpressionError:  # too large for the workers' decoder: penalise, do not send
                law = self._law(individual, _UNBOUNDED)
                self._assign(individual, Scored(law=law, costs=self._penalty_costs(law), evaluation=None))
                self._unsent += 1
                continue
            self._asked.append(individual)
            laws.append(law)
        return laws

    def _penalty_costs(self, law: ControlLaw) -> tuple[float, ...]:
        return costs_of(self.problem, law, None)

    def _finite(self, law: ControlLaw, costs: Sequence[float]) -> tuple[float, ...]:
        penalty = self._penalty_costs(law)
        return tuple(float(c) if math.isfinite(c) else p for c, p in zip(costs, penalty, strict=True))

    @staticmethod
    def _assign(individual: Any, scored: Scored) -> None:
        individual.fitness.values = scored.costs
        individual.scored = scored

    def tell(self, evaluations: Sequence[Evaluation]) -> GenerationSummary:
        """Take the evaluations of the last :meth:`ask`'s laws (same order) and select the next population.

        Raises
        ------
        RuntimeError
            If nothing was asked.
        ValueError
            If the number of evaluations differs from the number of laws asked.
        """
        if self._offspring is None:
            raise RuntimeError("ask() first")
        if len(evaluations) != len(self._asked):
            raise ValueError(f"asked for {len(self._asked)} evaluations, told {len(evaluations)}")
        for individual, evaluation in zip(self._asked, evaluations, strict=True):
            self._assign(individual, Scored(law=evaluation.law, costs=self._finite(evaluation.law, evaluation.costs),
                                            evaluation=evaluation))
        offspring, self._offspring = self._offspring, None
        pool = offspring if self.generation == 0 else self.population + offspring
        with self._random():
            self.population = tools.selNSGA2(pool, self.settings.population)
        best = min(individual.fitness.values[0] for individual in self.population)
        summary = GenerationSummary(generation=self.generation, told=len(evaluations),
                                    penalised_unsent=self._unsent, best_first_cost=best,
                                    front_size=len(self.front()))
        target = self.settings.target
        if target is not None and best <= target:
            self.done = self.stopped_early = True
        elif self.generation >= self.settings.generations:
            self.done = True
        self.generation += 1
        return summary

    def snapshot(self) -> EvolutionSnapshot:
        """The state between two generations (after :meth:`tell`), for the run log and :meth:`restore`.

        Raises
        ------
        RuntimeError
            If an ask has not been told yet (the offspring in flight are not part of a snapshot).
        """
        if self._offspring is not None:
            raise RuntimeError("snapshot() between generations: tell() the last ask first")
        first: dict[int, int] = {}
        same_as = tuple(first.setdefault(id(individual), slot) for slot, individual in enumerate(self.population))
        return EvolutionSnapshot(generation=self.generation, done=self.done, stopped_early=self.stopped_early,
                                 random_state=self._random_state,
                                 population=tuple(individual.scored for individual in self.population),
                                 same_as=same_as)

    @classmethod
    def restore(cls, problem: Problem, gp_settings: GPSettings, snapshot: EvolutionSnapshot) -> Evolution:
        """An evolution that continues exactly where ``snapshot`` was taken.

        The individuals are rebuilt from their laws' tokens (the tree is the law; constants
        live in the law, not the tree), with the costs NSGA-II used as their fitness; slots
        that held one individual (``snapshot.same_as``) hold one individual again.

        Raises
        ------
        ValueError
            If the random state or ``same_as`` is malformed, or a member's costs do not
            match the problem.
        """
        evolution = cls(problem, gp_settings)
        evolution._random_state = check_random_state(snapshot.random_state)
        same_as = check_same_as(snapshot.same_as, snapshot.population)
        n_costs = len(problem.objectives.costs)
        population = []
        for slot, scored in enumerate(snapshot.population):
            if len(scored.costs) != n_costs or not all(math.isfinite(c) for c in scored.costs):
                raise ValueError(f"a snapshot member needs {n_costs} finite costs, got {scored.costs!r}")
            if same_as[slot] != slot:
                population.append(population[same_as[slot]])
                continue
            individual = evolution._individual(law_to_deap(scored.law, evolution._pset))
            evolution._assign(individual, scored)
            population.append(individual)
        evolution.population = population
        evolution.generation = snapshot.generation
        evolution.done = snapshot.done
        evolution.stopped_early = snapshot.stopped_early
        return evolution

    def front(self) -> tuple[Scored, ...]:
        """The first non-dominated front of the population: distinct laws, sorted by costs then infix."""
        if not self.population:
            return ()
        (first, *_) = tools.sortNondominated(self.population, len(self.population), first_front_only=True)
        unique: dict[tuple, Scored] = {}
        for individual in first:
            scored: Scored = individual.scored
            unique.setdefault((scored.law.tokens, scored.law.constants), scored)
        return tuple(sorted(unique.values(), key=lambda s: (s.costs, to_infix(s.law))))


def evolve(problem: Problem, gp_settings: GPSettings,
           evaluate: Callable[[Sequence[ControlLaw]], Sequence[Evaluation]], *,
           on_generation: Callable[[GenerationSummary], None] | None = None) -> Evolution:
    """Run an :class:`Evolution` to the end with ``evaluate(laws) -> evaluations``; returns it, done.

    ``on_generation(summary)`` is called after every generation.
    """
    evolution = Evolution(problem, gp_settings)
    while not evolution.done:
        summary = evolution.tell(evaluate(evolution.ask()))
        if on_generation is not None:
            on_generation(summary)
    return evolution


__all__ = ["Evolution", "EvolutionSnapshot", "GenerationSummary", "Scored", "check_random_state", "check_same_as",
           "distinct_slots", "evolve"]
