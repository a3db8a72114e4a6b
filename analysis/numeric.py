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
thousands of right-hand-side calls of an integration. For the 10⁵ calls of a shooting
continuation with a scalar state, :meth:`Program.bind` fixes the parameters (and the
quadrature nodes of a numerically averaged system) once per parameter value and
:meth:`Program.run_floats` evaluates the remaining tape on Python floats.
"""

from __future__ import annotations

import math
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
    booleans, for ``Piecewise`` conditions; arrays after a :meth:`bind` to arrays) after
    them; ``instructions`` are ``(operation, argument slots, exponent)`` in topological
    order, each writing the next slot, where the operation is ``"add"``, ``"mul"``,
    ``"pow"``, ``"mean"`` (over the last axis, from :meth:`bind` with ``average``) or a
    sympy node class of the registry; ``outputs`` are the slots of the expressions. Walking the sympy tree once at
    compile time and only the tape afterwards makes an evaluation a few microseconds per
    node instead of the cost of hashing sympy objects.
    """

    inputs: tuple[sympy.Symbol, ...]
    constants: tuple[float | bool | np.ndarray, ...]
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
        slots.extend(np.bool_(c) if isinstance(c, bool) else np.asarray(c, dtype=float) for c in self.constants)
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
            elif operation == "mean":
                result = np.mean(slots[args[0]], axis=-1)
            else:
                result = _NUMPY[operation](*(slots[a] for a in args))
            slots.append(result)
        return [np.asarray(slots[i], dtype=float) for i in self.outputs]

    def run_floats(self, values: Mapping[sympy.Symbol, float]) -> list[float]:
        """:meth:`run` on Python floats, for scalar inputs.

        Integrations call a field some 10⁵ times with scalar states; numpy's per-operation
        overhead on 0-d values then dominates, and plain floats are about five times
        faster. Array constants (of a :meth:`bind` to arrays) stay numpy arrays; outputs
        are floats unless an output varies over such an array.

        Raises
        ------
        ExpressionError
            On a symbol without a value.
        ArithmeticError
            Where :meth:`run` would give inf or NaN through a float power: 0.0 under a
            negative power (ZeroDivisionError), an overflow (OverflowError) or a negative
            base under a fractional power. Callers that want those values fall back to
            :meth:`run`.
        """
        slots: list[object] = []
        for s in self.inputs:
            if s not in values:
                raise ExpressionError(f"no value for the symbol {s.name!r}")
            slots.append(float(values[s]))
        slots.extend(self.constants)
        for operation, args, exponent in self.instructions:
            if operation == "mul":  # the commonest; binary ones without a loop
                if len(args) == 2:
                    result = slots[args[0]] * slots[args[1]]
                else:
                    result = slots[args[0]]
                    for a in args[1:]:
                        result = result * slots[a]
            elif operation == "add":
                result = slots[args[0]]
                for a in args[1:]:
                    result = result + slots[a]  # not +=: it would write into an array constant
            elif operation == "pow":
                base = slots[args[0]]
                if isinstance(exponent, float) and isinstance(base, float):
                    if base < 0 or (base == 0 and exponent < 0):
                        raise ArithmeticError(f"{base} ** {exponent} is not a real number")
                    result = math.pow(base, exponent)  # float ** float would be complex for base < 0
                else:
                    result = base ** exponent
            elif operation == "mean":
                values_at_nodes = slots[args[0]]
                result = float(np.add.reduce(values_at_nodes, axis=-1)) / values_at_nodes.shape[-1]  # np.mean: 3x slower
            else:
                result = _NUMPY[operation](*(slots[a] for a in args))
                if np.ndim(result) == 0 and isinstance(result, (np.floating, np.ndarray)) and result.dtype.kind == "f":
                    result = float(result)
            slots.append(result)
        return [slots[i] if isinstance(slots[i], np.ndarray) else float(slots[i]) for i in self.outputs]

    def bind(self, values: Mapping[sympy.Symbol, float | np.ndarray], *, average: bool = False) -> Program:
        """The program with the inputs in ``values`` fixed: a tape over the other inputs.

        Every operation on fixed values alone is done here (with :meth:`run`'s numpy
        semantics); the fixed arguments of a sum or product are combined into one
        constant, and the node-independent (scalar) arguments come first, so that the
        remaining tape spends as few operations as possible on arrays. A continuation
        binds the parameters once per parameter value and runs the rest 10³ times.

        Parameters
        ----------
        values
            A float or an array (all arrays of one shape: the nodes) per input to fix;
            symbols that are not inputs are ignored.
        average
            Make every output the mean of the original over the last axis of the arrays
            (the quadrature of a numerically averaged system: on uniform nodes of a
            periodic fast phase the trapezoid rule is the plain mean). The mean is taken
            through sums and through products with node-independent factors, so that
            the parts polynomial in the free inputs reduce to scalar arithmetic on
            precomputed means; only the rest is evaluated on the nodes.

        Returns
        -------
        Program
            Over the inputs not in ``values`` (in slot order); equal to :meth:`run` of
            the original on the union of the values up to rounding (sums and products
            are regrouped).
        """
        nodes: list[tuple] = []  # ("input", symbol) | ("const", value) | (operation, argument ids, exponent)
        varying: list[bool] = []  # the node's value is an array over the nodes

        def add_node(node: tuple, varies: bool) -> int:
            nodes.append(node)
            varying.append(varies)
            return len(nodes) - 1

        def constant(value) -> int:
            value = _plain_constant(value)
            return add_node(("const", value), np.ndim(value) > 0)

        def is_constant(i: int) -> bool:
            return nodes[i][0] == "const"

        def operation(op, args: Sequence[int], exponent=None) -> int:
            """A new node of ``op`` on node ids, folded or regrouped where it can be."""
            if op in ("add", "mul"):
                fixed = [nodes[a][1] for a in args if is_constant(a)]
                free = [a for a in args if not is_constant(a)]
                if op == "add":
                    free = collect_terms(free)
                if fixed:
                    value = _fold(op, fixed, None) if len(fixed) > 1 else _plain_constant(fixed[0])
                    identity = 0.0 if op == "add" else 1.0
                    scalar = np.ndim(value) == 0
                    if not free or (scalar and op == "mul" and value == 0.0 and not any(varying[a] for a in free)):
                        return constant(value)  # 0·x = 0 for the finite x of a state (not NaN for x = inf)
                    if not (scalar and float(value) == identity):
                        free.append(constant(value))
                if not free:
                    return constant(0.0)  # every term cancelled
                # Scalars first: the products and sums of floats are cheap, each array operation is not.
                free.sort(key=lambda a: varying[a])
                if len(free) == 1:
                    return free[0]
                return add_node((op, tuple(free), None), any(varying[a] for a in free))
            if all(is_constant(a) for a in args) and _foldable(op):
                return constant(_fold(op, [nodes[a][1] for a in args], exponent))
            return add_node((op, tuple(args), exponent), any(varying[a] for a in args))

        def collect_terms(terms: list[int]) -> list[int]:
            """Like terms merged: ``c1·m + c2·m`` → ``(c1 + c2)·m`` for scalar coefficients."""
            groups: dict[tuple[int, ...], list[float]] = {}
            for a in terms:
                node = nodes[a]
                factors, coefficient = (a,), 1.0
                if node[0] == "mul":
                    scalars = [b for b in node[1] if is_constant(b) and not varying[b]]
                    if len(scalars) == 1:
                        factors = tuple(b for b in node[1] if b != scalars[0])
                        coefficient = nodes[scalars[0]][1]
                groups.setdefault(factors, []).append(coefficient)
            if len(groups) == len(terms):
                return terms
            merged = []
            for factors, coefficients in groups.items():
                total = math.fsum(coefficients)
                if total == 0.0 and not any(varying[b] for b in factors):
                    continue  # the terms cancel exactly
                merged.append(operation("mul", [*factors, constant(total)]) if len(coefficients) > 1 or coefficients[0] != 1.0
                              else (factors[0] if len(factors) == 1 else operation("mul", list(factors))))
            return merged

        ids: list[int] = []
        for s in self.inputs:
            if s in values:
                ids.append(constant(np.asarray(values[s], dtype=float)))
            else:
                ids.append(add_node(("input", s), False))
        ids.extend(constant(c) for c in self.constants)
        for op, args, exponent in self.instructions:
            ids.append(operation(op, [ids[a] for a in args], exponent))
        outputs = [ids[i] for i in self.outputs]

        if average:
            means: dict[int, int] = {}

            def mean_of(i: int) -> int:
                if i in means:
                    return means[i]
                node = nodes[i]
                if not varying[i]:
                    result = i
                elif node[0] == "const":
                    result = constant(_mean(node[1]))
                elif node[0] == "add" and any(_mean_splits(nodes, varying, a) for a in node[1]):
                    # Pushed: terms whose mean is cheaper apart; the others are summed on the nodes
                    # first (a sum of those alone takes the direct mean below).
                    pushed = [a for a in node[1] if _mean_splits(nodes, varying, a)]
                    kept = [a for a in node[1] if not _mean_splits(nodes, varying, a)]
                    terms = [mean_of(a) for a in pushed]
                    if kept:
                        terms.append(mean_of(operation("add", kept)))
                    result = operation("add", terms)
                elif node[0] == "mul" and not all(varying[a] for a in node[1]):
                    scalars = [a for a in node[1] if not varying[a]]
                    arrays = [a for a in node[1] if varying[a]]
                    result = operation("mul", [*scalars, mean_of(operation("mul", arrays))])
                else:
                    result = add_node(("mean", (i,), None), False)
                means[i] = result
                return result

            outputs = [mean_of(i) for i in outputs]
        return _renumbered(nodes, outputs)


