"""Symbolic preparation of a found control law: fold, simplify, classify, substitute.

A law arrives as a :class:`crystalbox.ControlLaw` (prefix tokens and constant values).
:func:`prepare_law` turns it into

* the sympy expression with its constants kept as symbols (for the averaged equations,
  which stay parametric in ``k``),
* the *folded* expression: constants substituted and every constant subexpression
  evaluated to one float, then ``sympy.simplify``-ed, so that
  ``-xdot0*exp(exp(k)+cos(k))`` at ``k = 1`` reads ``-26.02*xdot0``,
* whether it is a polynomial in the sensors (then the averaging integrals close),
* where it is linear, the gains ``u = u0 + Σ_s ℓ_s s`` and the effective linear
  coefficients of the controlled model (the paper's ``a0, a1, c0, c1``), and
* a one-line description ("linear velocity feedback on oscillator 0 with gain 26.02").

A law may read mean-field sensors (``X``, ``Xdot`` over all oscillators, ``X_c<m>``,
``Xdot_c<m>`` over cluster m). They are linear in the per-oscillator states, so
:func:`expand_mean_fields` replaces each by its per-oscillator sum (``Xdot →
Σ_j xdot<j> / N``) before anything else: the law then folds, classifies and averages
exactly as the same law written with the sums.

Nothing here parses strings: the expression is built from the token list by
:func:`crystalbox.to_sympy`.
"""

from __future__ import annotations

import enum
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from crystalbox import ControlLaw, ExpressionError, Problem, to_sympy
from crystalbox.expression import symbol, to_latex
from crystalbox.model import OscillatorNetwork, sensor_weights

_SENSOR = re.compile(r"^(x|xdot)(0|[1-9][0-9]*)$")


def _state_symbol(index: int, size: int) -> sympy.Symbol:
    return symbol(f"x{index}") if index < size else symbol(f"xdot{index - size}")


def _weight(value: float) -> sympy.Expr:
    # 1/N as the exact rational it stands for, so the symbolic averages stay exact.
    inverse = 1.0 / value if value else 0.0
    if inverse and abs(inverse - round(inverse)) < 1e-9 * abs(inverse):
        return sympy.Rational(1, round(inverse))
    return sympy.Float(value)


def sensor_expression(name: str, network: OscillatorNetwork) -> sympy.Expr:
    """A sensor as a sympy expression in the per-oscillator states ``x<j>``, ``xdot<j>``.

    Mean fields follow the model's definition (:func:`crystalbox.model.sensor_weights`):
    ``X = (1/N) Σ_j x<j>``, ``Xdot = (1/N) Σ_j xdot<j>``, and ``X_c<m>``, ``Xdot_c<m>``
    the means over the oscillators of cluster m. A state component is its own symbol.

    Raises
    ------
    ExpressionError
        If the name is no sensor of this network.
    """
    try:
        pairs = sensor_weights(name, network)
    except ValueError as error:
        raise ExpressionError(str(error)) from None
    return sympy.Add(*(_weight(w) * _state_symbol(i, network.size) for i, w in pairs))


def expand_mean_fields(expression: sympy.Expr, network: OscillatorNetwork, sensors: Sequence[str]) -> sympy.Expr:
    """Replace every mean-field sensor symbol among ``sensors`` by its per-oscillator sum.

    A mean field is linear in the states, so a law in ``Xdot`` averages exactly as the
    same law in ``Σ_j xdot<j> / N``. Only names listed in ``sensors`` are replaced (a
    constant that happens to be called ``X`` is left alone); an expression without mean
    fields is returned unchanged.
    """
    names = {s.name for s in expression.free_symbols} & {n for n in sensors if not _SENSOR.match(n)}
    if not names:
        return expression
    return expression.xreplace({symbol(n): sensor_expression(n, network) for n in names})


class LawKind(enum.StrEnum):
    """What a folded law is, as far as the averaging is concerned."""

    ZERO = "zero"
    CONSTANT = "constant"
    LINEAR = "linear"
    POLYNOMIAL = "polynomial"
    NONLINEAR = "nonlinear"


