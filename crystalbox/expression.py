"""Control laws: the token form, its msgpack wire codec, infix parsing and printing.

A control law is a tree in prefix order: a tuple of tokens, each a primitive name
(``"mul"``), a sensor name (``"xdot0"``), a constant name (``"k"``) or a float literal,
plus the values of the named constants it uses. Its *length* is the number of tokens,
the node count of the tree as written (no folding): ``-xdot0*exp(exp(k)+cos(k))`` is 9.

Wire form (msgpack)::

    {"tokens": ["mul", "neg", "xdot0", "exp", "add", "exp", "k", "cos", "k"],
     "constants": {"k": 1.0}}

Decoding checks every token against a :class:`~crystalbox.primitives.Primitives`, the
arities, and :class:`TreeLimits`, and raises :class:`~crystalbox.errors.ExpressionError`
(a ``ValueError``) naming the problem. Nothing read from the network or a file is ever
passed to ``eval`` or ``pickle``: formulas typed by users are read with :mod:`ast`.

Every evaluator and printer here (scalar, numpy, sympy, infix, LaTeX, the infix parser)
is derived from the registry :data:`crystalbox.primitives.FUNCTIONS`; none names a
primitive itself.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import msgpack
import numpy as np
import sympy
from deap import gp

from .errors import ExpressionError
from .primitives import ATOM, FUNCTIONS, Primitives

Token = str | float

DEFAULT_MAX_NODES = 1000
DEFAULT_MAX_HEIGHT = 64
DEFAULT_MAX_BYTES = 64 * 1024
MAX_FORMULA_CHARS = 10_000


@dataclass(frozen=True, slots=True, kw_only=True)
class TreeLimits:
    """Bounds on what a decoder accepts.

    ``max_height`` counts edges from the root (DEAP's convention: a lone terminal has
    height 0). The defaults are far above what the paper's GP produces (static height
    limit 20) and small enough that a hostile payload costs microseconds.
    """

    max_nodes: int = DEFAULT_MAX_NODES
    max_height: int = DEFAULT_MAX_HEIGHT
    max_bytes: int = DEFAULT_MAX_BYTES


@dataclass(frozen=True, slots=True)
class ControlLaw:
    """A control law u(s) in prefix form with the values of its constants.

    Build one with :func:`make_law`, :func:`parse_infix`, :func:`law_from_wire` or
    :func:`law_from_deap`; they validate. ``constants`` holds exactly the constants the
    tokens use, sorted by name, so equal laws compare and hash equal.
    """

    tokens: tuple[Token, ...]
    constants: tuple[tuple[str, float], ...] = ()

    @property
    def length(self) -> int:
        """Node count of the tree as written."""
        return len(self.tokens)

    @property
    def constant_values(self) -> dict[str, float]:
        """The constants as a fresh ``{name: value}`` dict."""
        return dict(self.constants)

    def with_constants(self, values: Mapping[str, float]) -> ControlLaw:
        """The same tree with other constant values (names it does not use are ignored)."""
        merged = dict(self.constants)
        merged.update({name: float(value) for name, value in values.items() if name in merged})
        return ControlLaw(self.tokens, tuple(sorted(merged.items())))

    def __str__(self) -> str:
        return to_infix(self)


def _fail(message: str) -> ExpressionError:
    return ExpressionError(message)


def _check_number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(f"{where} must be a number, got {type(value).__name__} {value!r:.40}")
    number = float(value)
    if not math.isfinite(number):
        raise _fail(f"{where} must be finite, got {number!r}")
    return number


def validate_tokens(
    tokens: Sequence[object],
    primitives: Primitives,
    limits: TreeLimits = TreeLimits(),
    *,
    allow_literals: bool = True,
) -> tuple[Token, ...]:
    """Check a prefix token list and return it as a tuple of ``str | float``.

    Raises
    ------
    ExpressionError
        On a wrong type, an unknown name, a non-finite literal, a tree that is
        truncated or has trailing tokens, or one beyond ``limits``.
    """
    if isinstance(tokens, (str, bytes)) or not isinstance(tokens, Sequence):
        raise _fail(f"tokens must be a list, got {type(tokens).__name__}")
    if not tokens:
        raise _fail("empty token list: a law needs at least one node")
    if len(tokens) > limits.max_nodes:
        raise _fail(f"tree has {len(tokens)} nodes, more than the limit of {limits.max_nodes}")
    checked: list[Token] = []
    open_slots: list[int] = []  # children still missing, one entry per open ancestor
    for position, token in enumerate(tokens):
        if position > 0 and not open_slots:
            raise _fail(f"trailing tokens from position {position}: the tree was complete before {token!r:.40}")
        if isinstance(token, str):
            arity = primitives.arity(token)
            if arity is None:
                raise _fail(f"unknown token {token!r:.40} at position {position} ({primitives.describe()})")
            checked.append(token)
        elif allow_literals:
            checked.append(_check_number(token, f"token at position {position}"))
            arity = 0
        else:
            raise _fail(f"token at position {position} must be a primitive name, got {token!r:.40}")
        if len(open_slots) > limits.max_height:
            raise _fail(f"tree is higher than the limit of {limits.max_height}")
        if open_slots:
            open_slots[-1] -= 1
        if arity:
            open_slots.append(arity)
        while open_slots and open_slots[-1] == 0:
            open_slots.pop()
    if open_slots:
        raise _fail(f"truncated tree: {sum(open_slots)} operand(s) missing after the last token")
    return tuple(checked)


def make_law(
    tokens: Sequence[object],
    constants: Mapping[str, object] | None = None,
    *,
    primitives: Primitives,
    limits: TreeLimits = TreeLimits(),
    default_constant: float | None = None,
) -> ControlLaw:
    """Validate tokens and constant values and build a :class:`ControlLaw`.

    Parameters
    ----------
    default_constant
        Value for a used constant missing from ``constants``; if None, such a constant
        is an error.

    Raises
    ------
    ExpressionError
        As :func:`validate_tokens`, or on an undeclared, missing or non-finite constant.
    """
    checked = validate_tokens(tokens, primitives, limits)
    given = dict(constants or {})
    for name in given:
        if not isinstance(name, str) or name not in primitives.constants:
            raise _fail(f"constant {name!r:.40} is not declared (constants: {', '.join(primitives.constants) or 'none'})")
    used = sorted({t for t in checked if isinstance(t, str) and t in primitives.constants})
    values: list[tuple[str, float]] = []
    for name in used:
        if name in given:
            values.append((name, _check_number(given[name], f"constant {name!r}")))
        elif default_constant is not None:
            values.append((name, float(default_constant)))
        else:
            raise _fail(f"constant {name!r} is used but has no value")
    return ControlLaw(checked, tuple(values))


# ---------------------------------------------------------------------------- wire codec


def law_to_wire(law: ControlLaw) -> dict:
    """The law as plain msgpack-able data (see the module docstring)."""
    return {"tokens": list(law.tokens), "constants": dict(law.constants)}


def law_from_wire(obj: object, primitives: Primitives, limits: TreeLimits = TreeLimits()) -> ControlLaw:
    """Rebuild a law from :func:`law_to_wire` data, validating everything.

    Raises
    ------
    ExpressionError
        On any deviation from the wire form.
    """
    if not isinstance(obj, dict):
        raise _fail(f"a wire law must be a map, got {type(obj).__name__}")
    extra = set(obj) - {"tokens", "constants"}
    if extra:
        raise _fail(f"unknown keys in wire law: {', '.join(sorted(map(repr, extra)))[:200]}")
    if "tokens" not in obj:
        raise _fail("wire law has no 'tokens'")
    constants = obj.get("constants", {})
    if not isinstance(constants, dict):
        raise _fail(f"'constants' must be a map, got {type(constants).__name__}")
    return make_law(obj["tokens"], constants, primitives=primitives, limits=limits)


def encode_law(law: ControlLaw) -> bytes:
    """msgpack bytes of :func:`law_to_wire`."""
    return msgpack.packb(law_to_wire(law), use_bin_type=True)


def decode_law(data: bytes, primitives: Primitives, limits: TreeLimits = TreeLimits()) -> ControlLaw:
    """Decode msgpack bytes from :func:`encode_law`.

    The payload size, array and map lengths are bounded before anything is built.

    Raises
    ------
    ExpressionError
        On an oversized or malformed payload or an invalid law.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _fail(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > limits.max_bytes:
        raise _fail(f"payload of {len(data)} bytes exceeds the limit of {limits.max_bytes}")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            max_array_len=limits.max_nodes + 1,  # one more, so that our own check reports it
            max_map_len=max(64, len(primitives.constants) + 2),
            max_str_len=1024,
            max_bin_len=0,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as error:
        raise _fail(f"payload is not valid msgpack: {error}") from error
    return law_from_wire(obj, primitives, limits)


# ------------------------------------------------------------------------------- DEAP


def law_from_deap(
    tree: gp.PrimitiveTree,
    primitives: Primitives,
    constants: Mapping[str, float] | None = None,
    *,
    limits: TreeLimits = TreeLimits(),
    default_constant: float = 1.0,
) -> ControlLaw:
    """Token form of a DEAP tree built on :func:`~crystalbox.primitives.deap_primitive_set`.

    Constants missing from ``constants`` take ``default_constant`` (the paper's initial
    guess k = 1).
    """
    tokens: list[Token] = []
    for node in tree:
        if isinstance(node, gp.Primitive):
            tokens.append(node.name)
        elif isinstance(node.value, str):  # an argument (sensor) or a named constant
            tokens.append(node.value)
        else:
            tokens.append(node.value)  # a literal; make_law checks it is a finite number
    return make_law(tokens, constants, primitives=primitives, limits=limits, default_constant=default_constant)


def law_to_deap(law: ControlLaw, pset: gp.PrimitiveSet) -> gp.PrimitiveTree:
    """A DEAP ``PrimitiveTree`` for the law; float literals become plain terminals."""
    nodes = []
    for token in law.tokens:
        if isinstance(token, str):
            nodes.append(pset.mapping[token])
        else:
            nodes.append(gp.Terminal(token, False, object))
    return gp.PrimitiveTree(nodes)


# ----------------------------------------------------------------- structure and printing


def _subtrees(tokens: Sequence[Token]) -> list[tuple]:
    """Nested ``(token, child, …)`` tuples, built without recursion."""
    stack: list[tuple] = []
    for token in reversed(tokens):
        arity = FUNCTIONS[token].arity if isinstance(token, str) and token in FUNCTIONS else 0
        children = [stack.pop() for _ in range(arity)]
        stack.append((token, *children))
    if len(stack) != 1:
        raise _fail("token list is not a single tree")
    return stack[0]


_NEGATIVE_LITERAL = 3  # a literal written with a minus binds like unary minus


def _precedence(node: tuple) -> int:
    token = node[0]
    if isinstance(token, float):
        return _NEGATIVE_LITERAL if token < 0 or (token == 0 and math.copysign(1, token) < 0) else ATOM
    return FUNCTIONS[token].precedence if token in FUNCTIONS else ATOM


def _printed(node: tuple, leaf: Callable[[Token], str], operator: Callable[..., str],
             call: Callable[..., str], parenthesised: Callable[[str], str]) -> str:
    """A tree printed by the registry's rules; infix and LaTeX differ only in the callables.

    ``operator(function, operands)`` joins operands already parenthesised by precedence,
    ``call(function, operands)`` prints call notation, ``leaf`` prints a terminal.
    """
    token = node[0]
    if len(node) == 1:
        return leaf(token)
    function = FUNCTIONS[token]
    texts = [_printed(child, leaf, operator, call, parenthesised) for child in node[1:]]
    if function.infix is None:
        return call(function, texts)
    level = function.precedence
    if function.arity == 1:
        child = node[1]
        # "-2.5" would read back as a literal and "--x" is hard to read: parenthesise both.
        wrap = _precedence(child) <= level or isinstance(child[0], float)
        return operator(function, [parenthesised(texts[0]) if wrap else texts[0]])
    # The right operand of an operator of equal precedence is parenthesised so that
    # printing and parsing give back the same tree (a + (b + c) stays that shape).
    minimums = (level, level + 1)
    return operator(function, [parenthesised(text) if _precedence(child) < minimum else text
                               for child, text, minimum in zip(node[1:], texts, minimums, strict=True)])


def _infix_operator(function, operands: list[str]) -> str:
    return function.infix + operands[0] if function.arity == 1 else function.infix.join(operands)


def to_infix(law: ControlLaw) -> str:
    """The law as a formula that :func:`parse_infix` reads back into the same tree.

    Operators print with their registry spelling (``+``, ``-``, ``*``, unary ``-``),
    every other primitive in call notation ``name(a, b)``.
    """
    return _printed(
        _subtrees(law.tokens),
        leaf=lambda token: repr(token) if isinstance(token, float) else token,
        operator=_infix_operator,
        call=lambda function, operands: f"{function.name}({', '.join(operands)})",
        parenthesised=lambda text: f"({text})",
    )


def law_latex(law: ControlLaw) -> str:
    """LaTeX of the law as written (no simplification), from the registry's templates.

    Sensors are typeset as in the paper (:func:`latex_name`); the tree's shape is kept,
    with parentheses where precedence needs them, so ``-xdot0*exp(exp(k) + cos(k))``
    becomes ``-\\dot{x}_{0} e^{e^{k} + \\cos\\left(k\\right)}``.
    """
    def leaf(token: Token) -> str:
        return repr(token) if isinstance(token, float) else latex_name(token)

    return _printed(
        _subtrees(law.tokens),
        leaf=leaf,
        operator=lambda function, operands: function.latex.format(*operands),
        call=lambda function, operands: function.latex.format(*operands),
        parenthesised=lambda text: rf"\left({text}\right)",
    )


# How Python spells each operator; which of them are primitives is the registry's business.
_OPERATOR_SYMBOLS = {
    ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//", ast.Mod: "%", ast.Pow: "**",
    ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>", ast.BitOr: "|", ast.BitXor: "^", ast.BitAnd: "&",
    ast.USub: "-", ast.UAdd: "+", ast.Not: "not", ast.Invert: "~",
}
_OPERATORS = {(f.symbol, f.arity): f.name for f in FUNCTIONS.values() if f.infix is not None}


def _is_number(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool)


def parse_infix(
    formula: str,
    primitives: Primitives,
    constants: Mapping[str, float] | None = None,
    *,
    limits: TreeLimits = TreeLimits(),
    default_constant: float = 1.0,
) -> ControlLaw:
    """Read a formula typed by a user (``"-xdot0*exp(exp(k)+cos(k))"``) into a law.

    ``+ - *`` map to ``add sub mul``, unary ``-`` to ``neg`` (the registry's operators),
    ``f(a, …)`` to the function ``f`` of the primitive set (``tanh(xdot0)``,
    ``pdiv(xdot0, xdot1)``). A minus written directly before a number is part of the
    number: ``-26*xdot0`` is ``mul(-26.0, xdot0)`` (length 3) while ``-(26)*xdot0`` is
    ``mul(neg(26.0), xdot0)``. The
    tree keeps the shape the formula has as written, so its length is
    the formula's node count. Python's :mod:`ast` reads the text; nothing is evaluated.

    Raises
    ------
    ExpressionError
        On a syntax error or anything outside the primitive set.
    """
    if not isinstance(formula, str):
        raise _fail(f"formula must be a string, got {type(formula).__name__}")
    if len(formula) > MAX_FORMULA_CHARS:
        raise _fail(f"formula has {len(formula)} characters, more than {MAX_FORMULA_CHARS}")
    try:
        tree = ast.parse(formula.strip(), mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError) as error:
        raise _fail(f"cannot parse {formula!r:.80}: {getattr(error, 'msg', error)}") from None

    tokens: list[Token] = []

    def need(name: str, shown: str) -> None:
        if name not in primitives.functions:
            raise _fail(f"{shown} ({name}) is not in the function set: {', '.join(primitives.functions)}")

    def visit(node: ast.AST, height: int) -> None:
        if height > limits.max_height:
            raise _fail(f"formula is nested deeper than the limit of {limits.max_height}")
        if isinstance(node, (ast.BinOp, ast.UnaryOp)):
            unary = isinstance(node, ast.UnaryOp)
            symbol = _OPERATOR_SYMBOLS.get(type(node.op), type(node.op).__name__)
            shown = f"unary {symbol!r}" if unary else f"operator {symbol!r}"
            name = _OPERATORS.get((symbol, 1 if unary else 2))
            if name is None:
                raise _fail(f"{shown} is not in the function set: {', '.join(primitives.functions)}")
            if unary and symbol == "-" and _is_number(node.operand) and (
                (node.operand.lineno, node.operand.col_offset) == (node.lineno, node.col_offset + 1)
            ):
                tokens.append(-_check_number(node.operand.value, "number"))  # "-26": a literal, not neg(26)
                return
            need(name, shown)
            tokens.append(name)
            for operand in (node.operand,) if unary else (node.left, node.right):
                visit(operand, height + 1)
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.keywords:
                raise _fail(f"only plain calls like sin(x) are allowed, got {ast.unparse(node)[:60]!r}")
            name = node.func.id
            if name not in FUNCTIONS:
                raise _fail(f"unknown function {name!r} (function set: {', '.join(primitives.functions)})")
            need(name, f"function {name!r}")
            if len(node.args) != FUNCTIONS[name].arity:
                raise _fail(f"{name} takes {FUNCTIONS[name].arity} argument(s), got {len(node.args)}")
            tokens.append(name)
            for arg in node.args:
                visit(arg, height + 1)
        elif isinstance(node, ast.Name):
            if primitives.arity(node.id) != 0:
                raise _fail(f"unknown name {node.id!r} ({primitives.describe()})")
            tokens.append(node.id)
        elif _is_number(node):
            tokens.append(_check_number(node.value, "number"))
        else:
            raise _fail(f"{ast.unparse(node)[:60]!r} is not allowed in a control law ({primitives.describe()})")

    visit(tree.body, 0)
    return make_law(tokens, constants, primitives=primitives, limits=limits, default_constant=default_constant)


# ------------------------------------------------------------------------ sympy and eval


def symbol(name: str) -> sympy.Symbol:
    """The real sympy symbol for a sensor or constant name."""
    return sympy.Symbol(name, real=True)


def to_sympy(law: ControlLaw, *, substitute_constants: bool = False) -> sympy.Expr:
    """The law as a sympy expression; constants stay symbols unless substituted."""
    values = law.constant_values

    def leaf(token: Token) -> sympy.Expr:
        if isinstance(token, float):
            return sympy.Float(token)
        if substitute_constants and token in values:
            return sympy.Float(values[token])
        return symbol(token)

    stack: list[sympy.Expr] = []
    for token in reversed(law.tokens):
        if isinstance(token, str) and token in FUNCTIONS:
            function = FUNCTIONS[token]
            args = [stack.pop() for _ in range(function.arity)]
            stack.append(function.symbolic(*args))
        else:
            stack.append(leaf(token))
    return stack[0]


def simplified(law: ControlLaw, *, substitute_constants: bool = False) -> sympy.Expr:
    """:func:`to_sympy` passed through ``sympy.simplify``."""
    return sympy.simplify(to_sympy(law, substitute_constants=substitute_constants))


def latex_name(name: str) -> str:
    """LaTeX for a sensor name: ``xdot0`` → ``\\dot{x}_{0}``, ``x1`` → ``x_{1}``."""
    if name.startswith("xdot") and name[4:].isdigit():
        return rf"\dot{{x}}_{{{name[4:]}}}"
    if name.startswith("x") and name[1:].isdigit():
        return f"x_{{{name[1:]}}}"
    mean_field = {"X": r"\bar{x}", "Xdot": r"\dot{\bar{x}}"}
    base, _, cluster = name.partition("_c")
    if base in mean_field and (not cluster or cluster.isdigit()):
        return mean_field[base] + (f"_{{c{cluster}}}" if cluster else "")
    return name


def to_latex(expression: sympy.Expr) -> str:
    """LaTeX of a sympy expression with sensor names typeset as in the paper."""
    names = {s: latex_name(s.name) for s in expression.free_symbols}
    return sympy.latex(expression, symbol_names=names)


def law_function(law: ControlLaw, sensor_positions: Mapping[str, int]) -> Callable[[Sequence[float]], float]:
    """A Python callable ``u(values)`` reading sensor ``name`` from ``values[sensor_positions[name]]``.

    Built by walking the tokens once (no ``eval``) from the registry's scalar forms. Where
    the law leaves the floats it returns ±inf or NaN as IEEE arithmetic (and the kernel)
    does, without raising, so callers check the result.
    """
    values = law.constant_values
    stack: list[Callable] = []
    for token in reversed(law.tokens):
        if isinstance(token, float):
            stack.append(_constant_node(token))
        elif token in FUNCTIONS:
            function = FUNCTIONS[token]
            args = [stack.pop() for _ in range(function.arity)]
            stack.append(_function_node(function.scalar, args))
        elif token in values:
            stack.append(_constant_node(values[token]))
        else:
            stack.append(_sensor_node(sensor_positions[token]))
    return stack[0]


def law_series(law: ControlLaw, sensors: Mapping[str, np.ndarray], length: int) -> np.ndarray:
    """The law evaluated along sampled sensor series, vectorised (no ``eval``).

    Parameters
    ----------
    law
        A validated law.
    sensors
        ``name -> array of shape (length,)`` for every sensor the law reads.
    length
        Number of samples (a constant law gives a constant series of this length).

    Returns
    -------
    numpy.ndarray
        u at every sample; ±inf or NaN where the law leaves the floats (no warning).
    """
    values = law.constant_values
    stack: list[np.ndarray] = []
    with np.errstate(all="ignore"):
        for token in reversed(law.tokens):
            if isinstance(token, float):
                stack.append(np.full(length, token))
            elif token in FUNCTIONS:
                args = [stack.pop() for _ in range(FUNCTIONS[token].arity)]
                stack.append(FUNCTIONS[token].array(*args))
            elif token in values:
                stack.append(np.full(length, values[token]))
            else:
                stack.append(np.asarray(sensors[token], dtype=float))
    return np.broadcast_to(stack[0], (length,)).copy()


def _constant_node(value: float) -> Callable[[Sequence[float]], float]:
    return lambda s: value


def _sensor_node(index: int) -> Callable[[Sequence[float]], float]:
    return lambda s: s[index]


def _function_node(evaluate: Callable[..., float], args: list[Callable]) -> Callable[[Sequence[float]], float]:
    if len(args) == 1:
        (a,) = args
        return lambda s: evaluate(a(s))
    a, b = args
    return lambda s: evaluate(a(s), b(s))


def constant_names(laws: Iterable[ControlLaw]) -> tuple[str, ...]:
    """Sorted names of the constants used by any of the laws."""
    return tuple(sorted({name for law in laws for name, _ in law.constants}))
