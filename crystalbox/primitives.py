"""The primitive set: functions, sensors and named constants a control law may use.

The paper's function set is {+, −, ·, sin, cos, exp} where "−" is unary negation (its
tables give ``-xdot0`` length 2), so the presets use ``add, mul, neg, sin, cos, exp``;
binary ``sub`` is available to users who want it.

DEAP's own ``gp.compile`` calls ``eval``; crystalbox never uses it. Laws are turned into
callables by :func:`crystalbox.expression.law_function`, which walks the token list.
"""

from __future__ import annotations

import keyword
import math
import re
from collections.abc import Callable
from dataclasses import dataclass

import sympy
from deap import gp

from .errors import ConfigError
from .model import is_sensor_name


@dataclass(frozen=True, slots=True)
class Function:
    """One function primitive: its arity, its float implementation and its sympy form."""

    name: str
    arity: int
    symbol: str  # how infix printing spells it: an operator or a function name
    evaluate: Callable[..., float]
    to_sympy: Callable[..., sympy.Expr]


FUNCTIONS: dict[str, Function] = {
    f.name: f
    for f in (
        Function("add", 2, "+", lambda a, b: a + b, lambda a, b: a + b),
        Function("sub", 2, "-", lambda a, b: a - b, lambda a, b: a - b),
        Function("mul", 2, "*", lambda a, b: a * b, lambda a, b: a * b),
        Function("neg", 1, "-", lambda a: -a, lambda a: -a),
        # math.sin/cos/exp raise (ValueError on ±inf, OverflowError past e^709) where numpy
        # would warn and return inf/nan; the simulator turns either into a penalty.
        Function("sin", 1, "sin", math.sin, sympy.sin),
        Function("cos", 1, "cos", math.cos, sympy.cos),
        Function("exp", 1, "exp", math.exp, sympy.exp),
    )
}

PAPER_FUNCTION_SET: tuple[str, ...] = ("add", "mul", "neg", "sin", "cos", "exp")

_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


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

    Raises
    ------
    ConfigError
        On an unknown function, a malformed or duplicate name.
    """

    functions: tuple[str, ...] = PAPER_FUNCTION_SET
    sensors: tuple[str, ...] = ("xdot0", "xdot1")
    constants: tuple[str, ...] = ("k",)

    def __post_init__(self) -> None:
        for name in self.functions:
            if name not in FUNCTIONS:
                raise ConfigError(f"unknown function {name!r}; known functions: {', '.join(FUNCTIONS)}")
        for name in self.sensors:
            if not is_sensor_name(name):
                raise ConfigError(f"sensor {name!r} must name a state component (x<i>, xdot<i>) or a mean field "
                                  "(X, Xdot, X_c<k>, Xdot_c<k>)")
        for name in self.constants:
            if not _IDENTIFIER.match(name) or keyword.iskeyword(name):
                raise ConfigError(f"constant name {name!r} must be a Python identifier")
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
        pset.addPrimitive(function.evaluate, function.arity, name=name)
    for name in primitives.constants:
        pset.addTerminal(name, name=name)
    return pset
