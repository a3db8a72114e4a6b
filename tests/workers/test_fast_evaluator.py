"""The compiled kernel against the paper's tables, analytic limits and the reference."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crystalbox import (
    FrequencyMeasure,
    MeasureSettings,
    OscillatorNetwork,
    Primitives,
    Problem,
    SimulationSettings,
    evaluate,
    make_law,
    parse_infix,
)
from crystalbox.corpus import DESYNC_TABLE, SYNC_TABLE_LAWS, random_laws, table_laws
from crystalbox.evaluation import uncontrolled_amplitudes, with_measure
from crystalbox.expression import law_function
from crystalbox.primitives import FUNCTIONS
from workers import kernel
from workers.fast import FastEvaluator, KernelInputError, Program, check_integrate, compile_program, warm_up

EVERYTHING = Primitives(functions=tuple(FUNCTIONS), sensors=("x0", "x1", "xdot0", "xdot1"), constants=("k", "c"))
POSITIONS = {"x0": 0, "x1": 1, "xdot0": 2, "xdot1": 3}


def _trees():
    leaves = st.one_of(st.sampled_from(EVERYTHING.sensors + EVERYTHING.constants), st.floats(-3, 3)).map(
        lambda t: (t,)
    )

    def extend(children):
        return st.one_of(
            [
                st.tuples(st.just(name), *([children] * FUNCTIONS[name].arity)).map(lambda t: (t[0],) + sum(t[1:], ()))
                for name in EVERYTHING.functions
            ]
        )

    return st.recursive(leaves, extend, max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(tokens=_trees(), state=st.lists(st.floats(-2, 2), min_size=4, max_size=4), k=st.floats(-2, 2))
def test_program_interpreter_computes_what_the_law_says(tokens, state, k):
    law = make_law(tokens, {"k": k, "c": 0.5}, primitives=EVERYTHING)
    program = compile_program(law, POSITIONS)
    expected = law_function(law, POSITIONS)(state)  # ±inf/NaN where the floats end, as the kernel's
    got = kernel.control_value(program.ops, program.args, program.constants, np.array(state), np.empty(1),
                                np.empty(len(law.tokens)))
    if math.isfinite(expected) and abs(expected) < 1e300:
        assert got == pytest.approx(expected, rel=1e-14, abs=1e-300)
    else:
        assert not math.isfinite(got) or abs(got) >= 1e300


def test_constant_subtrees_are_folded_into_the_program():
    law = parse_infix("-xdot0*exp(exp(k) + cos(k))", Primitives())
    program = compile_program(law, POSITIONS)
    assert program.ops.tolist() == [kernel.OP_CONST, kernel.OP_SENSOR, kernel.OP_NEG, kernel.OP_MUL]
    assert program.constants.tolist() == [math.exp(math.exp(1.0) + math.cos(1.0))]
    overflow = compile_program(parse_infix("exp(exp(exp(exp(k))))*xdot0", Primitives()), POSITIONS)
    assert overflow.constants.tolist() == [math.inf]  # as the kernel's own exp would give


@pytest.fixture(scope="module")
def sync_fast(sync_config):
    return FastEvaluator(sync_config.problem)


@pytest.fixture(scope="module")
def desync_fast(desync_config):
    return FastEvaluator(desync_config.problem)


def test_warm_up_reports_its_time():
    assert 0.0 <= warm_up() < 120.0


def test_kernel_reproduces_the_sync_table(sync_fast, sync_config):
    laws = [parse_infix(f, sync_config.problem.primitives) for f in SYNC_TABLE_LAWS]
    results = sync_fast.evaluate_many(laws)
    assert [r.costs[0] for r in results] == [0.0] * 6
    uncontrolled = sync_fast.evaluate(parse_infix("0", sync_config.problem.primitives))
    net = sync_config.problem.network
    detuning = net.omega[1] - net.omega[0]
    assert uncontrolled.costs[0] == pytest.approx(math.sqrt(detuning**2 - net.c2**2), abs=1e-3)  # Adler


def test_kernel_reproduces_the_desync_table(desync_fast, desync_config):
    laws = [parse_infix(f, desync_config.problem.primitives) for f, _ in DESYNC_TABLE]
    for (formula, expected), result in zip(DESYNC_TABLE, desync_fast.evaluate_many(laws), strict=True):
        assert result.costs[0] == pytest.approx(expected, abs=0.002), formula
    best = desync_fast.evaluate(parse_infix("-xdot0*exp(exp(k) + cos(k))", desync_config.problem.primitives))
    assert "quenched:0" in best.flags


def test_quenching_is_judged_against_the_uncontrolled_amplitude(desync_fast, desync_config):
    """The yardstick is the free oscillation's amplitude (≈ 2/√β = 2), as the reference has it, not its Ω."""
    problem = desync_config.problem
    np.testing.assert_allclose(desync_fast.uncontrolled_amplitude, uncontrolled_amplitudes(problem), rtol=1e-3)
    # −0.0999·ẋ0 on the uncoupled pair leaves oscillator 0 at an amplitude between 0.05·Ω0 (the old
    # yardstick) and 0.05·2: quenched by the measure's definition.
    uncoupled = replace(problem, network=replace(problem.network, c2=0.0))
    law = parse_infix("-k*xdot0", problem.primitives, {"k": 0.0999})
    fast = FastEvaluator(uncoupled).evaluate(law)
    assert 0.05 * problem.network.omega[0] < fast.amplitude[0] < 0.1
    assert "quenched:0" in fast.flags


