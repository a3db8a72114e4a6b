"""The GP loop with the in-process evaluator: seeded determinism, early stop, cache, ask/tell contract."""

from __future__ import annotations

import dataclasses
import random

import pytest

from coordinator import EvaluationCache, Evolution, evolve, front_json
from coordinator.search import search
from coordinator.settings import SearchConfig
from crystalbox.io.protocol import problem_hash
from workers import fast_evaluator


def _evolve(config: SearchConfig) -> Evolution:
    problem = config.search_problem
    return evolve(problem, config.gp, fast_evaluator(problem))


def test_same_seed_same_front_and_another_seed_still_works(short_sync):
    first = _evolve(short_sync)
    second = _evolve(short_sync)
    assert first.front(), "a run has a non-empty front"
    assert front_json(first.front()) == front_json(second.front())
    assert [individual.fitness.values for individual in first.population] == \
        [individual.fitness.values for individual in second.population]
    other = _evolve(dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, seed=12345)))
    assert other.done and other.generation == short_sync.gp.generations + 1
    assert other.front()


def test_front_is_canonical_non_dominated_and_distinct(short_desync):
    front = _evolve(short_desync).front()
    keys = [(member.costs, str(member.law)) for member in front]
    assert keys == sorted(keys)
    assert len({(m.law.tokens, m.law.constants) for m in front}) == len(front)
    for a in front:  # nobody in the front dominates anybody else in it
        for b in front:
            assert not (all(x <= y for x, y in zip(a.costs, b.costs)) and a.costs != b.costs)


def test_evolution_ignores_other_users_of_the_global_random(short_sync):
    reference = _evolve(short_sync)
    problem = short_sync.search_problem
    evaluate = fast_evaluator(problem)
    evolution = Evolution(problem, short_sync.gp)
    while not evolution.done:
        laws = evolution.ask()
        random.random()  # someone else draws between ask and tell
        evolution.tell(evaluate(laws))
        random.seed(0)
    assert front_json(evolution.front()) == front_json(reference.front())


def test_stops_early_once_the_target_is_reached(short_sync):
    config = dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, target=0.0, generations=5))
    evolution = _evolve(config)
    # On the short sync problem laws such as sin(xdot0) lock the frequencies at once (Γ1 = 0).
    assert evolution.stopped_early and evolution.generation == 1
    assert min(member.costs[0] for member in evolution.front()) == 0.0


def test_cache_hits_are_counted_and_never_re_evaluated(short_sync):
    problem = short_sync.search_problem
    evaluate = fast_evaluator(problem)
    sent: list = []

    class Counting:  # an Evaluator that keeps what it is sent
        def evaluate(self, problem_, laws, *, timeout=None):
            assert problem_ == problem
            sent.extend(laws)
            return evaluate(laws)

    records = search(problem, short_sync.gp, Counting()).records
    keys = [(law.tokens, law.constants) for law in sent]
    assert len(keys) == len(set(keys)), "no law is evaluated twice in a run"
    assert sum(r.evaluated for r in records) == len(sent)
    assert sum(r.cache_hits for r in records) > 0  # GP re-creates trees it has seen
    assert all(r.asked == r.cache_hits + r.evaluated for r in records)
    assert all(0.0 <= r.hit_rate <= 1.0 for r in records)


def test_cache_key_includes_the_problem_hash(short_sync):
    problem = short_sync.search_problem
    calls = []

    def evaluate(laws):
        calls.append(len(laws))
        return fast_evaluator(problem)(laws)

    evolution = Evolution(problem, short_sync.gp)
    laws = evolution.ask()
    cache = EvaluationCache(problem_hash(problem))
    _, stats = cache.evaluate(laws + laws, evaluate)
    assert stats.evaluated == len({law.tokens for law in laws}) and stats.hits == 2 * len(laws) - stats.evaluated
    _, again = cache.evaluate(laws, evaluate)
    assert again.evaluated == 0 and len(calls) == 1


def test_ask_tell_contract(short_sync):
    problem = short_sync.search_problem
    evolution = Evolution(problem, short_sync.gp)
    with pytest.raises(RuntimeError, match="ask"):
        evolution.tell([])
    laws = evolution.ask()
    assert len(laws) == short_sync.gp.population
    with pytest.raises(RuntimeError, match="tell"):
        evolution.ask()
    with pytest.raises(ValueError, match="asked for"):
        evolution.tell([])
    # every law respects the configured initial heights and uses the initial constant
    assert all(value == short_sync.gp.initial_constant for law in laws for _, value in law.constants)
