"""Where the compiled kernel's time goes: nanoseconds per right-hand-side call, by part.

For one law on one network, all measured in one run and quoted as medians of
``--repeat`` rounds (the rounds interleave every measurement, so that a burst of load on
the shared machine falls on all of them alike):

total
    The whole kernel call, ``workers.kernel.evaluate_batch`` (integration and in-kernel
    measures, as ``FastEvaluator.evaluate`` runs it, without the Python around it),
    divided by its right-hand-side calls.
law interpreter
    ``kernel.control_value`` inlined into a compiled loop over the states of the law's
    own trajectory (``FastEvaluator.trajectory``); each run's inputs wait for the
    previous run's value (``+ 0.0 * u`` on the components the program reads), as each
    right-hand side waits for the stage before it, so this is a latency, not a
    throughput of independent calls.
mean-field read-outs
    ``kernel._rhs`` with a constant law, with the problem's mean-field sensors minus
    without any, both with the sparse form's coupling emptied (the same code next to a
    small O(N) rest, where the whole dense product's noise would hide the difference).
    The two-oscillator preset has no mean-field sensor: none.
oscillators + coupling
    ``kernel._rhs`` with a constant law and no sensors, minus the loop's copy of the
    stage and the constant's interpretation: the van der Pol terms of every oscillator
    and the coupling, either the dense N × 2N product or the uniform part plus the CSR
    remainder (``FastEvaluator(dense_max_size=...)`` chooses).
dense output
    ``kernel.integrate`` at the problem's samples minus at 2 samples (start and end),
    the median of several back-to-back pairs per round (``--dense-ms``): the difference
    is a few per cent of one run. The step control never looks at the samples, so both
    take the same steps; the steps and right-hand-side calls of the two runs are
    compared and printed.
measures
    ``kernel.measure`` alone on the samples of that integration.
step control
    The remainder: total − rhs calls × (law + read-outs + oscillators and coupling) −
    dense output − measures. It holds the stage sums, the error norm, the step-size
    control, the first-same-as-last copies and the checks of every step.

Each part is given per right-hand-side call (ns/call, the whole integration's time of
that part divided by its rhs calls) and as a share of the total. The compiled loops use
the kernel's own options (no reference counting, ``fastmath={"contract"}``,
``error_model="numpy"``) and inline the kernel's ``_rhs`` and ``control_value`` as the
kernel does, for the two-oscillator case in the kernel's version with constant sizes
(``pair``) as well as the general one.

Problems: N = 2 is ``examples/sync.toml`` with the paper's laws ``-xdot0``,
``sin(xdot1)``, ``cos(exp(xdot1 + cos(cos(xdot0))))`` and a seeded random tree of
length about 15; N = 10 and 100 are the networks of ``benchmarks/network_scaling.py``
(300 time units, 3000 samples), global and ring coupling, each with the dense and the
sparse coupling form, and its law ``k·Xdot`` (k = −0.1, a mean-field sensor).

    python -m benchmarks.kernel_breakdown                      # about a minute
    python -m benchmarks.kernel_breakdown --sizes 2 --repeat 3   # the pair only, quicker
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

from benchmarks.network_scaling import network_problem
from crystalbox import ControlLaw, load_config, parse_infix
from crystalbox.corpus import random_laws
from crystalbox.evaluation import UNCONTROLLED
from crystalbox.model import sensor_readout
from workers import kernel
from workers.fast import (
    DENSE_MAX_SIZE,
    FastEvaluator,
    Program,
    check_evaluate_batch,
    check_integrate,
    compile_program,
    warm_up,
)

# The kernel's compile options, so that the loops below run the kernel's code as the kernel
# compiles it. Not cached: numba invalidates a cache by the file of the cached function
# only, so after a change to workers/kernel.py a cache of this file would keep running the
# old inlined right-hand side, and the breakdown would judge the wrong code.
_LOOP_OPTIONS = dict(kernel._NO_RUNTIME, cache=False)

SYNC_PRESET = "examples/sync.toml"
PAIR_LAWS = ("-xdot0", "sin(xdot1)", "cos(exp(xdot1 + cos(cos(xdot0))))")
RANDOM_SEED = 3464542173339676227  # the sync preset's GP seed, as benchmarks/evaluator.py
RANDOM_LENGTHS = range(14, 17)
NETWORK_LAW = ("k*Xdot", {"k": -0.1})  # benchmarks/network_scaling.py's law
MIN_DENSE_PAIRS = 3  # pairs of integrations per round for the dense output, however long one takes


@njit(**_LOOP_OPTIONS)
def _interpret_states(ops, args, constants, states, readings, read_states, read_readings, y, sensed, stack, passes):
    """Run the program once per row of ``states`` (and ``readings``), ``passes`` times.

    Only the components the program reads are fed (``read_states``, ``read_readings``),
    each through ``+ 0.0 * u`` of the previous value so that the runs form a chain.
    """
    u = 0.0
    total = 0.0
    for _ in range(passes):
        for k in range(states.shape[0]):
            for j in read_states:
                y[j] = states[k, j] + 0.0 * u
            for j in read_readings:
                sensed[j] = readings[k, j] + 0.0 * u
            u = kernel.control_value(ops, args, constants, y, sensed, stack)
            total += u
    return total


@njit(**_LOOP_OPTIONS)
def _rhs_states(states, stage, out, n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                sensor_ptr, sensor_idx, sensor_w, readings, ops, args, constants, stack, pair, passes):
    """``kernel._rhs`` once per row of ``states``, ``passes`` times; returns the failed calls.

    The stage is the row plus ``0.0 *`` the previous call's output, component by
    component, as the kernel's stages depend on the last right-hand side. ``pair`` as
    for ``kernel.integrate``: ``kernel.PAIR`` gives the version with constant sizes.
    """
    if pair is None:
        size = n
        coupling_sparse = sparse
    else:
        size = kernel.PAIR
        coupling_sparse = False
    dim = 2 * size
    failed = 0
    for _ in range(passes):
        for k in range(states.shape[0]):
            for j in range(dim):
                stage[j] = states[k, j] + 0.0 * out[j]
            if not kernel._rhs(stage, out, size, linear, alpha, alpha_beta, actuator, coupling_sparse, row_ptr,
                               col_idx, values, uniform, sensor_ptr, sensor_idx, sensor_w, readings, ops, args,
                               constants, stack):
                failed += 1
    return failed


@njit(**_LOOP_OPTIONS)
def _stage_copies(states, stage, out, n, pair, passes):
    """The loop of :func:`_rhs_states` without the right-hand side: its cost, to subtract."""
    size = n if pair is None else kernel.PAIR
    dim = 2 * size
    for _ in range(passes):
        for k in range(states.shape[0]):
            for j in range(dim):
                stage[j] = states[k, j] + 0.0 * out[j]
            for j in range(dim):
                out[j] = stage[j]
    return out[0]


@dataclass(frozen=True)
class Case:
    """One law on one network, in one coupling form."""

    size: int
    form: str
    label: str
    evaluator: FastEvaluator
    law: ControlLaw


@dataclass
class Breakdown:
    """Seconds of each part, medians over the rounds of the part as computed within each round.

    ``total``, ``dense_output``, ``measures`` and ``remainder`` are over one whole
    integration; ``law``, ``readouts``, ``coupling`` and ``rhs_whole`` (the right-hand
    side with the law, measured in one piece, for comparison with the sum of its parts)
    are per right-hand-side call. ``readouts`` is None without mean-field sensors.
    ``spread`` holds, by the same names and in the same units, half the interquartile
    range over the rounds: a part whose median is not above it is not resolved.
    """

    case: Case
    program_length: int
    steps: int
    rhs_calls: int
    n_samples: int
    same_steps_with_two_samples: bool
    total: float
    law: float
    readouts: float | None
    coupling: float
    rhs_whole: float
    dense_output: float
    measures: float
    remainder: float
    spread: dict[str, float]


class _Timer:
    """Named measurements run round-robin, ``repeat`` rounds: seconds per unit of each, by round.

    A part that is a difference of measurements is computed within each round and its
    median taken over the rounds, so that a change of the shared machine's load between
    rounds cancels instead of landing on one side of the difference.
    """

    def __init__(self) -> None:
        self._runs: dict[str, Callable[[], float]] = {}

    def add(self, name: str, run: Callable[[], object], units: float) -> None:
        """Time ``run``; seconds per unit."""
        def timed() -> float:
            started = time.perf_counter()
            run()
            return (time.perf_counter() - started) / units
        self._runs[name] = timed

    def add_difference(self, name: str, minuend: Callable[[], object], subtrahend: Callable[[], object],
                       pairs: int) -> None:
        """Time ``minuend`` − ``subtrahend``: the median over ``pairs`` back-to-back pairs in each round,
        in alternating order, for a difference too small against the noise of one pair."""
        def timed() -> float:
            differences = []
            for pair in range(pairs):
                seconds = {}
                for run in (minuend, subtrahend) if pair % 2 == 0 else (subtrahend, minuend):
                    started = time.perf_counter()
                    run()
                    seconds[run] = time.perf_counter() - started
                differences.append(seconds[minuend] - seconds[subtrahend])
            return statistics.median(differences)
        self._runs[name] = timed

    def run(self, repeat: int) -> list[dict[str, float]]:
        rounds = []
        for _ in range(repeat):
            rounds.append({name: timed() for name, timed in self._runs.items()})
        return rounds


def _calibrated_passes(run: Callable[[int], object], target_seconds: float) -> int:
    """Passes over the states that make one measurement last about ``target_seconds``."""
    run(1)  # compiles the loop on its first call with these types
    started = time.perf_counter()
    run(1)
    once = max(time.perf_counter() - started, 1e-9)
    return max(1, round(target_seconds / once))


def _readings_of(states: np.ndarray, arrays) -> np.ndarray:
    """The mean-field sensor values of every state, as ``kernel._rhs`` computes them (at least one column)."""
    rows = arrays.sensor_ptr.shape[0] - 1
    readings = np.zeros((states.shape[0], max(rows, 1)))
    for r in range(rows):
        span = slice(arrays.sensor_ptr[r], arrays.sensor_ptr[r + 1])
        readings[:, r] = states[:, arrays.sensor_idx[span]] @ arrays.sensor_w[span]
    return readings


def _without_sensors(network_arguments: tuple) -> tuple:
    """The network's kernel arguments with no mean-field sensor to read out."""
    return (*network_arguments[:10], np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0))


