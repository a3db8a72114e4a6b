"""Fitting a law's constants before it is scored, as :class:`crystalbox.problem.ConstantFit` says.

:func:`fit_many` is what a worker runs on a request (and what the coordinator's
in-process evaluator runs): laws without constants are scored in one kernel call; each
law with constants is fitted by the problem's optimiser within ``budget`` simulations
and returned with its fitted constants. Everything is deterministic: the result is a
function of the law's tree and the problem only (every fit starts at ``initial``).

Optimisers
----------
``leastsq``
    ``scipy.optimize.least_squares(method="lm")`` on the residual vector
    ``(Γ1, 0, ..., 0)`` (padded so that LM has at least as many residuals as
    constants), with ``max_nfev = budget - 1``. Γ1 from zero crossings is piecewise
    constant in the constants: the forward-difference Jacobian (step ~1.5e-8·|k|) is
    almost always exactly zero and LM returns the initial value. That is the paper's
    method, reproduced honestly, not improved.
``bounded``
    Derivative-free, per constant in turn (coordinate search): half the per-constant
    budget on a uniform grid over ``[lower, upper]`` plus the current value (one kernel
    call), the rest on Brent's bounded method (``minimize_scalar(method="bounded")``)
    in the bracket of grid neighbours around the best point.

In both, the best point seen wins (ties: the first seen), so a fit never returns a
worse first cost than its starting point.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
from scipy import optimize

from crystalbox import ControlLaw, Evaluation
from crystalbox.problem import ConstantFit, ConstantOptimizer

from .fast import FastEvaluator

logger = logging.getLogger(__name__)


class _Budgeted:
    """Evaluates constant assignments of one law, remembering the best and counting simulations."""

    def __init__(self, evaluator: FastEvaluator, law: ControlLaw, budget: int) -> None:
        self.evaluator = evaluator
        self.law = law
        self.names = tuple(name for name, _ in law.constants)
        self.left = budget
        self.best: Evaluation | None = None
        self.cache: dict[tuple[float, ...], Evaluation] = {}

    def many(self, points: Sequence[Sequence[float]]) -> list[Evaluation]:
        """Evaluate points (clipped to what the budget has left; cached ones are free)."""
        fresh: list[tuple[float, ...]] = []
        for point in points:
            key = tuple(float(v) for v in point)
            if key not in self.cache and key not in fresh and all(math.isfinite(v) for v in key):
                fresh.append(key)
        fresh = fresh[: max(self.left, 0)]
        if fresh:
            evaluations = self.evaluator.evaluate_constants(self.law, [dict(zip(self.names, p)) for p in fresh])
            self.left -= len(fresh)
            for key, evaluation in zip(fresh, evaluations, strict=True):
                self.cache[key] = evaluation
                if self.best is None or _first_cost(evaluation) < _first_cost(self.best):
                    self.best = evaluation
        keys = [tuple(float(v) for v in point) for point in points]
        return [self.cache[k] for k in keys if k in self.cache]

    def cost(self, point: Sequence[float]) -> float:
        """The first cost at ``point``; past the budget, the best seen (flat, so optimisers stop)."""
        found = self.many([point])
        if found:
            return _first_cost(found[0])
        return _first_cost(self.best) if self.best is not None else math.inf


def _first_cost(evaluation: Evaluation) -> float:
    value = evaluation.costs[0]
    return value if math.isfinite(value) else math.inf  # NaN (no frequency) ranks last


def _fit_leastsq(state: _Budgeted, start: tuple[float, ...], fit: ConstantFit) -> None:
    size = len(start)
    penalty = 1e300

    def residual(x: np.ndarray) -> np.ndarray:
        cost = state.cost(tuple(x))
        out = np.zeros(size)  # LM needs at least as many residuals as unknowns
        out[0] = cost if math.isfinite(cost) else penalty
        return out

    if state.left <= 0:
        return
    try:
        optimize.least_squares(residual, np.array(start), method="lm", max_nfev=max(state.left, 1))
    except (ValueError, FloatingPointError) as error:  # e.g. a non-finite residual in LM's steps
        logger.debug("leastsq stopped on %s: %s", state.law.tokens, error)


def _fit_bounded(state: _Budgeted, start: tuple[float, ...], fit: ConstantFit) -> None:
    point = list(start)
    per_constant = max(state.left // len(point), 1)
    for i in range(len(point)):
        grid_size = max(per_constant // 2, 2)
        grid = [float(v) for v in np.linspace(fit.lower, fit.upper, grid_size)]
        candidates = sorted(set(grid + [point[i]]))
        evaluations = state.many([point[:i] + [v] + point[i + 1:] for v in candidates])
        if not evaluations:
            break
        costs = [_first_cost(e) for e in evaluations]
        best = int(np.argmin(costs))  # first minimum: deterministic ties
        point[i] = candidates[best]
        left = min(per_constant - len(candidates), state.left)
        if left < 1:
            continue
        low = candidates[max(best - 1, 0)]
        high = candidates[min(best + 1, len(candidates) - 1)]
        if high > low:
            fixed = list(point)
            result = optimize.minimize_scalar(
                lambda v: state.cost(fixed[:i] + [float(v)] + fixed[i + 1:]),
                bounds=(low, high), method="bounded", options={"maxiter": left, "xatol": 1e-6},
            )
            if state.cost(fixed[:i] + [float(result.x)] + fixed[i + 1:]) < costs[best]:
                point[i] = float(result.x)


_FITTERS = {ConstantOptimizer.LEASTSQ: _fit_leastsq, ConstantOptimizer.BOUNDED: _fit_bounded}


def fit_constants(evaluator: FastEvaluator, law: ControlLaw, fit: ConstantFit) -> Evaluation:
    """Fit the constants of one law and return the evaluation at the best point found.

    Parameters
    ----------
    evaluator
        The compiled evaluator of the problem.
    law
        The law; its constant values are ignored, the fit starts at ``fit.initial``.
    fit
        Optimiser, start, budget (simulations, at least 1) and bounds.

    Returns
    -------
    Evaluation
        Its ``law`` carries the fitted constants.
    """
    if not law.constants or fit.optimizer is ConstantOptimizer.NONE:
        return evaluator.evaluate(law)
    start = tuple(fit.initial for _ in law.constants)
    state = _Budgeted(evaluator, law, fit.budget)
    state.many([start])
    _FITTERS[fit.optimizer](state, start, fit)
    assert state.best is not None  # the start is always evaluated (budget >= 1)
    return state.best


def fit_many(evaluator: FastEvaluator, laws: Sequence[ControlLaw]) -> list[Evaluation]:
    """Score laws on ``evaluator.problem``, fitting constants as its ``constant_fit`` says.

    Laws without constants (or with the optimiser ``none``) share one kernel call; the
    order of the result is the order of ``laws``.
    """
    fit = evaluator.problem.constant_fit
    plain = [i for i, law in enumerate(laws) if not law.constants or fit.optimizer is ConstantOptimizer.NONE]
    results: list[Evaluation | None] = [None] * len(laws)
    if plain:
        for i, evaluation in zip(plain, evaluator.evaluate_many([laws[i] for i in plain]), strict=True):
            results[i] = evaluation
    for i, law in enumerate(laws):
        if results[i] is None:
            results[i] = fit_constants(evaluator, law, fit)
    return results  # type: ignore[return-value]
