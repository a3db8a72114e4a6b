"""The primitive set: functions, sensors and named constants a control law may use.

The paper's function set is {+, −, ·, sin, cos, exp} where "−" is unary negation (its
tables give ``-xdot0`` length 2), so the presets use ``add, mul, neg, sin, cos, exp``;
binary ``sub``, ``tanh`` and the protected division ``pdiv`` are available to users
who want them.

:data:`FUNCTIONS` is the one registry of function primitives. Each :class:`Function`
entry declares its name, arity, infix spelling, scalar (:mod:`math`), numpy, sympy and
LaTeX forms and its kernel opcode and expression; every interpreter of the law language
is derived from it: :func:`crystalbox.expression.law_function` (scalar),
:func:`~crystalbox.expression.law_series` (numpy), the printers and
:func:`~crystalbox.expression.parse_infix`, :func:`~crystalbox.expression.to_sympy`,
``analysis.numeric`` (numpy evaluation of sympy trees) and the compiled kernel's
opcode dispatch (``workers.kernel``). Adding a primitive is adding one entry (and
regenerating the kernel's dispatch with ``python workers/kernel.py --write``).

DEAP's own ``gp.compile`` calls ``eval``; crystalbox never uses it. Laws are turned into
callables by :func:`crystalbox.expression.law_function`, which walks the token list.
"""

from __future__ import annotations

import keyword
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import sympy
from deap import gp
from sympy.core.logic import fuzzy_and
from sympy.functions.elementary.piecewise import ExprCondPair

from .errors import ConfigError
from .model import is_sensor_name

ATOM = 4
"""Printing precedence of an atom or a call ``f(…)``: never parenthesised."""