def _uncoupled(network_arguments: tuple) -> tuple:
    """The network's kernel arguments with its sensors but the sparse form's coupling emptied.

    The mean-field read-outs are timed on these (with minus without sensors): the same
    code of ``kernel._rhs``, next to an O(N) rest instead of the whole coupling, whose
    run-to-run noise would hide them for the dense product at N = 100.
    """
    size, _, alpha, alpha_beta, actuator = network_arguments[:5]
    return (size, np.zeros((0, 0)), alpha, alpha_beta, actuator, True, np.zeros(size + 1, dtype=np.int64),
            np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(2), *network_arguments[10:])


def _program(evaluator: FastEvaluator, law: ControlLaw) -> Program:
    problem = evaluator.problem
    positions = sensor_readout(problem.primitives.sensors, problem.network).positions
    return compile_program(law, positions, 2 * problem.network.size)


def measure_case(case: Case, repeat: int, target_seconds: float, dense_pair_seconds: float) -> Breakdown:
    """Time every part of one case (see the module docstring)."""
    evaluator = case.evaluator
    size = case.size
    dim = 2 * size
    # The evaluator's own prepared arguments (as FastEvaluator._run passes them), so the
    # kernel runs exactly what production runs, without the Python around the call.
    y0, t_samples, budget = evaluator._y0, evaluator._t_samples, evaluator._budget
    network = evaluator._network_arrays
    arrays = evaluator.arrays
    program = _program(evaluator, case.law)
    constant = _program(evaluator, UNCONTROLLED)
    if list(constant.ops) != [kernel.OP_CONST]:
        raise RuntimeError(f"the constant law compiles to {constant.ops}, not one OP_CONST")
    n_samples = len(t_samples)

    # the whole kernel call
    length = len(program.ops)
    status, steps, rhs_calls = (np.empty(1, dtype=np.int64) for _ in range(3))
    omega, amplitude = np.empty((1, size)), np.empty((1, size))
    batch = (y0, t_samples, *budget, *network, program.ops, program.args, np.array([0, length], dtype=np.int64),
             program.constants, np.array([0, len(program.constants)], dtype=np.int64), *evaluator._measure,
             status, steps, rhs_calls, omega, amplitude, np.empty((n_samples, size)), *evaluator._scratch(length))
    check_evaluate_batch(*batch)
    kernel.evaluate_batch(*batch)
    if status[0] != kernel.SUCCESS:
        raise RuntimeError(f"{case.law} fails on N={size} {case.form} (status {status[0]})")

    # the integration at all samples and at 2, and the measures on the former's samples
    positions = np.empty((n_samples, size))
    scratch = evaluator._scratch(length)
    full = (y0, t_samples, *budget, *network, program.ops, program.args, program.constants, positions, *scratch)
    ends = np.array([t_samples[0], t_samples[-1]])
    two = (y0, ends, *budget, *network, program.ops, program.args, program.constants, np.empty((2, size)), *scratch)
    check_integrate(*full)
    check_integrate(*two)
    counts_full = kernel.integrate(*full)
    counts_two = kernel.integrate(*two)
    counts_batch = (int(status[0]), int(steps[0]), int(rhs_calls[0]))
    if counts_full != counts_batch:
        raise RuntimeError(f"integrate and evaluate_batch differ: {counts_full} against {counts_batch}")
    robust, transient, threshold, window = evaluator._measure
    measured = (t_samples, positions, robust, transient, threshold, window, np.empty(size), np.empty(size))

    # the right-hand side's parts, on states of the law's own trajectory
    trajectory = evaluator.trajectory(case.law)
    if not trajectory.status.ok:
        raise RuntimeError(f"the trajectory of {case.law} fails on N={size} {case.form}")
    states = np.array(trajectory.states, dtype=np.float64, order="C")  # a writable copy
    readings = _readings_of(states, arrays)
    pair = scratch[3]
    stack = np.empty(max(length, 1))
    sensed = np.empty(readings.shape[1])
    y = states[0].copy()
    stage, out = states[0].copy(), np.zeros(dim)
    no_sensors = _without_sensors(network)
    uncoupled = _uncoupled(network)
    uncoupled_no_sensors = _without_sensors(uncoupled)
    has_readouts = arrays.sensor_ptr.shape[0] > 1
    checked = [(network, program), (no_sensors, constant)]
    if has_readouts:
        if pair is not None:
            raise RuntimeError("the pair version has no mean-field sensors to time")
        checked += [(uncoupled, constant), (uncoupled_no_sensors, constant)]
    for checked_network, checked_program in checked:
        check_integrate(y0, t_samples, *budget, *checked_network, checked_program.ops, checked_program.args,
                        checked_program.constants, positions, np.empty((kernel.WORK_ROWS, dim)), stack, sensed, pair)
    calls_per_pass = states.shape[0]

    def interpreter(chosen: Program) -> Callable[[int], object]:
        reads_state = np.unique(chosen.args[chosen.ops == kernel.OP_SENSOR])
        reads_reading = np.unique(chosen.args[chosen.ops == kernel.OP_READING])
        return lambda passes: _interpret_states(chosen.ops, chosen.args, chosen.constants, states, readings,
                                                reads_state, reads_reading, y, sensed, stack, passes)

    def rhs(chosen: Program, network_arguments: tuple) -> Callable[[int], object]:
        return lambda passes: _rhs_states(states, stage, out, *network_arguments, sensed, chosen.ops, chosen.args,
                                          chosen.constants, stack, pair, passes)

    loops = {
        "law": interpreter(program),
        "constant": interpreter(constant),
        "rhs law": rhs(program, network),
        "rhs constant, no sensors": rhs(constant, no_sensors),
        "stage copies": lambda passes: _stage_copies(states, stage, out, size, pair, passes),
    }
    if has_readouts:
        loops["rhs constant, uncoupled"] = rhs(constant, uncoupled)
        loops["rhs constant, uncoupled, no sensors"] = rhs(constant, uncoupled_no_sensors)
    if _rhs_states(states, stage, out, *network, sensed, program.ops, program.args, program.constants, stack, pair, 1):
        raise RuntimeError(f"{case.law}: a non-finite control on its own trajectory")
    timer = _Timer()
    for name, loop in loops.items():
        passes = _calibrated_passes(loop, target_seconds)
        timer.add(name, lambda loop=loop, passes=passes: loop(passes), passes * calls_per_pass)
    timer.add("total", lambda: kernel.evaluate_batch(*batch), 1)
    started = time.perf_counter()
    kernel.integrate(*full)
    pairs = min(max(round(dense_pair_seconds / (2 * (time.perf_counter() - started))), MIN_DENSE_PAIRS), 15)
    timer.add_difference("dense output", lambda: kernel.integrate(*full), lambda: kernel.integrate(*two), pairs)
    measure_calls = 20
    timer.add("measures", lambda: [kernel.measure(*measured) for _ in range(measure_calls)], measure_calls)
    calls = counts_batch[2]
    parts: dict[str, list[float]] = {}
    for seconds in timer.run(repeat):
        readouts = (seconds["rhs constant, uncoupled"] - seconds["rhs constant, uncoupled, no sensors"]
                    if has_readouts else 0.0)
        coupling = seconds["rhs constant, no sensors"] - seconds["stage copies"] - seconds["constant"]
        dense_output = seconds["dense output"]
        derived = {
            "total": seconds["total"], "law": seconds["law"], "readouts": readouts, "coupling": coupling,
            "rhs_whole": seconds["rhs law"] - seconds["stage copies"], "dense_output": dense_output,
            "measures": seconds["measures"],
            "remainder": (seconds["total"] - calls * (seconds["law"] + readouts + coupling) - dense_output
                          - seconds["measures"]),
        }
        for name, value in derived.items():
            parts.setdefault(name, []).append(value)
    medians: dict[str, float | None] = {name: statistics.median(values) for name, values in parts.items()}
    spread = {name: _half_interquartile(values) for name, values in parts.items()}
    if not has_readouts:
        medians["readouts"] = None
    return Breakdown(
        case=case, program_length=length, steps=counts_batch[1], rhs_calls=calls, n_samples=n_samples,
        same_steps_with_two_samples=counts_two == counts_full, spread=spread, **medians,
    )