def _numpy_forms() -> Mapping[type, Callable[..., object]]:
    forms: dict[type, Callable[..., object]] = {}
    for function in FUNCTIONS.values():
        forms.update(function.symbolic_nodes)
    return MappingProxyType(forms)


_NUMPY = _numpy_forms()
"""numpy form of every sympy node class the registry's sympy forms produce (besides Add, Mul, Pow)."""


def _plain_constant(value) -> float | bool | np.ndarray:
    """A constant slot's value: a Python float or bool for a scalar, else a read-only array."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if np.ndim(value) == 0:
        return float(value)
    array = np.array(value, dtype=float)
    array.flags.writeable = False
    return array


def _mean(values: np.ndarray) -> float | np.ndarray:
    """Mean over the last axis; a mean within the rounding error of the sum (``M·ε·mean|a|``,
    a trapezoid mean of an odd harmonic such as ``sin τ cos τ``) is exactly 0, so that the
    term it multiplies drops out of the tape."""
    mean = np.mean(values, axis=-1)
    noise = values.shape[-1] * np.finfo(float).eps * np.mean(np.abs(values), axis=-1)
    return np.where(np.abs(mean) <= noise, 0.0, mean)


def _foldable(operation) -> bool:
    """Operations evaluated at bind time on constants: the numeric ones (not the tuples and
    booleans of ``Piecewise``, which :meth:`Program.run` evaluates where they are used)."""
    return operation in ("add", "mul", "pow") or (isinstance(operation, type) and issubclass(operation, sympy.Expr))


def _fold(operation, arguments: Sequence, exponent) -> float | np.ndarray:
    """One instruction on constant arguments, by :meth:`Program.run` itself (one evaluator)."""
    count = len(arguments)
    program = Program(inputs=(), constants=tuple(_plain_constant(a) for a in arguments),
                      instructions=((operation, tuple(range(count)), exponent),), outputs=(count,))
    with np.errstate(all="ignore"):
        (value,) = program.run({})
    return _plain_constant(value)


def _mean_splits(nodes: Sequence[tuple], varying: Sequence[bool], i: int) -> bool:
    """Whether the mean of node ``i`` is taken through it (a constant, a sum, or a product
    with a node-independent factor) rather than on its values at the nodes."""
    node = nodes[i]
    if not varying[i] or node[0] in ("const", "add"):
        return True
    return node[0] == "mul" and not all(varying[a] for a in node[1])


def _renumbered(nodes: Sequence[tuple], outputs: Sequence[int]) -> Program:
    """The Program of the nodes the outputs need: inputs, then constants, then operations."""
    needed: set[int] = set()
    stack = list(outputs)
    while stack:
        i = stack.pop()
        if i in needed:
            continue
        needed.add(i)
        if nodes[i][0] not in ("input", "const"):
            stack.extend(nodes[i][1])
    inputs = [i for i, n in enumerate(nodes) if n[0] == "input"]
    constants = [i for i in sorted(needed) if nodes[i][0] == "const"]
    operations = [i for i in sorted(needed) if nodes[i][0] not in ("input", "const")]
    slot = {i: k for k, i in enumerate([*inputs, *constants, *operations])}
    return Program(
        inputs=tuple(nodes[i][1] for i in inputs),
        constants=tuple(nodes[i][1] for i in constants),
        instructions=tuple((nodes[i][0], tuple(slot[a] for a in nodes[i][1]), nodes[i][2]) for i in operations),
        outputs=tuple(slot[i] for i in outputs),
    )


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