@pytest.mark.parametrize(("omega", "alpha", "beta"), [(1.0, 0.1, 4.0), (math.log(4), 0.1, 1.0)])
def test_kernel_finds_the_analytic_limit_cycle(omega, alpha, beta):
    t_end = 150 * 2 * math.pi / omega
    problem = Problem(
        name="single",
        network=OscillatorNetwork(
            omega=(omega,), alpha=(alpha,), beta=(beta,), c1=0.0, c2=0.0, kappa=((0.0,),), epsilon=((0.0,),),
            actuator=(1.0,), x_initial=(0.1,), xdot_initial=(0.0,),
        ),
        primitives=Primitives(sensors=("xdot0",)),
        simulation=SimulationSettings(t_end=t_end, n_samples=3000),
        measure=MeasureSettings(kind=FrequencyMeasure.ROBUST),
    )
    result = FastEvaluator(problem, flag_quenching=False).evaluate(parse_infix("0", problem.primitives))
    assert result.amplitude[0] == pytest.approx(2 / math.sqrt(beta), rel=0.01)
    assert result.omega[0] == pytest.approx(omega, rel=0.01)


@pytest.mark.parametrize(
    "formula",
    ["exp(exp(exp(xdot0)))", "xdot0*xdot0", "exp(exp(xdot0*xdot0))", "-exp(exp(exp(k)))*xdot0", "-1000*xdot0"],
)
def test_blow_ups_end_within_the_budget_like_the_reference(sync_fast, sync_config, formula):
    problem = sync_config.problem
    law = parse_infix(formula, problem.primitives)
    started = time.perf_counter()
    fast = sync_fast.evaluate(law)
    elapsed = time.perf_counter() - started
    assert elapsed < 1.0
    assert fast.penalty is not None and fast.costs == (problem.objectives.penalty, float(law.length))
    assert evaluate(problem, law, flag_quenching=False).penalty is not None  # the reference penalises it too


def test_state_bound_and_step_budget_are_enforced(sync_config):
    problem = sync_config.problem
    law = parse_infix("xdot0", problem.primitives)  # anti-damping: amplitude about 6.6
    bounded = replace(problem, simulation=replace(problem.simulation, max_abs_state=5.0))
    assert FastEvaluator(bounded, flag_quenching=False).evaluate(law).penalty == "state_bound"
    few = replace(problem, simulation=replace(problem.simulation, max_steps=100))
    assert FastEvaluator(few, flag_quenching=False).evaluate(law).penalty == "max_steps"
    coarse = replace(problem, simulation=replace(problem.simulation, min_step=1.0))
    assert FastEvaluator(coarse, flag_quenching=False).evaluate(law).penalty == "step_collapse"


