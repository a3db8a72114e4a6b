"""Numerical evaluation of sympy expressions by walking the tree (no ``lambdify``).

``sympy.lambdify`` generates Python source and ``exec``s it; crystalbox never executes
generated code. :func:`evaluate_expressions` instead walks each expression tree once per
call and applies the numpy function of every node. Only the node types that the averaged
equations of a control law built from the primitive registry can contain are accepted:
``Add``, ``Mul``, ``Pow`` with a numeric exponent, symbols, real numbers (including ``pi``
and ``E``) and ``true``/``false``, plus the function nodes that the registry's sympy forms
produce, each with the numpy form its entry declares (``symbolic_nodes`` of
:data:`crystalbox.primitives.FUNCTIONS`: ``sin``, ``cos``, ``exp``, ``tanh``, and for the
protected division ``Piecewise``, ``Abs`` and ``<``). Anything else raises
:class:`~crystalbox.errors.ExpressionError` naming the node.

The expressions are first flattened into a :class:`Program`, a tape of numpy operations
in which shared subtrees appear once (Jacobian entries repeat large parts of the
integrand); running the tape touches no sympy object, so it is cheap enough for the
thousands of right-hand-side calls of an integration.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import sympy
from sympy.logic.boolalg import BooleanAtom

from crystalbox.errors import ExpressionError
from crystalbox.primitives import FUNCTIONS

@dataclass(frozen=True, slots=True, eq=False)
class Program:
    """Expressions flattened into a tape of numpy operations, evaluated without sympy.

    ``inputs`` are the free symbols in slot order; ``constants`` the numbers (and
    booleans, for ``Piecewise`` conditions) after them; ``instructions`` are
    ``(operation, argument slots, exponent)`` in topological order, each writing the next
    slot, where the operation is ``"add"``, ``"mul"``, ``"pow"`` or a sympy node class of
    the registry; ``outputs`` are the slots of the expressions. Walking the sympy tree once at
    compile time and only the tape afterwards makes an evaluation a few microseconds per
    node instead of the cost of hashing sympy objects.
    """

    inputs: tuple[sympy.Symbol, ...]
    constants: tuple[float | bool, ...]
    instructions: tuple[tuple[str | type, tuple[int, ...], int | float | None], ...]
    outputs: tuple[int, ...]

    def run(self, values: Mapping[sympy.Symbol, float | np.ndarray]) -> list[np.ndarray]:
        """Evaluate on a value (float or array) for every input symbol."""
        slots: list[object] = []
        for s in self.inputs:
            if s not in values:
                raise ExpressionError(f"no value for the symbol {s.name!r}")
            # numpy values, not Python floats: 0.0 ** -1 must give inf (reported as a
            # singular row by the caller), not raise ZeroDivisionError.
            slots.append(np.asarray(values[s], dtype=float))
        slots.extend(np.bool_(c) if isinstance(c, bool) else np.float64(c) for c in self.constants)
        for operation, args, exponent in self.instructions:
            if operation == "add":
                result = slots[args[0]]
                for a in args[1:]:
                    result = result + slots[a]
            elif operation == "mul":
                result = slots[args[0]]
                for a in args[1:]:
                    result = result * slots[a]
            elif operation == "pow":
                result = np.power(slots[args[0]], exponent)
            else:
                result = _NUMPY[operation](*(slots[a] for a in args))
            slots.append(result)
        return [np.asarray(slots[i], dtype=float) for i in self.outputs]


def _numpy_forms() -> Mapping[type, Callable[..., object]]:
    forms: dict[type, Callable[..., object]] = {}
    for function in FUNCTIONS.values():
        forms.update(function.symbolic_nodes)
    return MappingProxyType(forms)


_NUMPY = _numpy_forms()
"""numpy form of every sympy node class the registry's sympy forms produce (besides Add, Mul, Pow)."""


def compile_expressions(expressions: Sequence[sympy.Expr]) -> Program:
    """Flatten expressions into a :class:`Program` (shared subtrees appear once).

    Raises
    ------
    ExpressionError
        On an unsupported node type or a non-real number.
    """
    inputs = sorted({s for e in expressions for s in e.free_symbols}, key=lambda s: s.name)
    numbers: list[sympy.Basic] = []
    nodes: list[sympy.Basic] = []
    seen: set[sympy.Basic] = set(inputs)
    for expression in expressions:
        stack: list[tuple[sympy.Basic, bool]] = [(expression, False)]
        while stack:
            current, expanded = stack.pop()
            if current in seen and not expanded:
                continue
            if current.is_Number or current.is_NumberSymbol or isinstance(current, BooleanAtom):
                if not isinstance(current, BooleanAtom) and not current.is_real:
                    raise ExpressionError(f"cannot evaluate the non-real number {current}")
                seen.add(current)
                numbers.append(current)
                continue
            if not expanded:
                _check_supported(current)
                stack.append((current, True))
                stack.extend((arg, False) for arg in current.args if arg not in seen)
                continue
            if current not in seen:
                seen.add(current)
                nodes.append(current)
    slot = {s: i for i, s in enumerate(inputs)}
    slot.update({n: len(inputs) + i for i, n in enumerate(numbers)})
    instructions = []
    for node in nodes:
        slot[node] = len(slot)
        if node.is_Add:
            instructions.append(("add", tuple(slot[a] for a in node.args), None))
        elif node.is_Mul:
            instructions.append(("mul", tuple(slot[a] for a in node.args), None))
        elif node.is_Pow:
            exponent = int(node.exp) if node.exp.is_Integer else float(node.exp)
            instructions.append(("pow", (slot[node.base],), exponent))
        else:
            instructions.append((node.func, tuple(slot[a] for a in node.args), None))
    return Program(
        inputs=tuple(inputs),
        constants=tuple(bool(n) if isinstance(n, BooleanAtom) else float(n) for n in numbers),
        instructions=tuple(instructions),
        outputs=tuple(slot[e] for e in expressions),
    )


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
    return compile_expressions(expressions).run(values)


def _check_supported(node: sympy.Basic) -> None:
    if node.is_Symbol:
        return
    if node.is_Add or node.is_Mul:
        return
    if node.is_Pow:
        if not node.exp.is_Number or not node.exp.is_real:
            raise ExpressionError(f"cannot evaluate {node}: only numeric real exponents are supported")
        return
    if node.func in _NUMPY:
        return
    known = ", ".join(sorted(f.__name__ for f in _NUMPY))
    raise ExpressionError(
        f"cannot evaluate the sympy node {type(node).__name__} in {str(node)[:80]!r}: "
        f"only Add, Mul, Pow, symbols, real numbers and the registry's nodes ({known}) are supported"
    )
