"""The control-law codec: wire round trips, malformed input, infix parsing and printing."""

from __future__ import annotations

import math
import random

import msgpack
import pytest
import sympy
from deap import gp
from hypothesis import given, settings
from hypothesis import strategies as st

from crystalbox import (
    ControlLaw,
    ExpressionError,
    Primitives,
    TreeLimits,
    decode_law,
    deap_primitive_set,
    encode_law,
    law_from_deap,
    law_from_wire,
    law_to_deap,
    law_to_wire,
    make_law,
    parse_infix,
    simplified,
    to_infix,
    to_sympy,
)
from crystalbox.expression import law_function, to_latex
from crystalbox.primitives import FUNCTIONS

PAPER = Primitives()  # add, mul, neg, sin, cos, exp; xdot0, xdot1; k
EVERYTHING = Primitives(functions=tuple(FUNCTIONS), sensors=("x0", "x1", "xdot0", "xdot1"), constants=("k", "c"))


# ----------------------------------------------------------------------- property tests


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), max_height=st.integers(1, 8))
def test_random_deap_trees_round_trip_exactly(seed, max_height):
    pset = deap_primitive_set(PAPER)
    state = random.getstate()
    random.seed(seed)
    try:
        tree = gp.PrimitiveTree(gp.genHalfAndHalf(pset, min_=1, max_=max_height))
    finally:
        random.setstate(state)
    law = law_from_deap(tree, PAPER, {"k": 0.5})
    assert law.length == len(tree)
    # wire form, through msgpack bytes
    assert decode_law(encode_law(law), PAPER) == law
    # back to DEAP: the same nodes
    assert str(law_to_deap(law, pset)) == str(tree)
    # infix text, read back
    assert parse_infix(to_infix(law), PAPER, law.constant_values) == law


def _trees(primitives: Primitives):
    leaves = st.one_of(
        st.sampled_from(primitives.sensors + primitives.constants),
        st.floats(allow_nan=False, allow_infinity=False, width=64),
    ).map(lambda t: (t,))

    def extend(children):
        nodes = []
        for name in primitives.functions:
            arity = FUNCTIONS[name].arity
            nodes.append(st.tuples(st.just(name), *([children] * arity)).map(lambda t: (t[0],) + sum(t[1:], ())))
        return st.one_of(nodes)

    return st.recursive(leaves, extend, max_leaves=25)


@settings(max_examples=400, deadline=None)
@given(tokens=_trees(EVERYTHING), k=st.floats(-10, 10), c=st.floats(-10, 10))
def test_any_tree_with_literals_round_trips_through_wire_and_infix(tokens, k, c):
    law = make_law(tokens, {"k": k, "c": c}, primitives=EVERYTHING)
    assert decode_law(encode_law(law), EVERYTHING) == law
    assert law_from_wire(law_to_wire(law), EVERYTHING) == law
    text = to_infix(law)
    assert parse_infix(text, EVERYTHING, law.constant_values) == law, text


# ------------------------------------------------------------------- paper's formulas


@pytest.mark.parametrize(
    ("formula", "length"),
    [
        ("-xdot0", 2),
        ("cos(xdot1)", 2),
        ("sin(xdot0)", 2),
        ("-xdot0*exp(exp(k)+cos(k))", 9),
        ("cos(exp(xdot1 + cos(cos(xdot0))))", 7),
        ("cos(exp(exp(xdot0)))", 4),
        ("sin(exp(xdot0))", 3),
        ("exp(k)", 2),
        ("xdot1", 1),
        ("k", 1),
    ],
)
def test_paper_laws_have_the_tables_lengths(formula, length):
    assert parse_infix(formula, PAPER).length == length


def test_parsing_keeps_the_tree_as_written():
    law = parse_infix("-xdot0*exp(exp(k)+cos(k))", PAPER)
    assert law.tokens == ("mul", "neg", "xdot0", "exp", "add", "exp", "k", "cos", "k")
    assert law.constants == (("k", 1.0),)
    assert to_infix(law) == "-xdot0*exp(exp(k) + cos(k))"
    # shape is kept: a + (b + c) is not a + b + c
    assert parse_infix("xdot0 + (xdot1 + k)", PAPER).tokens == ("add", "xdot0", "add", "xdot1", "k")
    assert parse_infix("xdot0 + xdot1 + k", PAPER).tokens == ("add", "add", "xdot0", "xdot1", "k")