def test_batches_give_the_same_results_as_single_calls(sync_fast, sync_config):
    primitives = sync_config.problem.primitives
    laws = random_laws(primitives, 12, seed=7)
    one_by_one = [sync_fast.evaluate(law) for law in laws]
    assert sync_fast.evaluate_many(laws) == one_by_one
    assert sync_fast.evaluate_many(laws[::-1]) == one_by_one[::-1]  # order of a batch does not matter


def test_many_constant_values_in_one_call(sync_fast, sync_config):
    law = parse_infix("-k*xdot0", sync_config.problem.primitives)
    values = [{"k": k} for k in (0.0, 0.01, 0.5, 1.0, 26.0)]
    batch = sync_fast.evaluate_constants(law, values)
    single = [sync_fast.evaluate(law.with_constants(v)) for v in values]
    assert batch == single
    assert batch[0].costs[0] == pytest.approx(0.0336, abs=2e-3)  # k = 0 is uncontrolled
    assert batch[3].costs[0] == 0.0 and "quenched:0" in batch[4].flags


def test_robust_measure_matches_the_reference_one(desync_config):
    problem = with_measure(desync_config.problem, FrequencyMeasure.ROBUST)
    problem = replace(problem, simulation=replace(problem.simulation, t_end=problem.simulation.t_end / 10,
                                                  n_samples=4000))
    law = parse_infix("sin(exp(xdot0))", problem.primitives)
    fast = FastEvaluator(problem, flag_quenching=False).evaluate(law)
    tight = replace(problem, simulation=replace(problem.simulation, rtol=1e-10, atol=1e-12))
    reference = evaluate(tight, law, flag_quenching=False)
    np.testing.assert_allclose(fast.omega, reference.omega, atol=1e-4)
    np.testing.assert_allclose(fast.amplitude, reference.amplitude, rtol=1e-4)


# A seeded subset of the agreement study (benchmarks/agreement.py runs the whole corpus
# over the full 2000-period window against the reference at rtol 1e-10). To keep CI
# within its budget the subset is 16 trees (the reference simulations were 40 % of the
# suite's time at 40) and runs 1000 periods at the preset's sample step: one zero
# crossing is then worth pi/T = 6.9e-4, still inside the 1e-3 tolerance. One test per
# tree, so that pytest-xdist spreads the reference simulations over the cores.
AGREEMENT_SUBSET = random_laws(Primitives(), 16, seed=40, distinct=True)


@pytest.fixture(scope="module")
def half_window(sync_config) -> Problem:
    problem = sync_config.problem
    simulation = problem.simulation
    return replace(
        problem,
        simulation=replace(simulation, t_end=simulation.t_end / 2, n_samples=(simulation.n_samples + 1) // 2),
    )


@pytest.fixture(scope="module")
def half_window_fast(half_window) -> FastEvaluator:
    return FastEvaluator(half_window)


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(AGREEMENT_SUBSET)), ids=lambda i: str(AGREEMENT_SUBSET[i]))
def test_seeded_random_tree_agrees_with_the_reference(half_window_fast, half_window, index):
    problem = half_window
    assert problem.primitives == Primitives()
    law = AGREEMENT_SUBSET[index]
    fast = half_window_fast.evaluate(law)
    reference = evaluate(problem, law, flag_quenching=False)
    assert (fast.penalty is None) == (reference.penalty is None), (fast.penalty, reference.penalty)
    if abs(fast.costs[0] - reference.costs[0]) <= 1e-3:
        return
    # The one cause seen: a law that kills all oscillation, whose residual wiggle at the
    # end (below 1e-6) is integration noise at the kernel's tolerance, so the paper
    # measure's whole-window count includes noise crossings. The robust measure, which
    # interpolates the crossings of the decay itself, agrees between the evaluators.
    assert "oscillation_killed" in fast.flags
    assert max(fast.amplitude) < problem.measure.amplitude_threshold
    robust = with_measure(problem, FrequencyMeasure.ROBUST)
    robust_fast = FastEvaluator(robust, flag_quenching=False).evaluate(law)
    robust_reference = evaluate(robust, law, flag_quenching=False)
    assert robust_fast.costs[0] == pytest.approx(robust_reference.costs[0], abs=1e-3)


