"""Numerical evaluation of sympy expressions by walking the tree (no ``lambdify``).

``sympy.lambdify`` generates Python source and ``exec``s it; crystalbox never executes
generated code. :func:`evaluate_expressions` instead walks each expression tree once per
call and applies the numpy function of every node. Only the node types that the averaged
equations of a control law built from {+, −, ·, sin, cos, exp} can contain are accepted:
``Add``, ``Mul``, ``Pow`` with a numeric exponent, ``sin``, ``cos``, ``exp``, symbols and
real numbers (including ``pi`` and ``E``). Anything else raises
:class:`~crystalbox.errors.ExpressionError` naming the node.

Shared subtrees are evaluated once per call (a cache keyed on the sympy node), which
matters for Jacobians: the derivative expressions repeat large parts of the integrand.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import sympy

from crystalbox import ExpressionError

_FUNCTIONS = {sympy.sin: np.sin, sympy.cos: np.cos, sympy.exp: np.exp}


def evaluate_expressions(
    expressions: Sequence[sympy.Expr], values: Mapping[sympy.Symbol, float | np.ndarray]
) -> list[np.ndarray]:
    """Evaluate sympy expressions on numbers or numpy arrays.

    Parameters
    ----------
    expressions
        Expressions over the supported node types.
    values
        A value (a float or an array; arrays broadcast) for every free symbol.

    Returns
    -------
    list of numpy.ndarray
        One float array per expression, broadcast to the shape of the values it uses.

    Raises
    ------
    ExpressionError
        On an unsupported node type, a symbol without a value, or a non-real number.
    """
    cache: dict[sympy.Basic, np.ndarray] = {}
    return [np.asarray(_walk(expression, values, cache), dtype=float) for expression in expressions]


def _walk(node: sympy.Basic, values: Mapping[sympy.Symbol, object], cache: dict) -> object:
    # Iterative post-order walk: the derivative trees of deep laws can be deeper than
    # Python's recursion limit would like.
    stack: list[tuple[sympy.Basic, bool]] = [(node, False)]
    while stack:
        current, expanded = stack.pop()
        if current in cache:
            continue
        if current.is_Symbol:
            if current not in values:
                raise ExpressionError(f"no value for the symbol {current.name!r}")
            # numpy scalars, not Python floats: 0.0 ** -1 must give inf (reported as a
            # singular row by the caller), not raise ZeroDivisionError.
            cache[current] = np.asarray(values[current], dtype=float)
            continue
        if current.is_Number or current.is_NumberSymbol:
            if not current.is_real:
                raise ExpressionError(f"cannot evaluate the non-real number {current}")
            cache[current] = np.float64(float(current))
            continue
        if not expanded:
            _check_supported(current)
            stack.append((current, True))
            stack.extend((arg, False) for arg in current.args if arg not in cache)
            continue
        args = [cache[arg] for arg in current.args]
        if current.is_Add:
            result = args[0]
            for arg in args[1:]:
                result = result + arg
        elif current.is_Mul:
            result = args[0]
            for arg in args[1:]:
                result = result * arg
        elif current.is_Pow:
            base, exponent = args
            integer = current.exp.is_Integer
            result = base ** int(current.exp) if integer else np.power(base, exponent)
        else:
            result = _FUNCTIONS[current.func](args[0])
        cache[current] = result
    return cache[node]


def _check_supported(node: sympy.Basic) -> None:
    if node.is_Add or node.is_Mul:
        return
    if node.is_Pow:
        if not node.exp.is_Number or not node.exp.is_real:
            raise ExpressionError(f"cannot evaluate {node}: only numeric real exponents are supported")
        return
    if node.func in _FUNCTIONS and len(node.args) == 1:
        return
    raise ExpressionError(
        f"cannot evaluate the sympy node {type(node).__name__} in {str(node)[:80]!r}: "
        "only Add, Mul, Pow, sin, cos, exp, symbols and real numbers are supported"
    )