def test_minus_before_a_number_is_a_literal():
    assert parse_infix("-26*xdot0", PAPER).tokens == ("mul", -26.0, "xdot0")
    assert parse_infix("-(26)*xdot0", PAPER).tokens == ("mul", "neg", 26.0, "xdot0")
    assert parse_infix("0", PAPER).tokens == (0.0,)


def test_constants_take_the_given_value_or_the_papers_initial_guess():
    assert parse_infix("exp(k)", PAPER).constant_values == {"k": 1.0}
    assert parse_infix("exp(k)", PAPER, {"k": 2.5}).constant_values == {"k": 2.5}
    assert parse_infix("xdot0", PAPER, {"k": 2.5}).constants == ()  # only used constants are kept


def test_sympy_forms_fold_the_constant_subexpression():
    law = parse_infix("-xdot0*exp(exp(k)+cos(k))", PAPER)
    x0, k = sympy.Symbol("xdot0", real=True), sympy.Symbol("k", real=True)
    assert sympy.simplify(to_sympy(law) - (-x0 * sympy.exp(sympy.exp(k) + sympy.cos(k)))) == 0
    folded = simplified(law, substitute_constants=True)
    gain = float(folded.coeff(x0))
    assert gain == pytest.approx(-math.exp(math.e + math.cos(1.0)), rel=1e-12)  # the paper's −26
    assert to_latex(to_sympy(parse_infix("cos(xdot1)", PAPER))) == r"\cos{\left(\dot{x}_{1} \right)}"


def test_law_function_computes_the_formula():
    law = parse_infix("cos(exp(xdot1 + cos(cos(xdot0))))", PAPER)
    u = law_function(law, {"xdot0": 0, "xdot1": 1})
    a, b = 0.3, -0.7
    assert u([a, b]) == math.cos(math.exp(b + math.cos(math.cos(a))))
    sub = parse_infix("x0 - 2.5*xdot1", EVERYTHING)
    assert law_function(sub, {"x0": 0, "xdot1": 1})([1.0, 2.0]) == 1.0 - 5.0


# ----------------------------------------------------------------------- malformed input


