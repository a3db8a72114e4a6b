"""Symbolic preparation: folding, classification, effective linear coefficients."""

from __future__ import annotations

import math

import pytest
import sympy

from analysis import LawKind, fold_constants, prepare_law
from crystalbox import ExpressionError, Primitives, parse_infix
from crystalbox.expression import symbol


def test_paper_law_folds_to_linear_velocity_feedback(desync_problem):
    law = parse_infix("-xdot0*exp(exp(k)+cos(k))", desync_problem.primitives, {"k": 1.0})
    prepared = prepare_law(law, desync_problem)
    gain = math.exp(math.e + math.cos(1.0))  # independent: 26.0127
    assert prepared.kind is LawKind.LINEAR
    assert prepared.sensors == ("xdot0",)
    assert prepared.gains == (("xdot0", pytest.approx(-gain, rel=1e-14)),)
    assert prepared.description == "linear velocity feedback on oscillator 0 with gain 26.01"
    (coefficient,) = prepared.folded.as_coefficients_dict().values()
    assert float(coefficient) == pytest.approx(-gain, rel=1e-14)
    assert prepared.folded.free_symbols == {symbol("xdot0")}


def test_linear_coefficients_are_the_papers_a0_a1_c0_c1(sync_problem):
    k, alpha, c = 0.03, 0.1, 0.022
    prepared = prepare_law(parse_infix("-k*xdot0", sync_problem.primitives, {"k": k}), sync_problem)
    d = prepared.coefficients.velocity
    # a0 = α − c − k, c0 = c, c1 = c − k, a1 = α − c (the paper's eqs. paired_vdp_result_0/1)
    assert d[0][0] == pytest.approx(alpha - c - k, abs=1e-15)
    assert d[0][1] == pytest.approx(c, abs=1e-15)
    assert d[1][0] == pytest.approx(c - k, abs=1e-15)
    assert d[1][1] == pytest.approx(alpha - c, abs=1e-15)
    assert prepared.coefficients.position == ((0.0, 0.0), (0.0, 0.0))
    assert prepared.coefficients.offset == (0.0, 0.0)


@pytest.mark.parametrize(
    ("formula", "kind"),
    [
        ("0", LawKind.ZERO),
        ("cos(k)", LawKind.CONSTANT),
        ("xdot0 + xdot1*k", LawKind.LINEAR),
        ("xdot0*xdot1*xdot1 + -1.0*xdot0", LawKind.POLYNOMIAL),
        ("cos(exp(xdot1 + cos(cos(xdot0))))", LawKind.NONLINEAR),
        ("xdot0*exp(xdot1)", LawKind.NONLINEAR),
    ],
)
def test_classification(sync_problem, formula, kind):
    assert prepare_law(parse_infix(formula, sync_problem.primitives), sync_problem).kind is kind


def test_constant_law_and_offset(sync_problem):
    prepared = prepare_law(parse_infix("cos(k) + xdot1", sync_problem.primitives, {"k": 0.5}), sync_problem)
    assert prepared.offset == pytest.approx(math.cos(0.5), rel=1e-14)
    assert prepared.gains == (("xdot1", 1.0),)
    assert prepared.coefficients.offset == (pytest.approx(math.cos(0.5)),) * 2


def test_fold_constants_evaluates_exact_subexpressions():
    x = symbol("xdot0")
    folded = fold_constants(sympy.exp(sympy.Integer(2)) * x + sympy.cos(sympy.Integer(1)))
    numbers = sorted(float(a) for a in folded.atoms(sympy.Float))
    assert numbers == pytest.approx(sorted([math.exp(2.0), math.cos(1.0)]), rel=1e-14)
    assert folded.free_symbols == {x}


def test_law_reading_a_missing_oscillator_is_an_error(sync_problem):
    primitives = Primitives(sensors=("xdot0", "xdot5"))
    with pytest.raises(ExpressionError, match="xdot5"):
        prepare_law(parse_infix("xdot5", primitives), sync_problem)
