"""Seeded corpora of control laws: the paper's tables and random trees from its initialiser.

Agreement tests and benchmarks compare evaluators on the same laws; these functions make
those laws reproducible from a seed.
"""

from __future__ import annotations

import random

from deap import gp

from .expression import ControlLaw, law_from_deap, parse_infix
from .primitives import Primitives, deap_primitive_set

SYNC_TABLE_LAWS = ("cos(xdot1)", "cos(xdot0)", "-xdot0", "sin(xdot1)", "-xdot1", "sin(xdot0)")
"""Table ``two_vdp_sync_results``: all reach |Ω0 − Ω1| = 0 on the sync preset."""

DESYNC_TABLE = (
    ("-xdot0*exp(exp(k) + cos(k))", 0.248),
    ("cos(exp(xdot1 + cos(cos(xdot0))))", 0.258),
    ("cos(exp(exp(xdot0)))", 0.875),
    ("sin(exp(xdot0))", 0.912),
    ("exp(k)", 0.999),
    ("xdot1", 1.000),
    ("xdot0", 1.000),
    ("k", 1.000),
)
"""Table ``two_vdp_desync_results``: law and printed exp(−|Ω0 − Ω1|) on the desync preset."""


def table_laws(primitives: Primitives) -> list[ControlLaw]:
    """Every law of the paper's two result tables, k = 1."""
    formulas = list(SYNC_TABLE_LAWS) + [formula for formula, _ in DESYNC_TABLE]
    return [parse_infix(formula, primitives) for formula in formulas]


def random_laws(
    primitives: Primitives,
    count: int,
    seed: int,
    *,
    min_height: int = 1,
    max_height: int = 4,
    distinct: bool = False,
) -> list[ControlLaw]:
    """``count`` trees from DEAP's ``genHalfAndHalf`` (the paper's initialiser), k = 1.

    With ``distinct``, repeated trees are skipped until ``count`` different ones are
    drawn (an initial population repeats small trees such as ``-k`` often). DEAP draws
    from the global :mod:`random` module; its state is saved and restored, so callers'
    randomness is untouched and the corpus depends on ``seed`` alone.
    """
    pset = deap_primitive_set(primitives)
    saved = random.getstate()
    random.seed(seed)
    laws: list[ControlLaw] = []
    try:
        while len(laws) < count:
            tree = gp.PrimitiveTree(gp.genHalfAndHalf(pset, min_=min_height, max_=max_height))
            law = law_from_deap(tree, primitives)
            if not (distinct and law in laws):
                laws.append(law)
    finally:
        random.setstate(saved)
    return laws