def _packed(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _nested(depth: int) -> bytes:
    return b"\x91" * depth + b"\xc0"  # [[[…[nil]…]]]


GOOD = {"tokens": ["mul", "neg", "xdot0", "exp", "k"], "constants": {"k": 1.0}}

MALFORMED_WIRE_OBJECTS = {
    "unknown token": {"tokens": ["add", "xdot0", "foo"], "constants": {}},
    "function outside this primitive set": {"tokens": ["sub", "xdot0", "xdot1"], "constants": {}},
    "sensor outside this primitive set": {"tokens": ["neg", "xdot5"], "constants": {}},
    "binary with one operand": {"tokens": ["add", "xdot0"], "constants": {}},
    "unary with two operands": {"tokens": ["neg", "xdot0", "xdot1"], "constants": {}},
    "truncated list": {"tokens": ["mul", "neg", "xdot0", "exp"], "constants": {}},
    "empty list": {"tokens": [], "constants": {}},
    "depth bomb": {"tokens": ["neg"] * 100 + ["xdot0"], "constants": {}},
    "a million nodes": {"tokens": ["add"] * 500_000 + ["xdot0"] * 500_001, "constants": {}},
    "non-finite constant": {"tokens": ["exp", "k"], "constants": {"k": math.nan}},
    "infinite constant": {"tokens": ["exp", "k"], "constants": {"k": math.inf}},
    "infinite literal": {"tokens": ["mul", math.inf, "xdot0"], "constants": {}},
    "constant without value": {"tokens": ["exp", "k"], "constants": {}},
    "undeclared constant": {"tokens": ["xdot0"], "constants": {"q": 1.0}},
    "constant value is a string": {"tokens": ["exp", "k"], "constants": {"k": "1.0"}},
    "tokens is a string": {"tokens": "xdot0", "constants": {}},
    "token is None": {"tokens": ["neg", None], "constants": {}},
    "token is a bool": {"tokens": ["neg", True], "constants": {}},
    "token is a nested list": {"tokens": ["add", ["xdot0"], "xdot1"], "constants": {}},
    "token is a map": {"tokens": ["neg", {"a": 1}], "constants": {}},
    "constants is a list": {"tokens": ["xdot0"], "constants": [1.0]},
    "no tokens key": {"constants": {}},
    "extra key": {"tokens": ["xdot0"], "constants": {}, "code": "import os"},
    "top level is a list": ["neg", "xdot0"],
    "top level is a number": 7,
}


@pytest.mark.parametrize("name", MALFORMED_WIRE_OBJECTS)
def test_malformed_wire_objects_are_rejected_with_a_value_error(name):
    obj = MALFORMED_WIRE_OBJECTS[name]
    with pytest.raises(ExpressionError) as raised:
        law_from_wire(obj, PAPER)
    assert isinstance(raised.value, ValueError) and str(raised.value)


MALFORMED_PAYLOADS = {
    "not msgpack": b"\xc1\xc1\xc1",
    "truncated msgpack": _packed(GOOD)[:-3],
    "trailing bytes": _packed(GOOD) + b"\x00",
    "oversized payload": _packed({"tokens": ["xdot0"], "constants": {}, "pad": "x" * 70_000}),
    "a million nodes in bytes": _packed({"tokens": ["xdot0"] * 1_000_000, "constants": {}}),
    "nested arrays": _nested(10_000),
    "binary token": _packed({"tokens": [b"xdot0"], "constants": {}}),
    "extension type": _packed({"tokens": [msgpack.ExtType(5, b"boom")], "constants": {}}),
    "integer map key": _packed({1: ["xdot0"]}),
    "empty payload": b"",
}


@pytest.mark.parametrize("name", MALFORMED_PAYLOADS)
def test_malformed_payloads_are_rejected_with_a_value_error(name):
    with pytest.raises(ExpressionError):
        decode_law(MALFORMED_PAYLOADS[name], PAPER, TreeLimits())


def test_limits_are_configurable():
    law = parse_infix("sin(sin(sin(xdot0)))", PAPER)
    assert decode_law(encode_law(law), PAPER, TreeLimits(max_height=3)) == law
    with pytest.raises(ExpressionError, match="higher than the limit of 2"):
        decode_law(encode_law(law), PAPER, TreeLimits(max_height=2))
    with pytest.raises(ExpressionError, match="4 nodes, more than the limit of 3"):
        decode_law(encode_law(law), PAPER, TreeLimits(max_nodes=3))


MALFORMED_FORMULAS = [
    "xdot0 / xdot1",  # division is not a primitive
    "xdot0 ** 2",
    "xdot0 - xdot1",  # binary minus is not in the paper's set
    "tan(xdot0)",
    "sin(xdot0, xdot1)",
    "sin(x=xdot0)",
    "y",
    "xdot2",
    "__import__('os').system('true')",
    "xdot0.real",
    "(lambda: 1)()",
    "[xdot0]",
    "'xdot0'",
    "True",
    "1j",
    "float('inf')",
    "1e999",  # parses to inf
    "sin(" * 100 + "xdot0" + ")" * 100,
    "-" * 200 + "xdot0",
    "",
    "xdot0 +",
    "x" * 20_000,
]


@pytest.mark.parametrize("formula", MALFORMED_FORMULAS, ids=lambda f: f[:30])
def test_malformed_formulas_are_rejected(formula):
    with pytest.raises(ExpressionError):
        parse_infix(formula, PAPER)


def test_error_messages_name_the_problem():
    with pytest.raises(ExpressionError, match=r"unknown token 'foo' at position 2"):
        law_from_wire({"tokens": ["add", "xdot0", "foo"]}, PAPER)
    with pytest.raises(ExpressionError, match=r"truncated tree: 1 operand"):
        law_from_wire({"tokens": ["add", "xdot0"]}, PAPER)
    with pytest.raises(ExpressionError, match=r"trailing tokens from position 2"):
        law_from_wire({"tokens": ["neg", "xdot0", "xdot1"]}, PAPER)
    with pytest.raises(ExpressionError, match=r"operator '-' \(sub\) is not in the function set"):
        parse_infix("xdot0 - xdot1", PAPER)


def test_control_law_is_hashable_and_compares_by_value():
    a = parse_infix("-xdot0", PAPER)
    b = make_law(["neg", "xdot0"], primitives=PAPER)
    assert a == b and hash(a) == hash(b)
    assert isinstance(a, ControlLaw)
    assert a.with_constants({"k": 3.0}) == a  # no constant used
    law = parse_infix("exp(k)", PAPER)
    assert law.with_constants({"k": 3.0}).constant_values == {"k": 3.0}