PDIV_THRESHOLD = 1e-6
"""``pdiv(a, b)`` is 1 where ``|b| < PDIV_THRESHOLD``, ``a / b`` elsewhere (Koza's protected division)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Function:
    """One function primitive, declared once; every interpreter is derived from it.

    Parameters
    ----------
    name
        The token on the wire and in configs (``"mul"``); never renamed, since problem
        hashes and logs carry it.
    arity
        Number of operands (1 or 2).
    opcode
        The integer the compiled kernel switches on; unique, and not one of the kernel's
        leaf opcodes (0 sensor, 1 constant, 9 mean-field reading).
    scalar
        The float form (:mod:`math`), used by the reference simulation. Where the result
        leaves the floats it returns ±inf or NaN as IEEE arithmetic does (as the numpy
        form and the kernel do), never raises: ``tanh(exp(800))`` is 1 in every
        interpreter.
    array
        The numpy form, elementwise on arrays; it returns ±inf/NaN instead of raising.
    symbolic
        The sympy form, built from sympy nodes (``sympy.sin``, a ``Piecewise``).
    symbolic_nodes
        numpy implementations of the sympy function nodes that ``symbolic`` produces and
        that are not Add/Mul/Pow (``{sympy.sin: np.sin}``), so that ``analysis.numeric``
        can evaluate any expression built from the registry.
    latex
        LaTeX template of the node with ``{0}``, ``{1}`` for the operands as printed.
    kernel
        The body of the kernel's case for this opcode: a numba-compilable expression of
        ``a`` (the first operand) and ``b`` (the second), using :mod:`math`. It must
        compute exactly what ``scalar`` computes (bit for bit where ``scalar`` returns).
    infix
        How infix printing joins the operands for an operator (``" + "``, ``"*"``, and
        ``"-"`` for unary minus); None for call notation ``name(a, b)``. Parsing reads
        the stripped symbol of the operator.
    precedence
        Binding strength of an operator in infix and LaTeX printing (higher binds
        tighter); calls are :data:`ATOM`.
    """

    name: str
    arity: int
    opcode: int
    scalar: Callable[..., float]
    array: Callable[..., np.ndarray]
    symbolic: Callable[..., sympy.Expr]
    latex: str
    kernel: str
    symbolic_nodes: Mapping[type, Callable[..., np.ndarray]] = field(default_factory=dict)
    infix: str | None = None
    precedence: int = ATOM

    @property
    def symbol(self) -> str:
        """The operator as typed (``"+"``), or the function name for call notation."""
        return self.infix.strip() if self.infix is not None else self.name


def _exp(a: float) -> float:
    try:
        return math.exp(a)
    except OverflowError:  # past e^709.78; IEEE (numpy, the kernel) gives inf
        return math.inf


def _sine(a: float) -> float:
    try:
        return math.sin(a)
    except ValueError:  # sin(±inf); IEEE gives NaN
        return math.nan


def _cosine(a: float) -> float:
    try:
        return math.cos(a)
    except ValueError:
        return math.nan


def _protected_division(a: float, b: float) -> float:
    # Compare |b| < threshold rather than |b| >= threshold so that a NaN divisor gives
    # NaN (a / NaN), not 1: a non-finite operand must stay visible to the simulator.
    return 1.0 if abs(b) < PDIV_THRESHOLD else a / b


def _protected_division_array(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(np.abs(b) < PDIV_THRESHOLD, 1.0, np.divide(a, b))


_PDIV_LATEX = r"\operatorname{{pdiv}}\left({0}, {1}\right)"


class pdiv(sympy.Function):  # noqa: N801 -- sympy's own functions are lower case (sin, tanh)
    """The protected division as a sympy function: 1 where ``|b| < PDIV_THRESHOLD``, else ``a / b``.

    A function of its own rather than a bare ``Piecewise``: sympy folds a Piecewise
    nested in another one's condition into ITE/And/Or trees (and rewrites tanh into
    sinh/cosh on the way), which changes both the shape of a law and its rounding.
    ``expression.rewrite(sympy.Piecewise)`` gives the Piecewise; a numeric divisor
    evaluates at once (``pdiv(x, 2) == x/2``), and derivatives are Piecewise.
    """

    nargs = 2

    @classmethod
    def eval(cls, a: sympy.Expr, b: sympy.Expr) -> sympy.Expr | None:
        if b.is_Number:
            if b is sympy.nan:
                return sympy.nan
            return sympy.Integer(1) if abs(b) < _THRESHOLD else a / b
        return None

    def _eval_rewrite_as_Piecewise(self, a: sympy.Expr, b: sympy.Expr, **hints: object) -> sympy.Expr:
        return sympy.Piecewise((sympy.Integer(1), sympy.Abs(b) < _THRESHOLD), (a / b, True))

    def _eval_evalf(self, prec: int) -> sympy.Expr:
        return self.rewrite(sympy.Piecewise)._eval_evalf(prec)

    def fdiff(self, argindex: int = 1) -> sympy.Expr:
        a, b = self.args
        slope = 1 / b if argindex == 1 else -a / b**2
        return sympy.Piecewise((sympy.Integer(0), sympy.Abs(b) < _THRESHOLD), (slope, True))

    def _eval_is_extended_real(self) -> bool | None:
        return fuzzy_and(arg.is_extended_real for arg in self.args)

    def _latex(self, printer: object) -> str:
        return _PDIV_LATEX.format(*(printer._print(arg) for arg in self.args))


_THRESHOLD = sympy.Float(PDIV_THRESHOLD)  # the same double, as a sympy number


def _select(*pairs: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """numpy form of a sympy ``Piecewise`` whose ``ExprCondPair``s are evaluated to pairs."""
    value, _ = pairs[-1]
    for candidate, condition in reversed(pairs[:-1]):
        value = np.where(condition, candidate, value)
    return np.asarray(value, dtype=float)


def _logical(reduce: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    return lambda *conditions: reduce(np.broadcast_arrays(*conditions), axis=0)


# The nodes of pdiv's derivatives and of its rewrite as a Piecewise, including what sympy
# makes of Piecewise conditions when it simplifies them (ITE, And, Or, Not, relations).
_PIECEWISE_NODES: Mapping[type, Callable[..., np.ndarray]] = MappingProxyType({
    sympy.Piecewise: _select,
    ExprCondPair: lambda value, condition: (value, condition),
    sympy.Abs: np.abs,
    sympy.StrictLessThan: np.less,
    sympy.LessThan: np.less_equal,
    sympy.StrictGreaterThan: np.greater,
    sympy.GreaterThan: np.greater_equal,
    sympy.Eq: np.equal,
    sympy.Ne: np.not_equal,
    sympy.ITE: lambda condition, then, otherwise: np.where(condition, then, otherwise),
    sympy.And: _logical(np.logical_and.reduce),
    sympy.Or: _logical(np.logical_or.reduce),
    sympy.Not: np.logical_not,
})


FUNCTIONS: Mapping[str, Function] = MappingProxyType({
    f.name: f
    for f in (
        Function(name="add", arity=2, opcode=2, scalar=lambda a, b: a + b, array=np.add,
                 symbolic=lambda a, b: a + b, latex="{0} + {1}", kernel="a + b", infix=" + ", precedence=1),
        Function(name="sub", arity=2, opcode=3, scalar=lambda a, b: a - b, array=np.subtract,
                 symbolic=lambda a, b: a - b, latex="{0} - {1}", kernel="a - b", infix=" - ", precedence=1),
        Function(name="mul", arity=2, opcode=4, scalar=lambda a, b: a * b, array=np.multiply,
                 symbolic=lambda a, b: a * b, latex=r"{0} \cdot {1}", kernel="a * b", infix="*", precedence=2),
        Function(name="neg", arity=1, opcode=5, scalar=lambda a: -a, array=np.negative,
                 symbolic=lambda a: -a, latex="-{0}", kernel="-a", infix="-", precedence=3),
        Function(name="sin", arity=1, opcode=6, scalar=_sine, array=np.sin, symbolic=sympy.sin,
                 symbolic_nodes={sympy.sin: np.sin}, latex=r"\sin\left({0}\right)", kernel="math.sin(a)"),
        Function(name="cos", arity=1, opcode=7, scalar=_cosine, array=np.cos, symbolic=sympy.cos,
                 symbolic_nodes={sympy.cos: np.cos}, latex=r"\cos\left({0}\right)", kernel="math.cos(a)"),
        Function(name="exp", arity=1, opcode=8, scalar=_exp, array=np.exp, symbolic=sympy.exp,
                 symbolic_nodes={sympy.exp: np.exp}, latex=r"e^{{{0}}}", kernel="math.exp(a)"),
        # Optional primitives, off in the paper presets.
        Function(name="tanh", arity=1, opcode=10, scalar=math.tanh, array=np.tanh, symbolic=sympy.tanh,
                 symbolic_nodes={sympy.tanh: np.tanh}, latex=r"\tanh\left({0}\right)", kernel="math.tanh(a)"),
        Function(name="pdiv", arity=2, opcode=11, scalar=_protected_division, array=_protected_division_array,
                 symbolic=pdiv, symbolic_nodes={pdiv: _protected_division_array, **_PIECEWISE_NODES},
                 latex=_PDIV_LATEX,
                 kernel=f"1.0 if abs(b) < {PDIV_THRESHOLD!r} else a / b"),
    )
})
"""The registry of function primitives, by name (read-only)."""

KERNEL_LEAF_OPCODES = frozenset({0, 1, 9})
"""Opcodes the kernel uses for leaves (sensor, constant, mean-field reading); no function may take one."""


def _check_registry(functions: Mapping[str, Function]) -> None:
    # A clash here is a bug in this file, found at import rather than as a wrong law.
    opcodes = [f.opcode for f in functions.values()]
    if len(set(opcodes)) != len(opcodes) or KERNEL_LEAF_OPCODES & set(opcodes):
        raise RuntimeError(f"kernel opcodes must be unique and not {sorted(KERNEL_LEAF_OPCODES)}: {opcodes}")
    operators = [(f.symbol, f.arity) for f in functions.values() if f.infix is not None]
    if len(set(operators)) != len(operators):
        raise RuntimeError(f"two primitives share an infix operator: {operators}")
    for f in functions.values():
        if f.arity not in (1, 2) or (f.infix is not None and f.precedence >= ATOM):
            raise RuntimeError(f"primitive {f.name!r}: arity must be 1 or 2 and operators bind below ATOM")


_check_registry(FUNCTIONS)

PAPER_FUNCTION_SET: tuple[str, ...] = ("add", "mul", "neg", "sin", "cos", "exp")

MAX_NAME_LENGTH = 64
"""Longest sensor or constant name: names are printed in every law, report and log line."""


def _name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a sensor or constant name, or None.

    A name is printed as is wherever its law is (terminals, reports, logs): an ASCII
    identifier of bounded length cannot carry a control character, an escape sequence,
    a line break or a look-alike letter. (``str.isidentifier`` rather than a regular
    expression: ``$`` would let a trailing newline through.)
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    if not (name.isascii() and name.isidentifier()):
        return "must be an ASCII identifier (letters, digits, underscores)"
    if len(name) > MAX_NAME_LENGTH:
        return f"is longer than {MAX_NAME_LENGTH} characters"
    return None


@dataclass(frozen=True, slots=True, kw_only=True)
class Primitives:
    """What a control law may be built from.

    Parameters
    ----------
    functions
        Names from :data:`FUNCTIONS`.
    sensors
        State components the law reads, e.g. ``("xdot0", "xdot1")``.
    constants
        Names of optimisable constants, e.g. ``("k",)``.

    Sensor and constant names are ASCII identifiers of at most :data:`MAX_NAME_LENGTH`
    characters, so that no law built from them can print a control character.

    Raises
    ------
    ConfigError
        On an unknown function, a malformed (not an ASCII identifier, too long) or
        duplicate name.
    """

    functions: tuple[str, ...] = PAPER_FUNCTION_SET
    sensors: tuple[str, ...] = ("xdot0", "xdot1")
    constants: tuple[str, ...] = ("k",)

    def __post_init__(self) -> None:
        for name in self.functions:
            if name not in FUNCTIONS:
                raise ConfigError(f"unknown function {name!r}; known functions: {', '.join(FUNCTIONS)}")
        for name in self.sensors:
            problem = _name_problem(name)
            if problem is not None:
                raise ConfigError(f"sensor {str(name)[:40]!r} {problem}")
            if not is_sensor_name(name):
                raise ConfigError(f"sensor {name!r} must name a state component (x<i>, xdot<i>) or a mean field "
                                  "(X, Xdot, X_c<k>, Xdot_c<k>)")
        for name in self.constants:
            problem = _name_problem(name)
            if problem is not None:
                raise ConfigError(f"constant name {str(name)[:40]!r} {problem}")
            if keyword.iskeyword(name):
                raise ConfigError(f"constant name {name!r} must be a Python identifier, not a keyword")
            if is_sensor_name(name) or name in FUNCTIONS:
                raise ConfigError(f"constant name {name!r} clashes with a sensor or function name")
        names = self.functions + self.sensors + self.constants
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ConfigError(f"primitive names must be unique, repeated: {', '.join(duplicates)}")

    def arity(self, name: str) -> int | None:
        """Arity of a named primitive (0 for sensors and constants), None if unknown."""
        if name in self.functions:
            return FUNCTIONS[name].arity
        if name in self.sensors or name in self.constants:
            return 0
        return None

    def describe(self) -> str:
        """A one-line listing of the names, for error messages."""
        return (
            f"functions: {', '.join(self.functions)}; sensors: {', '.join(self.sensors)}; "
            f"constants: {', '.join(self.constants) or '(none)'}"
        )


def deap_primitive_set(primitives: Primitives) -> gp.PrimitiveSet:
    """A DEAP ``PrimitiveSet`` with the sensors as arguments and each constant as a terminal.

    The primitives carry their float implementations only so that DEAP's bookkeeping is
    complete; crystalbox evaluates trees through their token lists, never ``gp.compile``.
    """
    pset = gp.PrimitiveSet("u", len(primitives.sensors))
    pset.renameArguments(**{f"ARG{i}": name for i, name in enumerate(primitives.sensors)})
    for name in primitives.functions:
        function = FUNCTIONS[name]
        pset.addPrimitive(function.scalar, function.arity, name=name)
    for name in primitives.constants:
        pset.addTerminal(name, name=name)
    return pset
