"""The primitive registry: every interpreter of the law language agrees with every other.

Five interpreters, all derived from :data:`crystalbox.primitives.FUNCTIONS`: the scalar
``law_function`` (the reference simulation's), numpy ``law_series`` (the trajectory
costs'), the sympy forms, ``analysis.numeric``'s compiled tape of ``to_sympy(law)`` and
the numba kernel's ``control_value``. They are run on random DEAP trees over every
function, at random sensor values, some large enough to leave the floats.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import sympy

from analysis.numeric import compile_expressions
from coordinator import read_run_log
from crystalbox import ExpressionError, Primitives, load_config, parse_infix, to_infix
from crystalbox.cli import main
from crystalbox.corpus import random_laws
from crystalbox.expression import ControlLaw, law_function, law_latex, law_series, make_law, symbol, to_sympy
from crystalbox.primitives import FUNCTIONS, PAPER_FUNCTION_SET, PDIV_THRESHOLD, pdiv
from workers import kernel
from workers.fast import compile_program

ROOT = Path(__file__).resolve().parents[2]
ALL = Primitives(functions=tuple(FUNCTIONS), sensors=("x0", "x1", "xdot0", "xdot1"), constants=("k",))
POSITIONS = {"x0": 0, "x1": 1, "xdot0": 2, "xdot1": 3}
TREES = 1000
DOUBLE_MAX = sympy.Float(np.finfo(float).max)


def _kernel(law: ControlLaw, state: np.ndarray) -> float:
    program = compile_program(law, POSITIONS)
    return float(kernel.control_value(program.ops, program.args, program.constants, state, np.empty(1),
                                      np.empty(len(law.tokens))))


def _sympy_numbers(law: ControlLaw, values: dict[str, float], digits: int = 15) -> float:
    """The registry's sympy forms applied to sympy Floats of ``digits`` digits, node by node.

    sympy numbers have no overflow, so a value beyond the doubles becomes ±oo here, as
    IEEE arithmetic makes it ±inf; otherwise this is sympy's own arithmetic (mpmath),
    independent of the float interpreters. 15 digits is the doubles' 53 bits.
    """
    stack: list[sympy.Expr] = []
    for token in reversed(law.tokens):
        if token in FUNCTIONS:
            function = FUNCTIONS[token]
            value = function.symbolic(*[stack.pop() for _ in range(function.arity)])
            if not value.is_Number:  # sympy leaves cos(4.4e48) unevaluated until asked
                value = value.evalf(digits)
            if value.is_Number and value.is_finite and abs(value) > DOUBLE_MAX:
                value = sympy.oo if value > 0 else -sympy.oo
            elif not value.is_Number:  # sin(oo) is AccumBounds(-1, 1): NaN, as IEEE
                value = sympy.nan
            stack.append(value)
        else:
            stack.append(sympy.Float(values[token] if isinstance(token, str) else token, digits))
    (result,) = stack
    return float(result) if result.is_finite else math.nan


def _interpreters(law: ControlLaw, values: dict[str, float]) -> dict[str, float]:
    state = np.array([values[name] for name in POSITIONS])
    # sympy's canonical form is algebra, not IEEE arithmetic: it cancels exp(x) - exp(x)
    # to 0 where the floats give inf - inf = NaN, and reassociates sums. The tape is run
    # on the law's own tree, unevaluated, so that it checks how each node is evaluated.
    with sympy.evaluate(False):
        as_written = to_sympy(law)
    with np.errstate(all="ignore"):  # the numpy forms leave the floats without raising
        series = law_series(law, {name: np.array([values[name]]) for name in POSITIONS}, 1)
        tape = compile_expressions([as_written]).run({symbol(name): v for name, v in values.items()})
    return {
        "scalar": law_function(law, POSITIONS)(state.tolist()),  # Python floats, as the simulator passes
        "numpy": float(series[0]),
        "sympy": _sympy_numbers(law, values),
        "analysis.numeric": float(tape[0]),
        "kernel": _kernel(law, state),
    }


def _agree(a: float, b: float, rounding: float = 0.0) -> bool:
    """Both non-finite, or within relative 1e-12 (plus ``rounding``, see below)."""
    if not (math.isfinite(a) and math.isfinite(b)):
        return not math.isfinite(a) and not math.isfinite(b)
    return abs(a - b) <= 1e-12 * max(abs(a), abs(b)) + rounding or math.isclose(a, b, abs_tol=1e-300)


def _rounding_spread(law: ControlLaw, values: dict[str, float]) -> tuple[float, float]:
    """The exact value (40 digits) and how far one ulp of rounding in the inputs moves it.

    The interpreters round differently: sympy on its own, numpy's ufuncs and libm by up to
    an ulp. Where a tree is ill-conditioned at the point (``cos(exp(106))``, ``exp`` of a quotient
    whose divisor cancels), an ulp grows past 1e-12; the spread of the exact value under
    seeded one-ulp perturbations of every input measures by how much.
    """
    exact = _sympy_numbers(law, values, digits=40)
    perturbations = np.random.default_rng(0).choice([-1.0, 1.0], size=(4, len(values)))
    spread = 0.0
    for signs in perturbations:
        moved = {name: v * (1 + sign * 2.0**-52) for (name, v), sign in zip(values.items(), signs, strict=True)}
        spread = max(spread, abs(_sympy_numbers(law, moved, digits=40) - exact))
    return exact, spread


@pytest.fixture(scope="module")
def trees() -> list[ControlLaw]:
    # DEAP's genHalfAndHalf (the paper's initialiser) on a primitive set with every function.
    return random_laws(ALL, TREES, seed=20260514, min_height=1, max_height=6)


def test_every_interpreter_agrees_on_random_trees(trees, rng):
    used = Counter(token for law in trees for token in law.tokens if token in FUNCTIONS)
    assert all(used[name] >= 100 for name in FUNCTIONS), used  # tanh and pdiv included
    non_finite = ill_conditioned = 0
    for law in trees:
        scale = 1000.0 if rng.random() < 0.4 else 2.0  # some states leave the floats in exp
        values = dict(zip(POSITIONS, rng.uniform(-scale, scale, len(POSITIONS)).tolist(), strict=True))
        values["k"] = float(rng.uniform(-2.0, 2.0))
        law = law.with_constants({"k": values["k"]})
        results = _interpreters(law, values)
        expected = results["scalar"]
        if not all(_agree(value, expected) for value in results.values()):
            ill_conditioned += 1
            exact, spread = _rounding_spread(law, values)
            assert math.isfinite(spread) and all(_agree(v, exact, rounding=4 * spread) for v in results.values()), (
                to_infix(law), values, results, exact, spread)
        non_finite += not math.isfinite(expected)
    assert 5 <= non_finite <= TREES // 4  # both kinds of result were compared
    assert ill_conditioned <= TREES // 50, ill_conditioned
    assert ill_conditioned <= TREES // 100


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_every_registry_entry_is_known_to_every_interpreter(name):
    function = FUNCTIONS[name]
    operands = ("xdot0", "xdot1")[: function.arity]
    law = make_law((name, *operands), primitives=ALL)
    # the printers and the parser
    assert parse_infix(to_infix(law), ALL) == law
    assert law_latex(law)
    assert sympy.latex(to_sympy(law))
    # the kernel: its opcode table and a case in the generated dispatch (an unknown opcode gives NaN)
    assert kernel.OPCODES[name] == function.opcode
    for values in ({"xdot0": 0.7, "xdot1": -0.3}, {"xdot0": -2.5, "xdot1": 1.9}):
        results = _interpreters(law, dict.fromkeys(POSITIONS, 0.0) | values | {"k": 1.0})
        assert all(math.isfinite(v) for v in results.values()), results
        assert all(_agree(v, results["scalar"]) for v in results.values()), results
    # analysis.numeric also evaluates the derivatives of the sympy form (Floquet, continuation)
    x, y = symbol("xdot0"), symbol("xdot1")
    form = function.symbolic(*(x, y)[: function.arity])
    compile_expressions([form, *(sympy.diff(form, s) for s in (x, y))])
    # configs take it
    assert Primitives(functions=(name,)).functions == (name,)


def test_the_kernel_dispatch_is_generated_from_the_registry():
    text = Path(kernel.__file__).read_text(encoding="utf-8")
    assert kernel._written_dispatch(text) == kernel.dispatch_source(), "run `python workers/kernel.py --write`"
    # a registry entry without a case would give NaN: every opcode has one
    for function in FUNCTIONS.values():
        assert f"elif op == {function.opcode}:  # {function.name}" in text


PDIV_CASES = [  # (a, b, pdiv(a, b)), worked out by hand
    (3.0, 2.0, 1.5),
    (1.0, 0.0, 1.0),
    (-5.0, -0.0, 1.0),
    (7.0, 1e-7, 1.0),
    (7.0, -9.99e-7, 1.0),
    (2.0, PDIV_THRESHOLD, 2e6),  # |b| == threshold divides
    (-3.0, -4.0, 0.75),
    (1.0, math.inf, 0.0),
]


@pytest.mark.parametrize(("a", "b", "expected"), PDIV_CASES)
def test_protected_division_is_the_same_everywhere(a, b, expected):
    law = make_law(("pdiv", "xdot0", "xdot1"), primitives=ALL)
    values = dict.fromkeys(POSITIONS, 0.0) | {"xdot0": a, "xdot1": b, "k": 1.0}
    if math.isfinite(b):
        results = _interpreters(law, values)
        assert all(v == pytest.approx(expected, rel=1e-15) for v in results.values()), results
        piecewise = pdiv(symbol("xdot0"), symbol("xdot1")).rewrite(sympy.Piecewise)
        assert float(piecewise.subs({symbol("xdot0"): a, symbol("xdot1"): b})) == pytest.approx(expected, rel=1e-15)
    else:
        assert FUNCTIONS["pdiv"].scalar(a, b) == expected == _kernel(law, np.array([0.0, 0.0, a, b]))
    with np.errstate(all="ignore"):
        assert FUNCTIONS["pdiv"].array(np.array([a]), np.array([b]))[0] == pytest.approx(expected, rel=1e-15)


def test_protected_division_keeps_nan_visible():
    assert math.isnan(FUNCTIONS["pdiv"].scalar(1.0, math.nan))
    assert math.isnan(_kernel(make_law(("pdiv", "xdot0", "xdot1"), primitives=ALL), np.array([0, 0, 1.0, math.nan])))
    assert math.isnan(FUNCTIONS["pdiv"].array(np.array([1.0]), np.array([math.nan]))[0])


def test_tanh_saturates_where_exp_overflows_in_every_interpreter():
    law = parse_infix("tanh(exp(xdot0)) - tanh(exp(xdot1))", ALL)
    results = _interpreters(law, dict.fromkeys(POSITIONS, 0.0) | {"xdot0": 800.0, "xdot1": 0.5, "k": 1.0})
    e = math.exp(0.5)
    expected = 1.0 - (math.exp(2 * e) - 1) / (math.exp(2 * e) + 1)  # tanh(y) = (e^2y - 1)/(e^2y + 1)
    assert all(v == pytest.approx(expected, rel=1e-12) for v in results.values()), results


def test_optional_primitives_parse_print_and_stay_off_in_the_paper_presets(sync_config, desync_config):
    law = parse_infix("pdiv(-xdot0, tanh(k*xdot1)) + 1.5", ALL, {"k": 2.0})
    assert law.tokens == ("add", "pdiv", "neg", "xdot0", "tanh", "mul", "k", "xdot1", 1.5)
    assert to_infix(law) == "pdiv(-xdot0, tanh(k*xdot1)) + 1.5"
    assert law_latex(law) == r"\operatorname{pdiv}\left(-\dot{x}_{0}, \tanh\left(k \cdot \dot{x}_{1}\right)\right) + 1.5"
    assert sympy.latex(pdiv(symbol("a"), symbol("b"))) == r"\operatorname{pdiv}\left(a, b\right)"
    with pytest.raises(ExpressionError, match="pdiv takes 2 argument"):
        parse_infix("pdiv(xdot0)", ALL)
    assert PAPER_FUNCTION_SET == ("add", "mul", "neg", "sin", "cos", "exp")
    for config in (sync_config, desync_config):
        assert config.problem.primitives.functions == PAPER_FUNCTION_SET
        with pytest.raises(ExpressionError, match="not in the function set"):
            parse_infix("tanh(xdot0)", config.problem.primitives)
    extended = load_config(ROOT / "examples" / "sync-extended.toml").problem
    assert extended.primitives.functions == (*PAPER_FUNCTION_SET, "tanh", "pdiv")
    assert extended.network == sync_config.problem.network and extended.simulation == sync_config.problem.simulation


def test_a_short_search_on_the_extended_preset(tmp_path):
    out = tmp_path / "run"
    code = main(["run", str(ROOT / "examples" / "sync-extended.toml"), "--population", "12", "--generations", "1",
                 "--workers", "0", "--out", str(out)])
    assert code in (0, None)
    primitives = load_config(ROOT / "examples" / "sync-extended.toml").problem.primitives
    front = json.loads((out / "front.json").read_text())
    assert front
    for member in front:
        assert to_infix(parse_infix(member["law"], primitives, member["constants"])) == member["law"]
    evaluated = [m.record for m in read_run_log(out / "run.mcap").messages if m.topic == "/evaluation"]
    used = {token for record in evaluated for token in record["tree"]["tokens"]}
    assert {"tanh", "pdiv"} <= used  # the search built laws from the optional primitives