def _half_interquartile(values: list[float]) -> float:
    if len(values) < 2:
        return math.nan
    low, _, high = statistics.quantiles(values, n=4)
    return (high - low) / 2


def pair_cases() -> list[Case]:
    """The sync preset with the paper's laws and a random tree, in the pair version; -xdot0 also in the general one."""
    problem = load_config(SYNC_PRESET).problem
    primitives = problem.primitives
    pair = FastEvaluator(problem, flag_quenching=False)
    general = FastEvaluator(problem, flag_quenching=False, pair_version=False)
    laws = [parse_infix(formula, primitives) for formula in PAIR_LAWS]
    laws.append(_random_law(pair))
    cases = [Case(2, "dense, pair version", f"L{i + 1}", pair, law) for i, law in enumerate(laws)]
    cases.append(Case(2, "dense, general version", "L1", general, laws[0]))
    return cases


def _random_law(evaluator: FastEvaluator) -> ControlLaw:
    """The first seeded random tree of length 14 to 16 that integrates on the problem."""
    for law in random_laws(evaluator.problem.primitives, 400, seed=RANDOM_SEED):
        if law.length in RANDOM_LENGTHS and evaluator.trajectory(law).status.ok:
            return law
    raise RuntimeError("no random tree of length 14-16 integrates on the sync preset")