def _unchecked(instance, **fields):
    """A copy of a frozen dataclass with ``fields`` set past its validation, as code could build one."""
    copy = replace(instance)
    for name, value in fields.items():
        object.__setattr__(copy, name, value)
    return copy


@pytest.mark.parametrize("field, value, argument", [
    ("alpha", (0.1,), "alpha"),
    ("actuator", (1.0, 1.0, 1.0), "actuator"),
    ("x_initial", (), "y0"),
    ("xdot_initial", (0.0, 0.0, 0.0, 0.0), "y0"),
])
def test_the_kernel_edge_refuses_a_network_that_skipped_validation(sync_config, field, value, argument):
    """Memory safety does not rest on the model's validation alone: the kernel's edge checks every array."""
    problem = replace(sync_config.problem, simulation=replace(sync_config.problem.simulation, t_end=10.0,
                                                              n_samples=100))
    broken = replace(problem, network=_unchecked(problem.network, **{field: value}))
    with pytest.raises(KernelInputError, match=f"kernel argument {argument} must"):
        FastEvaluator(broken)  # its first kernel call is the uncontrolled reference


@pytest.mark.parametrize("ops, args, constants, message", [
    ([kernel.OP_ADD], [0], [], "pops an empty stack"),
    ([kernel.OP_SENSOR, kernel.OP_ADD], [0, 0], [], "pops an empty stack"),
    ([kernel.OP_SENSOR, kernel.OP_SENSOR], [0, 1], [], "does not leave exactly one value"),
    ([kernel.OP_SENSOR], [4], [], r"args \(sensor\) holds an index outside \[0, 4\)"),
    ([kernel.OP_SENSOR], [-1], [], r"args \(sensor\)"),
    ([kernel.OP_READING], [0], [], r"args \(reading\) holds an index outside \[0, 0\)"),
    ([kernel.OP_CONST], [1], [2.0], "indexes past its program's constants"),
    ([99], [0], [], "unknown opcode"),
    ([], [], [], "empty program"),
])
def test_the_kernel_edge_refuses_a_program_that_would_leave_its_buffers(sync_config, ops, args, constants, message):
    problem = replace(sync_config.problem, simulation=replace(sync_config.problem.simulation, t_end=10.0,
                                                              n_samples=100))
    evaluator = FastEvaluator(problem, flag_quenching=False)
    program = Program(ops=np.array(ops, dtype=np.int64), args=np.array(args, dtype=np.int64),
                      constants=np.array(constants, dtype=np.float64))
    good = compile_program(parse_infix("-xdot0*k", problem.primitives).with_constants({"k": 1.0}),
                           evaluator._positions, evaluator._state_size)
    evaluator._run([good])  # the edge passes a real program
    with pytest.raises(KernelInputError, match=message):
        evaluator._run([good, program])
    if ops:
        with pytest.raises(KernelInputError, match=message):
            evaluator._trajectory_of(program)


