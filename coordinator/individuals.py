"""DEAP's creator classes for the coordinator: created here, once, and nowhere else.

``creator.create`` makes module-level globals in :mod:`deap.creator`; creating a class
twice warns and replaces it, so :func:`individual_class` creates each one only if it
is absent. The fitness has one weight -1 (minimise) per cost of the problem.
"""

from __future__ import annotations

from deap import base, creator, gp


def individual_class(n_costs: int) -> type:
    """The DEAP individual class (a ``gp.PrimitiveTree``) whose fitness minimises ``n_costs`` costs."""
    if n_costs < 1:
        raise ValueError(f"a fitness needs at least one cost, got {n_costs}")
    fitness = f"CrystalboxFitness{n_costs}"
    individual = f"CrystalboxIndividual{n_costs}"
    if not hasattr(creator, fitness):
        creator.create(fitness, base.Fitness, weights=(-1.0,) * n_costs)
    if not hasattr(creator, individual):
        creator.create(individual, gp.PrimitiveTree, fitness=getattr(creator, fitness))
    return getattr(creator, individual)