def network_cases(size: int) -> list[Case]:
    cases = []
    for topology in ("global", "ring"):
        problem = network_problem(size, topology)
        law = parse_infix(NETWORK_LAW[0], problem.primitives, NETWORK_LAW[1])
        for form, dense_max_size in (("dense", size), ("sparse", DENSE_MAX_SIZE)):
            evaluator = FastEvaluator(problem, flag_quenching=False, dense_max_size=dense_max_size)
            actual = "sparse" if evaluator.arrays.sparse else "dense"
            if actual != form:
                raise RuntimeError(f"N={size} {topology}: asked for the {form} coupling, got {actual}")
            cases.append(Case(size, f"{topology}, {form}", "k*Xdot", evaluator, law))
    return cases


def _ns(seconds: float) -> str:
    return f"{seconds * 1e9:,.1f}"


def _share(seconds: float, total: float) -> str:
    return f"{100 * seconds / total:.1f} %"


def print_tables(results: list[Breakdown], laws: dict[str, str]) -> None:
    print("ns/call: the part's time over the whole integration / its rhs calls (median of the rounds);")
    print("±: half the interquartile range over the rounds; share: of the total.")
    print()
    print("| N | coupling form | law | part | ns/call | ± | share | note |")
    print("|---:|---|---|---|---:|---:|---:|---|")
    for result in results:
        case, calls, total = result.case, result.rhs_calls, result.total
        remainder = result.remainder
        samples = result.n_samples - 2
        rows = [  # part, its key, whether it is per call already, note
            ("total", "total", False, f"{total * 1e3:.2f} ms: {result.steps} steps, {calls} rhs calls"),
            ("law interpreter", "law", True, f"{result.program_length} ops (length {case.law.length})"),
            ("mean-field read-outs", "readouts", True,
             "" if result.readouts is not None else "no mean-field sensor"),
            ("oscillators + coupling", "coupling", True, f"{case.evaluator.arrays.nonzeros} coupling entries"),
            ("dense output", "dense_output", False,
             f"{result.dense_output / samples * 1e9:.1f} ns/sample, {result.n_samples} samples"),
            ("measures", "measures", False, f"{result.measures * 1e6:.0f} µs"),
            ("step control (remainder)", "remainder", False, f"{remainder / result.steps * 1e9:.0f} ns/step"),
        ]
        for part, key, per_call, note in rows:
            value = getattr(result, key)
            if value is None:
                print(f"| {case.size} | {case.form} | {case.label} | {part} | — | — | — | {note} |")
                continue
            divisor = 1 if per_call else calls
            if key != "total" and abs(value) <= result.spread[key]:
                note = f"{note}; not resolved (within ±)" if note else "not resolved (within ±)"
            print(f"| {case.size} | {case.form} | {case.label} | {part} | {_ns(value / divisor)} "
                  f"| {_ns(result.spread[key] / divisor)} | {_share(value * calls / divisor, total)} | {note} |")
    print()
    print("Checks: the right-hand side with the law measured in one piece against the sum of its parts, and the")
    print("step sequence with 2 samples against the problem's samples (the dense output is their difference).")
    print()
    print("| N | coupling form | law | rhs, sum of parts (ns) | rhs, whole (ns) | steps, rhs calls with 2 samples |")
    print("|---:|---|---|---:|---:|---|")
    for result in results:
        case = result.case
        rhs = result.law + (result.readouts or 0.0) + result.coupling
        same = "identical" if result.same_steps_with_two_samples else "DIFFERENT: dense output not separable"
        print(f"| {case.size} | {case.form} | {case.label} | {_ns(rhs)} | {_ns(result.rhs_whole)} | {same} |")
    print()
    for label, law in laws.items():
        print(f"{label}: {law}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 10, 100], choices=[2, 10, 100])
    parser.add_argument("--repeat", type=int, default=7, help="rounds of every measurement (medians)")
    parser.add_argument("--target-ms", type=float, default=20.0, help="duration of one compiled-loop measurement")
    parser.add_argument("--dense-ms", type=float, default=250.0,
                        help="time per round for the pairs of integrations the dense output is the difference of")
    args = parser.parse_args()
    started = time.perf_counter()
    warm_up()
    cases: list[Case] = []
    laws: dict[str, str] = {}
    if 2 in args.sizes:
        cases += pair_cases()
        laws.update({case.label: str(case.law) for case in cases if case.size == 2})
    for size in (10, 100):
        if size in args.sizes:
            cases += network_cases(size)
            laws["k*Xdot"] = f"{NETWORK_LAW[0]} with k = {NETWORK_LAW[1]['k']} (mean-field sensor Xdot)"
    command = " ".join(["python -m benchmarks.kernel_breakdown", *sys.argv[1:]])
    print(f"{command}  ({datetime.date.today().isoformat()}, {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numba {numba.__version__}, medians of {args.repeat})")
    print()
    results = []
    for case in cases:
        results.append(measure_case(case, args.repeat, args.target_ms / 1e3, args.dense_ms / 1e3))
        print(f"measured N={case.size} {case.form} {case.label}", file=sys.stderr, flush=True)
    print_tables(results, laws)
    print(f"\n(run took {time.perf_counter() - started:.0f} s, compiling the loops included)")


if __name__ == "__main__":
    main()
