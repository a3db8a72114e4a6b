"""The tree-walking evaluator against sympy's own arbitrary-precision evaluation."""

from __future__ import annotations

import numpy as np
import pytest
import sympy

from scipy.special import j0, j1

from analysis import evaluate_expressions
from analysis.numeric import compile_expressions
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


def test_run_floats_matches_run_on_random_trees(rng):
    program_values = {X: 0.37, Y: -1.21, Z: 2.05}
    checked = 0
    for _ in range(60):
        program = compile_expressions([_random_expression(rng, 4), _random_expression(rng, 3)])
        with np.errstate(all="ignore"):
            reference = [float(r) for r in program.run(program_values)]
        try:
            got = program.run_floats(program_values)
        except ArithmeticError:  # where run gives inf or NaN through a power
            assert not all(np.isfinite(reference))
            continue
        if not all(np.isfinite(reference)):
            continue
        assert all(isinstance(g, float) for g in got)
        np.testing.assert_allclose(got, reference, rtol=1e-13, atol=1e-13)
        checked += 1
    assert checked >= 40


def test_run_floats_raises_where_run_gives_inf_or_nan():
    program = compile_expressions([1 / X, X ** sympy.Rational(1, 3)])
    with np.errstate(all="ignore"):
        infinite, _ = program.run({X: 0.0})
        _, not_real = program.run({X: -8.0})
    assert np.isinf(infinite) and np.isnan(not_real)
    for value in (0.0, -8.0):
        with pytest.raises(ArithmeticError):
            program.run_floats({X: value})
    with pytest.raises(ExpressionError, match="'x'"):
        program.run_floats({Y: 1.0})


def test_bind_folds_the_fixed_inputs_and_keeps_the_values(rng):
    """Random trees with y fixed to a float and z to an array: the bound program on x
    equals the original on all three (regrouped sums and products: rounding only)."""
    nodes = np.linspace(-1.0, 1.0, 9)
    checked = 0
    for _ in range(40):
        expressions = [_random_expression(rng, 4), _random_expression(rng, 3) + X * Y * Z]
        program = compile_expressions(expressions)
        with np.errstate(all="ignore"):
            reference = [np.broadcast_to(r, nodes.shape) for r in program.run({X: 0.37, Y: -1.21, Z: nodes})]
            bound = program.bind({Y: -1.21, Z: nodes})
            got = [np.broadcast_to(r, nodes.shape) for r in bound.run({X: 0.37})]
            averaged = program.bind({Y: -1.21, Z: nodes}, average=True)
            means = averaged.run({X: 0.37})
        if not all(np.all(np.isfinite(r)) for r in reference):
            continue
        assert bound.inputs == (X,) and averaged.inputs == (X,)
        assert len(bound.instructions) <= len(program.instructions)
        for r, g, m in zip(reference, got, means):
            scale = max(1.0, float(np.max(np.abs(r))))
            np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-12 * scale)
            assert float(m) == pytest.approx(float(np.mean(r)), rel=1e-12, abs=1e-12 * scale)
        checked += 1
    assert checked >= 25


def test_bind_average_is_the_fast_phase_mean_bessel_and_harmonics():
    """On 64 uniform nodes of τ the mean of x cos²τ + cos(a x cos τ) + y sin τ cos τ is
    x/2 + J0(a x) (Jacobi–Anger) to rounding; the polynomial parts become scalar arithmetic."""
    tau, a = symbol("tau"), symbol("a")
    nodes = 2 * np.pi * np.arange(64) / 64
    expression = X * sympy.cos(tau) ** 2 + sympy.cos(a * X * sympy.cos(tau)) + Y * sympy.sin(tau) * sympy.cos(tau)
    derivative = sympy.diff(expression, X)
    program = compile_expressions([expression, derivative]).bind({tau: nodes, a: 1.3}, average=True)
    assert program.inputs == (X, Y)
    for x in (0.2, 0.9, 1.7):
        value, slope = program.run_floats({X: x, Y: 0.4})
        assert value == pytest.approx(x / 2 + j0(1.3 * x), abs=1e-14)
        assert slope == pytest.approx(0.5 - 1.3 * j1(1.3 * x), abs=1e-14)
    # Only cos(a x cos τ), its sine and the products with them run on the nodes: the
    # y sin τ cos τ term (mean 0 to rounding) and x cos²τ are scalar work.
    assert sum(op == "mean" for op, _, _ in program.instructions) == 2
    assert "y" not in {s.name for s in _used_inputs(program)}


def _used_inputs(program):
    used = {a for _, args, _ in program.instructions for a in args} | set(program.outputs)
    return {s for i, s in enumerate(program.inputs) if i in used}
