"""The tree-walking evaluator against sympy's own arbitrary-precision evaluation."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

from analysis import evaluate_expressions
from crystalbox import ExpressionError
from crystalbox.expression import symbol

X, Y, Z = symbol("x"), symbol("y"), symbol("z")


def _random_expression(rng: np.random.Generator, depth: int) -> sympy.Expr:
    if depth == 0 or rng.random() < 0.2:
        choice = rng.integers(4)
        return [X, Y, Z, sympy.Float(rng.normal())][choice]
    kind = rng.integers(7)
    a = _random_expression(rng, depth - 1)
    if kind == 0:
        return a + _random_expression(rng, depth - 1)
    if kind == 1:
        return a * _random_expression(rng, depth - 1)
    if kind == 2:
        return sympy.sin(a)
    if kind == 3:
        return sympy.cos(a)
    if kind == 4:
        return sympy.exp(sympy.cos(a))
    if kind == 5:
        return a ** int(rng.integers(-2, 4)) if a != 0 else a
    return sympy.Rational(1, 3) * a + sympy.pi


def test_matches_sympy_evalf_on_random_trees(rng):
    values = {X: 0.37, Y: -1.21, Z: 2.05}
    checked = 0
    for _ in range(60):
        expression = _random_expression(rng, 4)
        reference = expression.subs(values).evalf(30)
        if not (reference.is_real and reference.is_finite):
            continue
        (got,) = evaluate_expressions([expression], values)
        assert float(got) == pytest.approx(float(reference), rel=1e-12, abs=1e-12)
        checked += 1
    assert checked >= 40


def test_broadcasts_over_arrays_and_shares_subtrees():
    t = np.linspace(0.0, 1.0, 7)
    shared = sympy.sin(X * Y)
    first, second = evaluate_expressions([shared**2, shared + Y], {X: t, Y: 2.0})
    np.testing.assert_allclose(first, np.sin(2 * t) ** 2, rtol=1e-15)
    np.testing.assert_allclose(second, np.sin(2 * t) + 2.0, rtol=1e-15)


def test_division_by_zero_gives_inf_not_an_exception():
    with np.errstate(divide="ignore"):
        (value,) = evaluate_expressions([1 / X], {X: 0.0})
    assert np.isinf(value)


def test_unsupported_nodes_and_missing_symbols_are_errors():
    with pytest.raises(ExpressionError, match="log"):
        evaluate_expressions([sympy.log(X)], {X: 1.0})
    with pytest.raises(ExpressionError, match="'y'"):
        evaluate_expressions([X + Y], {X: 1.0})
    with pytest.raises(ExpressionError, match="exponent"):
        evaluate_expressions([X**Y], {X: 1.0, Y: 2.0})