def test_the_pair_version_gives_the_general_versions_bits(sync_config):
    """The kernel's two-oscillator version (constant sizes) is the same arithmetic as the general one."""
    problem = replace(sync_config.problem, simulation=replace(sync_config.problem.simulation, t_end=300.0,
                                                              n_samples=3000))
    pair = FastEvaluator(problem)
    general = FastEvaluator(problem, pair_version=False)
    assert pair._pair == kernel.PAIR and general._pair is None
    laws = table_laws(problem.primitives) + random_laws(problem.primitives, 40, seed=17)
    for a, b in zip(pair.evaluate_many(laws), general.evaluate_many(laws), strict=True):
        assert (a.steps, a.rhs_calls, a.penalty, a.flags) == (b.steps, b.rhs_calls, b.penalty, b.flags)
        assert np.array_equal(a.omega, b.omega, equal_nan=True) and np.array_equal(a.amplitude, b.amplitude,
                                                                                    equal_nan=True)
    for law in laws[:4]:
        assert np.array_equal(pair.trajectory(law).states, general.trajectory(law).states, equal_nan=True)


@pytest.mark.parametrize("position, value, message", [
    (-4, np.empty((kernel.WORK_ROWS - 1, 4)), "kernel argument work must have shape"),
    (-4, np.empty((kernel.WORK_ROWS, 2)), "kernel argument work must have shape"),
    (-3, np.empty(1), "kernel argument stack must hold 2 values"),
    (-2, np.empty(0), "kernel argument readings must hold 1 values"),
    (-1, 3, "kernel argument pair must be None, or 2"),
    (-1, True, "kernel argument pair must be None, or 2"),
    (-1, np.int32(2), "kernel argument pair must be None, or 2"),  # another integer type: another compilation
    (12, True, "kernel argument pair must be None, or 2"),  # the sparse coupling form with the pair version
])
def test_the_kernel_edge_refuses_scratch_space_too_small(sync_config, position, value, message):
    """The kernel writes its stages, stack and readings into the caller's arrays: their sizes are checked."""
    problem = replace(sync_config.problem, simulation=replace(sync_config.problem.simulation, t_end=10.0,
                                                              n_samples=100))
    evaluator = FastEvaluator(problem, flag_quenching=False)
    program = compile_program(parse_infix("-xdot0", problem.primitives), evaluator._positions,
                              evaluator._state_size)
    states = np.empty((100, 4))
    arguments = [evaluator._y0, evaluator._t_samples, *evaluator._budget, *evaluator._network_arrays,
                 program.ops, program.args, program.constants, states, *evaluator._scratch(len(program.ops))]
    assert arguments[12] is False  # the coupling form, "sparse"
    check_integrate(*arguments)  # as the evaluator passes them
    arguments[position] = value
    with pytest.raises(KernelInputError, match=message):
        check_integrate(*arguments)


def test_the_pair_version_is_refused_for_another_network(sync_config):
    network = sync_config.problem.network
    three = OscillatorNetwork(omega=(1.0, 1.1, 1.2), alpha=(0.1,) * 3, beta=(1.0,) * 3, c1=0.0, c2=0.02,
                              kappa=((0.0,) * 3,) * 3, epsilon=((-1.0, 1.0, 0.0), (1.0, -2.0, 1.0), (0.0, 1.0, -1.0)),
                              actuator=(1.0, 1.0, 1.0), x_initial=(1.0,) * 3, xdot_initial=(0.0,) * 3)
    assert network.size == 2
    problem = replace(sync_config.problem, network=three,
                      simulation=replace(sync_config.problem.simulation, t_end=10.0, n_samples=100))
    evaluator = FastEvaluator(problem, flag_quenching=False)
    assert evaluator._pair is None
    program = compile_program(parse_infix("-xdot0", problem.primitives), evaluator._positions,
                              evaluator._state_size)
    scratch = list(evaluator._scratch(len(program.ops)))
    scratch[-1] = kernel.PAIR
    with pytest.raises(KernelInputError, match="kernel argument pair must be None"):
        check_integrate(evaluator._y0, evaluator._t_samples, *evaluator._budget, *evaluator._network_arrays,
                        program.ops, program.args, program.constants, np.empty((100, 6)), *scratch)