@dataclass(frozen=True, slots=True, kw_only=True)
class LinearCoefficients:
    """Effective linear coefficients of the controlled model for a linear law.

    Substituting ``u = u0 + Σ_m (p_m x_m + q_m ẋ_m)`` gives

        ẍ_i = −ω_i² x_i − α_i β_i ẋ_i x_i² + Σ_m P_im x_m + Σ_m D_im ẋ_m + g_i u0

    with ``D = diag(α) + c2 ε + g qᵀ`` and ``P = c1 κ + g pᵀ``. For the paper's
    two oscillators with ``u = −k ẋ0`` these are ``D = [[a0, c0], [c1, a1]]`` with
    ``a0 = α − c − k``, ``c0 = c``, ``c1 = c − k``, ``a1 = α − c``.
    """

    velocity: tuple[tuple[float, ...], ...]
    position: tuple[tuple[float, ...], ...]
    offset: tuple[float, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class PreparedLaw:
    """A control law made ready for the averaging.

    Attributes
    ----------
    law
        The law as given.
    expression
        ``to_sympy(law)`` with constants as real symbols, constant subexpressions folded.
    folded
        Constants substituted, constant subexpressions evaluated, simplified.
    kind
        :class:`LawKind` of ``folded``.
    sensors
        Names of the sensors ``folded`` reads, in state order.
    gains
        For a linear law, ``(sensor, ℓ_s)`` pairs with ``u = offset + Σ ℓ_s s``; else empty.
    offset
        ``u`` at zero state for a linear or constant law (0 otherwise).
    coefficients
        :class:`LinearCoefficients` for a linear (or zero or constant) law, else None.
    description
        One line for humans.
    """

    law: ControlLaw
    expression: sympy.Expr
    folded: sympy.Expr
    kind: LawKind
    sensors: tuple[str, ...]
    gains: tuple[tuple[str, float], ...]
    offset: float
    coefficients: LinearCoefficients | None
    description: str

    @property
    def latex(self) -> str:
        """LaTeX of the folded law, sensors typeset as in the paper."""
        return to_latex(self.folded)


def fold_constants(expression: sympy.Expr) -> sympy.Expr:
    """Evaluate every subexpression without free symbols to a single float.

    Method: a bottom-up rebuild; a node whose arguments are all numbers is replaced by
    its numerical value (``evalf``). sympy already evaluates functions of floats, so this
    mainly catches exact constants such as ``exp(2)`` or ``cos(1)`` built from integer
    literals.

    Raises
    ------
    ExpressionError
        If a constant subexpression is not a finite real number.
    """
    if expression.is_Atom:
        return expression
    if not expression.free_symbols:
        value = sympy.Float(expression.evalf())
        if not value.is_finite or not value.is_real:
            raise ExpressionError(f"constant subexpression {expression} is not a finite real number")
        return value
    return expression.func(*(fold_constants(arg) for arg in expression.args))


def integral_floats(expression: sympy.Expr) -> sympy.Expr:
    """Replace floats with integral values (``-1.0``, ``2.0``) by sympy integers.

    Laws carry their literals and constants as floats; ``-1.0*xdot0`` reads better, and
    simplifies further, as ``-xdot0``.
    """
    floats = {f: sympy.Integer(int(f)) for f in expression.atoms(sympy.Float) if float(f).is_integer()}
    return expression.xreplace(floats) if floats else expression


def sensor_symbols(expression: sympy.Expr) -> tuple[sympy.Symbol, ...]:
    """The sensor symbols (``x<i>``, ``xdot<i>``) of an expression, positions first."""
    found = [s for s in expression.free_symbols if _SENSOR.match(s.name)]

    def order(s: sympy.Symbol) -> tuple[int, int]:
        kind, index = _SENSOR.match(s.name).groups()
        return (0 if kind == "x" else 1, int(index))

    return tuple(sorted(found, key=order))


def _number(value: sympy.Expr) -> float:
    value = sympy.Float(value.evalf()) if not value.is_Number else value
    if not value.is_real or not value.is_finite:
        raise ExpressionError(f"coefficient {value} is not a finite real number")
    return float(value)


def _classify(folded: sympy.Expr, sensors: tuple[sympy.Symbol, ...]) -> LawKind:
    if folded.is_zero:
        return LawKind.ZERO
    if not sensors:
        return LawKind.CONSTANT
    if not folded.is_polynomial(*sensors):
        return LawKind.NONLINEAR
    degree = sympy.Poly(folded, *sensors).total_degree()
    return LawKind.LINEAR if degree <= 1 else LawKind.POLYNOMIAL


def _mean_field_gains(
    gains: tuple[tuple[str, float], ...], size: int
) -> tuple[tuple[tuple[str, float], ...], list[tuple[str, float]]]:
    """Split off equal gains on every x<j> (or every xdot<j>): a mean-field term, gain N·ℓ.

    With 100 oscillators ``k·Xdot`` would otherwise read as 100 clauses. Pairs keep the
    per-oscillator wording of the paper's two-oscillator laws.
    """
    if size < 3:
        return gains, []
    mean_fields = []
    rest = dict(gains)
    for component, what in (("x", "position"), ("xdot", "velocity")):
        names = [f"{component}{j}" for j in range(size)]
        values = [rest.get(n) for n in names]
        if None in values or not np.allclose(values, values[0], rtol=1e-12, atol=0.0):
            continue
        mean_fields.append((what, size * float(np.mean(values))))
        for n in names:
            del rest[n]
    return tuple(rest.items()), mean_fields


def _describe(
    kind: LawKind, folded: sympy.Expr, gains: tuple[tuple[str, float], ...], offset: float, size: int
) -> str:
    if kind is LawKind.ZERO:
        return "no control (u = 0)"
    if kind is LawKind.CONSTANT:
        return f"constant forcing u = {offset:.4g} (it averages out at first order)"
    if kind is LawKind.LINEAR:
        parts = []
        gains, mean_fields = _mean_field_gains(gains, size)
        for what, gain in mean_fields:
            parts.append(f"linear mean-field {what} feedback on all {size} oscillators with gain {-gain:.4g}")
        for name, gain in gains:
            kind_name, index = _SENSOR.match(name).groups()
            what = "velocity" if kind_name == "xdot" else "position"
            # The feedback gain is quoted as the paper does, u = −gain · sensor: a positive
            # velocity gain damps the oscillator, a negative one pumps energy into it.
            parts.append(f"linear {what} feedback on oscillator {index} with gain {-gain:.4g}")
        text = " plus ".join(parts)
        if offset != 0.0:
            text += f", plus a constant {offset:.4g}"
        return text
    if kind is LawKind.POLYNOMIAL:
        sensors = sensor_symbols(folded)
        degree = sympy.Poly(folded, *sensors).total_degree()
        return f"polynomial feedback of degree {degree} in {', '.join(s.name for s in sensors)}"
    names = ", ".join(s.name for s in sensor_symbols(folded))
    return f"nonlinear feedback in {names} (averaged numerically)"


def prepare_law(law: ControlLaw, problem: Problem) -> PreparedLaw:
    """Fold, simplify and classify a control law for a problem.

    Parameters
    ----------
    law
        The found law.
    problem
        Its problem; it fixes the actuator and the coupling for the linear coefficients.

    Returns
    -------
    PreparedLaw

    Raises
    ------
    ExpressionError
        If the law reads a state component the network does not have or folds to a
        non-finite constant.
    """
    size = problem.network.size

    def expanded(e: sympy.Expr) -> sympy.Expr:
        return expand_mean_fields(e, problem.network, problem.primitives.sensors)

    expression = fold_constants(expanded(to_sympy(law, substitute_constants=False)))
    folded = sympy.simplify(fold_constants(expanded(to_sympy(law, substitute_constants=True))))
    folded = integral_floats(fold_constants(folded))
    sensors = sensor_symbols(folded)
    for s in sensor_symbols(expression):
        if int(_SENSOR.match(s.name).group(2)) >= size:
            raise ExpressionError(f"the law reads {s.name}, but the network has {size} oscillators")
    kind = _classify(folded, sensors)
    gains: tuple[tuple[str, float], ...] = ()
    offset = 0.0
    coefficients = None
    if kind in (LawKind.ZERO, LawKind.CONSTANT, LawKind.LINEAR):
        at_zero = folded.subs({s: 0 for s in sensors})
        offset = _number(at_zero) if kind is not LawKind.ZERO else 0.0
        gains = tuple((s.name, _number(sympy.diff(folded, s))) for s in sensors)
        coefficients = _linear_coefficients(problem, gains, offset)
    return PreparedLaw(
        law=law,
        expression=expression,
        folded=folded,
        kind=kind,
        sensors=tuple(s.name for s in sensors),
        gains=gains,
        offset=offset,
        coefficients=coefficients,
        description=_describe(kind, folded, gains, offset, problem.network.size),
    )


def _linear_coefficients(problem: Problem, gains: tuple[tuple[str, float], ...], offset: float) -> LinearCoefficients:
    network = problem.network
    size = network.size
    p = np.zeros(size)
    q = np.zeros(size)
    for name, gain in gains:
        kind, index = _SENSOR.match(name).groups()
        (p if kind == "x" else q)[int(index)] += gain
    g = np.asarray(network.actuator, dtype=float)
    velocity = np.diag(np.asarray(network.alpha, dtype=float)) + network.c2 * np.asarray(network.epsilon) + np.outer(g, q)
    position = network.c1 * np.asarray(network.kappa, dtype=float) + np.outer(g, p)
    return LinearCoefficients(
        velocity=tuple(tuple(float(v) for v in row) for row in velocity),
        position=tuple(tuple(float(v) for v in row) for row in position),
        offset=tuple(float(v) for v in g * offset),
    )


def sensor_symbol(name: str) -> sympy.Symbol:
    """The real sympy symbol of a sensor, as :func:`crystalbox.to_sympy` makes it."""
    return symbol(name)
