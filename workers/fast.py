"""The fast evaluator: control laws as kernel programs, results as crystalbox Evaluations.

:class:`FastEvaluator` prepares a problem's arrays once, then scores one law, a batch
of laws, or many constant values of one law per kernel call. It ends in
:func:`crystalbox.evaluation.score_measurements`, the scoring the reference uses, so the
two evaluators differ only in how they integrate.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox import (
    ControlLaw,
    Trajectory,
    Evaluation,
    FrequencyMeasure,
    IntegrationStatus,
    OscillatorNetwork,
    Primitives,
    Problem,
    SimulationSettings,
    vector_field_coefficients,
)
from crystalbox.errors import CrystalboxError
from crystalbox.evaluation import UNCONTROLLED, score_measurements, score_trajectory
from crystalbox.frequency import amplitude_window_start, transient_start
from crystalbox.model import sensor_readout
from crystalbox.primitives import FUNCTIONS

from . import kernel

logger = logging.getLogger(__name__)

STATUS_BY_CODE = {
    kernel.SUCCESS: IntegrationStatus.SUCCESS,
    kernel.NON_FINITE: IntegrationStatus.NON_FINITE,
    kernel.STATE_BOUND: IntegrationStatus.STATE_BOUND,
    kernel.MAX_STEPS: IntegrationStatus.MAX_STEPS,
    kernel.STEP_COLLAPSE: IntegrationStatus.STEP_COLLAPSE,
}


@dataclass(frozen=True, slots=True)
class Program:
    """A control law as the kernel runs it: ``ops``/``args`` in reversed prefix order and
    the table of constants that ``OP_CONST`` arguments index."""

    ops: np.ndarray
    args: np.ndarray
    constants: np.ndarray


def _fold(name: str, values: list[float]) -> float:
    """A function of constants, computed once as the kernel would compute it each call.

    The registry's scalar forms return ±inf/NaN where the kernel's do (never raise).
    """
    return float(FUNCTIONS[name].scalar(*values))


# Up to this many oscillators the coupling is the dense N × 2N product; above it the
# uniform part plus a CSR remainder (see network_arrays), unless the remainder keeps more
# than half of the dense entries (an index per entry makes CSR slower than dense there).
# Measured with `python -m benchmarks.network_scaling --threshold` (global coupling,
# medians of 7, one run): sparse/dense = 1.06-1.30 at N = 2, 1.12 at N = 4, 0.81-0.90 at
# N = 8, 0.53 at N = 16, 0.22-0.33 at N = 32. Dense up to 4 also keeps the paper's pair
# bit for bit what it was.
DENSE_MAX_SIZE = 4


@dataclass(frozen=True, slots=True)
class NetworkArrays:
    """The network as the kernel reads it (the arguments after the budget, in order)."""

    size: int
    linear: np.ndarray
    alpha: np.ndarray
    alpha_beta: np.ndarray
    actuator: np.ndarray
    sparse: bool
    row_ptr: np.ndarray
    col_idx: np.ndarray
    values: np.ndarray
    uniform: np.ndarray
    sensor_ptr: np.ndarray
    sensor_idx: np.ndarray
    sensor_w: np.ndarray

    def arguments(self) -> tuple:
        return (self.size, self.linear, self.alpha, self.alpha_beta, self.actuator, self.sparse, self.row_ptr,
                self.col_idx, self.values, self.uniform, self.sensor_ptr, self.sensor_idx, self.sensor_w)

    @property
    def nonzeros(self) -> int:
        """Coupling entries the kernel multiplies per right-hand side."""
        return int(self.linear.size if not self.sparse else self.values.size)


def _uniform_part(block: np.ndarray) -> float:
    """The most common off-diagonal value of a square block (0 if there is no majority).

    Global coupling is that value everywhere off the diagonal, hierarchical coupling
    mostly: taking it out as ``value · Σ_j y_j`` leaves a remainder that is sparse.
    """
    size = len(block)
    if size < 3:
        return 0.0
    off = block[~np.eye(size, dtype=bool)]
    values, counts = np.unique(off, return_counts=True)
    best = int(np.argmax(counts))
    return float(values[best]) if counts[best] * 2 > off.size else 0.0


def network_arrays(network: OscillatorNetwork, sensors: Sequence[str], *, dense_max_size: int = DENSE_MAX_SIZE
                   ) -> NetworkArrays:
    """Arrays for the kernel: the coupling as a dense product (N <= ``dense_max_size``, or a
    remainder that is not sparse) or as uniform part + CSR remainder, and the mean-field
    sensors as CSR read-out rows."""
    coefficients = vector_field_coefficients(network)
    size = network.size
    readout = sensor_readout(sensors, network)
    linear = coefficients.linear
    uniform = np.array([_uniform_part(linear[:, :size]), _uniform_part(linear[:, size:])])
    remainder = linear - np.repeat(uniform, size)[None, :]
    rows, cols = np.nonzero(remainder)
    sparse = size > dense_max_size and 2 * len(rows) <= linear.size
    if sparse:
        row_ptr = np.searchsorted(rows, np.arange(size + 1)).astype(np.int64)
        col_idx = cols.astype(np.int64)
        values = remainder[rows, cols].copy()
        linear = np.zeros((0, 0))
        linear.setflags(write=False)  # the same array type as the dense product's (one compilation)
    else:
        uniform = np.zeros(2)
        row_ptr = np.zeros(size + 1, dtype=np.int64)
        col_idx = np.zeros(0, dtype=np.int64)
        values = np.zeros(0)
    return NetworkArrays(
        size=size, linear=linear, alpha=coefficients.alpha, alpha_beta=coefficients.alpha_beta,
        actuator=coefficients.actuator, sparse=sparse, row_ptr=row_ptr, col_idx=col_idx, values=values,
        uniform=uniform, sensor_ptr=np.ascontiguousarray(readout.pointers),
        sensor_idx=np.ascontiguousarray(readout.indices), sensor_w=np.ascontiguousarray(readout.weights),
    )


def kernel_version(arrays: NetworkArrays) -> int | None:
    """The ``pair`` argument of :func:`workers.kernel.integrate` for a network: ``kernel.PAIR``
    (the version with constant sizes) for two densely coupled oscillators, else None."""
    return kernel.PAIR if arrays.size == kernel.PAIR and not arrays.sparse else None


def compile_program(law: ControlLaw, sensor_positions: Mapping[str, int], state_size: int | None = None) -> Program:
    """Translate a law's tokens into a kernel program (no code generation, no eval).

    Subtrees without sensors (``exp(exp(k) + cos(k))``) are folded into one constant,
    so the kernel does not recompute them at every right-hand-side call. Positions at or
    beyond ``state_size`` (2N) are mean-field readings (``SensorReadout.positions``).
    """
    values = law.constant_values
    constants: list[float] = []
    # per subtree, in reversed prefix order: (its value if constant else None, its ops, its args)
    stack: list[tuple[float | None, list[int], list[int]]] = []
    for token in reversed(law.tokens):
        if isinstance(token, float):
            stack.append((token, [], []))
        elif token in values:
            stack.append((values[token], [], []))
        elif token in FUNCTIONS:
            children = [stack.pop() for _ in range(FUNCTIONS[token].arity)]  # first operand first
            if all(value is not None for value, _, _ in children):
                stack.append((_fold(token, [value for value, _, _ in children]), [], []))
                continue
            ops: list[int] = []
            args: list[int] = []
            for value, child_ops, child_args in reversed(children):  # the first operand ends on top
                if value is not None:
                    child_ops, child_args = [kernel.OP_CONST], [len(constants)]
                    constants.append(value)
                ops += child_ops
                args += child_args
            stack.append((None, ops + [kernel.OPCODES[token]], args + [0]))
        else:
            position = sensor_positions[token]
            if state_size is not None and position >= state_size:
                stack.append((None, [kernel.OP_READING], [position - state_size]))
            else:
                stack.append((None, [kernel.OP_SENSOR], [position]))
    ((value, ops, args),) = stack
    if value is not None:  # a constant law
        ops, args = [kernel.OP_CONST], [len(constants)]
        constants.append(value)
    return Program(
        ops=np.array(ops, dtype=np.int64),
        args=np.array(args, dtype=np.int64),
        constants=np.array(constants, dtype=np.float64),
    )


# --- the kernel's edge ---------------------------------------------------------------------
# The compiled kernel indexes its arrays without bounds checks (numba's default): an array
# shorter than the network says, an index past the state, or a program that pops more than
# it pushed would read and write past the buffers. Every call goes through these plain
# checks first (not ``assert``: they must hold under ``python -O`` too), so that memory
# safety never depends on who built the problem. They cost microseconds per call.


class KernelInputError(CrystalboxError, ValueError):
    """An argument of the compiled kernel has the wrong type, dtype, shape or index range."""


# Stack effect of each opcode as the kernel runs it: a leaf pushes, a unary case reads the
# top, any other case pops two and pushes one (workers.kernel.dispatch_source).
_OPERANDS = np.full(1 + max([kernel.OP_SENSOR, kernel.OP_CONST, kernel.OP_READING]
                            + [f.opcode for f in FUNCTIONS.values()]), -1, dtype=np.int64)
_OPERANDS[[kernel.OP_SENSOR, kernel.OP_CONST, kernel.OP_READING]] = 0
for _function in FUNCTIONS.values():
    _OPERANDS[_function.opcode] = 1 if _function.arity == 1 else 2
del _function
_OPERANDS.setflags(write=False)
_INT64_MAX = 2**63 - 1


def _require(condition: object, message: str) -> None:
    if not condition:
        raise KernelInputError(message)


def _check_array(value: object, name: str, dtype: type, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as the kernel needs it: a numpy array of ``dtype`` and ``shape`` (None: any length)."""
    _require(isinstance(value, np.ndarray), f"kernel argument {name} must be a numpy array, got {type(value).__name__}")
    _require(value.dtype == dtype, f"kernel argument {name} must be {np.dtype(dtype)}, got {value.dtype}")
    _require(value.ndim == len(shape) and all(want is None or got == want for got, want in zip(value.shape, shape)),
             f"kernel argument {name} must have shape {shape}, got {value.shape}")
    return value


def _check_indices(values: np.ndarray, name: str, upper: int) -> None:
    _require(values.size == 0 or (int(values.min()) >= 0 and int(values.max()) < upper),
             f"kernel argument {name} holds an index outside [0, {upper})")


def _check_pointers(pointers: np.ndarray, name: str, rows: int, total: int) -> None:
    """CSR row pointers: ``rows + 1`` of them, from 0, non-decreasing, ending at ``total``."""
    _check_array(pointers, name, np.int64, (rows + 1,))
    _require(pointers[0] == 0 and pointers[-1] == total and bool(np.all(np.diff(pointers) >= 0)),
             f"kernel argument {name} must rise from 0 to {total}")


def _check_scalar(value: object, name: str, kind: type) -> None:
    if kind is bool:
        _require(isinstance(value, (bool, np.bool_)), f"kernel argument {name} must be a boolean")
    elif kind is int:
        _require(isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
                 and 0 <= value <= _INT64_MAX, f"kernel argument {name} must be an integer in [0, 2^63)")
    else:
        _require(isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(value, (bool, np.bool_)),
                 f"kernel argument {name} must be a number")


def _check_common(y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
                  n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                  sensor_ptr, sensor_idx, sensor_w) -> int:
    """The arguments that :func:`kernel.integrate` and :func:`kernel.evaluate_batch` share; the reading count."""
    _check_scalar(n, "n", int)
    _require(n >= 1, "kernel argument n must be >= 1")
    dim = 2 * n
    _check_array(y0, "y0", np.float64, (dim,))
    _check_array(t_samples, "t_samples", np.float64, (None,))
    _require(t_samples.shape[0] >= 2, "kernel argument t_samples must hold at least 2 sample times")
    for name, value in (("rtol", rtol), ("atol", atol), ("min_step", min_step), ("max_abs_state", max_abs_state)):
        _check_scalar(value, name, float)
    _check_scalar(max_steps, "max_steps", int)
    _check_scalar(sparse, "sparse", bool)
    if not sparse:  # the sparse form does not read the dense matrix
        _check_array(linear, "linear", np.float64, (n, dim))
    for name, value in (("alpha", alpha), ("alpha_beta", alpha_beta), ("actuator", actuator)):
        _check_array(value, name, np.float64, (n,))
    _check_array(uniform, "uniform", np.float64, (2,))
    _check_array(col_idx, "col_idx", np.int64, (None,))
    _check_array(values, "values", np.float64, (col_idx.shape[0],))
    _check_pointers(row_ptr, "row_ptr", n, col_idx.shape[0])
    _check_indices(col_idx, "col_idx", dim)
    _check_array(sensor_idx, "sensor_idx", np.int64, (None,))
    _check_array(sensor_w, "sensor_w", np.float64, (sensor_idx.shape[0],))
    _check_array(sensor_ptr, "sensor_ptr", np.int64, (None,))
    _require(sensor_ptr.shape[0] >= 1, "kernel argument sensor_ptr must hold at least one pointer")
    _check_pointers(sensor_ptr, "sensor_ptr", sensor_ptr.shape[0] - 1, sensor_idx.shape[0])
    _check_indices(sensor_idx, "sensor_idx", dim)
    return sensor_ptr.shape[0] - 1


def _check_programs(ops, args, program_offsets, constants, constant_offsets, dim: int, readings: int) -> None:
    """Every program well formed: known opcodes, never popping an empty stack, one value left, indices in range."""
    _check_array(ops, "ops", np.int64, (None,))
    _check_array(args, "args", np.int64, (ops.shape[0],))
    _check_array(program_offsets, "program_offsets", np.int64, (None,))
    count = program_offsets.shape[0] - 1
    _require(count >= 0, "kernel argument program_offsets must hold at least one offset")
    _check_pointers(program_offsets, "program_offsets", count, ops.shape[0])
    _check_array(constants, "constants", np.float64, (None,))
    _check_pointers(constant_offsets, "constant_offsets", count, constants.shape[0])
    if count == 0:
        return
    lengths = np.diff(program_offsets)
    _require(bool(np.all(lengths >= 1)), "kernel argument ops holds an empty program")
    _require(int(ops.min()) >= 0 and int(ops.max()) < _OPERANDS.shape[0] and bool(np.all(_OPERANDS[ops] >= 0)),
             "kernel argument ops holds an unknown opcode")
    operands = _OPERANDS[ops]
    change = 1 - operands  # a leaf pushes one value; an operation pops its operands and pushes one
    after = np.cumsum(change)
    starts = program_offsets[:-1]
    base = np.where(starts > 0, after[np.maximum(starts - 1, 0)], 0)
    owner = np.repeat(np.arange(count), lengths)
    depth_after = after - base[owner]
    _require(bool(np.all(depth_after - change >= operands)), "kernel argument ops: a program pops an empty stack")
    _require(bool(np.all(depth_after[program_offsets[1:] - 1] == 1)),
             "kernel argument ops: a program does not leave exactly one value")
    sensors = ops == kernel.OP_SENSOR
    _check_indices(args[sensors], "args (sensor)", dim)
    _check_indices(args[ops == kernel.OP_READING], "args (reading)", readings)
    constant = ops == kernel.OP_CONST
    available = np.diff(constant_offsets)[owner[constant]]
    _require(bool(np.all((args[constant] >= 0) & (args[constant] < available))),
             "kernel argument args (constant) indexes past its program's constants")


def check_evaluate_batch(y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
                         n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                         sensor_ptr, sensor_idx, sensor_w,
                         ops, args, program_offsets, constants, constant_offsets,
                         robust, transient_start, amplitude_threshold, window_start,
                         status, steps, rhs_calls, omega, amplitude,
                         positions, work, stack, readings, pair) -> None:
    """Check the arguments of :func:`workers.kernel.evaluate_batch`, in its order, before it runs.

    Raises
    ------
    KernelInputError
        Naming the first argument whose type, dtype, shape or indices would let the
        kernel read or write outside an array.
    """
    readings_count = _check_common(y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
                                   n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                                   sensor_ptr, sensor_idx, sensor_w)
    _check_programs(ops, args, program_offsets, constants, constant_offsets, 2 * n, readings_count)
    count = program_offsets.shape[0] - 1
    n_samples = t_samples.shape[0]
    _check_scalar(robust, "robust", bool)
    _check_scalar(amplitude_threshold, "amplitude_threshold", float)
    for name, value in (("transient_start", transient_start), ("window_start", window_start)):
        _check_scalar(value, name, int)
        _require(value < n_samples, f"kernel argument {name} must be < n_samples = {n_samples}, got {value}")
    for name, value in (("status", status), ("steps", steps), ("rhs_calls", rhs_calls)):
        _check_array(value, name, np.int64, (count,))
    for name, value in (("omega", omega), ("amplitude", amplitude)):
        _check_array(value, name, np.float64, (count, n))
    _check_array(positions, "positions", np.float64, (n_samples, n))
    longest = int(np.max(np.diff(program_offsets))) if count else 1
    _check_scratch(n, sparse, longest, readings_count, work, stack, readings, pair)


def _check_scratch(n, sparse, longest: int, readings_count: int, work, stack, readings, pair) -> None:
    """Scratch space big enough for the kernel, and ``pair`` only where the pair version applies."""
    _check_array(work, "work", np.float64, (kernel.WORK_ROWS, 2 * n))
    _check_array(stack, "stack", np.float64, (None,))
    _require(stack.shape[0] >= longest, f"kernel argument stack must hold {longest} values (the longest program)")
    _check_array(readings, "readings", np.float64, (None,))
    _require(readings.shape[0] >= max(readings_count, 1),
             f"kernel argument readings must hold {max(readings_count, 1)} values")
    _require(pair is None or (type(pair) in (int, np.int64) and pair == kernel.PAIR and n == kernel.PAIR
                              and not sparse),
             f"kernel argument pair must be None, or {kernel.PAIR} for {kernel.PAIR} oscillators coupled densely")


def check_integrate(y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
                    n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                    sensor_ptr, sensor_idx, sensor_w, ops, args, constants, positions,
                    work, stack, readings, pair) -> None:
    """Check the arguments of :func:`workers.kernel.integrate`, in its order, before it runs.

    Raises
    ------
    KernelInputError
        As :func:`check_evaluate_batch`.
    """
    readings_count = _check_common(y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
                                   n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
                                   sensor_ptr, sensor_idx, sensor_w)
    _check_array(ops, "ops", np.int64, (None,))
    _check_array(constants, "constants", np.float64, (None,))
    _check_programs(ops, args, np.array([0, ops.shape[0]], dtype=np.int64), constants,
                    np.array([0, constants.shape[0]], dtype=np.int64), 2 * n, readings_count)
    _check_array(positions, "positions", np.float64, (t_samples.shape[0], None))
    _require(1 <= positions.shape[1] <= 2 * n, f"kernel argument positions must have 1 to {2 * n} columns")
    _check_scratch(n, sparse, ops.shape[0], readings_count, work, stack, readings, pair)


class FastEvaluator:
    """Scores laws on one problem with the compiled kernel.

    Parameters
    ----------
    problem
        The problem; its ``kernel`` settings give the tolerances, its ``simulation``
        settings the window, samples and work budget.
    flag_quenching
        Compare amplitudes with the uncontrolled system's (integrated once, here).
    dense_max_size
        Networks up to this size use the dense coupling product, larger ones the sparse
        form (:func:`network_arrays`); tests and benchmarks set it to compare the two.
    pair_version
        Two densely coupled oscillators run the kernel's version with constant sizes
        (``pair`` of :func:`workers.kernel.integrate`); False runs the general one, for
        tests and benchmarks that compare the two.
    """

    def __init__(self, problem: Problem, *, flag_quenching: bool = True, dense_max_size: int = DENSE_MAX_SIZE,
                 pair_version: bool = True) -> None:
        self.problem = problem
        network = problem.network
        self.arrays = network_arrays(network, problem.primitives.sensors, dense_max_size=dense_max_size)
        self._network_arrays = self.arrays.arguments()
        simulation = problem.simulation
        self._t_samples = simulation.sample_times()
        self._y0 = network.initial_state()
        self._budget = (
            problem.kernel.rtol, problem.kernel.atol, simulation.max_steps, simulation.min_step,
            simulation.max_abs_state,
        )
        measure = problem.measure
        n_samples = simulation.n_samples
        self._measure = (
            measure.kind is FrequencyMeasure.ROBUST,
            transient_start(n_samples, measure.transient_fraction),
            measure.amplitude_threshold,
            amplitude_window_start(n_samples, measure.amplitude_window_fraction),
        )
        self._positions = sensor_readout(problem.primitives.sensors, network).positions
        self._state_size = 2 * network.size
        self._pair = kernel_version(self.arrays) if pair_version else None
        self._uncontrolled: np.ndarray | None = None
        if flag_quenching:
            (reference,) = self._run([compile_program(UNCONTROLLED, self._positions, self._state_size)])
            if reference[0] == kernel.SUCCESS:
                self._uncontrolled = reference[4]
            else:
                logger.warning("the uncontrolled system fails (%s): no quenching flags", STATUS_BY_CODE[reference[0]])

    @property
    def uncontrolled_amplitude(self) -> np.ndarray | None:
        return self._uncontrolled

    def _run(self, programs: Sequence[Program]) -> list[tuple[int, int, int, np.ndarray, np.ndarray]]:
        count = len(programs)
        size = self.problem.network.size
        program_offsets = np.zeros(count + 1, dtype=np.int64)
        constant_offsets = np.zeros(count + 1, dtype=np.int64)
        program_offsets[1:] = np.cumsum([len(p.ops) for p in programs])
        constant_offsets[1:] = np.cumsum([len(p.constants) for p in programs])
        ops = np.concatenate([p.ops for p in programs]) if count else np.empty(0, np.int64)
        args = np.concatenate([p.args for p in programs]) if count else np.empty(0, np.int64)
        constants = np.concatenate([p.constants for p in programs] + [np.empty(0)])
        status = np.empty(count, dtype=np.int64)
        steps = np.empty(count, dtype=np.int64)
        rhs_calls = np.empty(count, dtype=np.int64)
        omega = np.empty((count, size))
        amplitude = np.empty((count, size))
        longest = max([len(p.ops) for p in programs], default=1)
        arguments = (
            self._y0, self._t_samples, *self._budget, *self._network_arrays,
            ops, args, program_offsets, constants, constant_offsets, *self._measure,
            status, steps, rhs_calls, omega, amplitude,
            np.empty((len(self._t_samples), size)), *self._scratch(longest),
        )
        check_evaluate_batch(*arguments)
        kernel.evaluate_batch(*arguments)
        return [(int(status[b]), int(steps[b]), int(rhs_calls[b]), omega[b], amplitude[b]) for b in range(count)]

    def _scratch(self, longest_program: int) -> tuple:
        """The kernel's scratch arguments ``work, stack, readings, pair``: fresh per call,
        so that calls from several threads do not share them."""
        readings = max(self.arrays.sensor_ptr.shape[0] - 1, 1)
        return (np.empty((kernel.WORK_ROWS, self._state_size)), np.empty(max(longest_program, 1)),
                np.empty(readings), self._pair)

    def _score(self, law: ControlLaw, result: tuple) -> Evaluation:
        code, steps, rhs_calls, omega, amplitude = result
        return score_measurements(
            self.problem, law, STATUS_BY_CODE[code], omega, amplitude, self._uncontrolled,
            steps=steps, rhs_calls=rhs_calls,
        )

    def evaluate(self, law: ControlLaw) -> Evaluation:
        """Score one law."""
        return self.evaluate_many([law])[0]

    def evaluate_many(self, laws: Sequence[ControlLaw]) -> list[Evaluation]:
        """Score many laws in one kernel call.

        A problem with trajectory costs (Kuramoto r, effort) is integrated law by law
        with the whole state sampled, then scored as the reference scores its samples
        (:func:`crystalbox.evaluation.score_trajectory`).
        """
        if self.problem.objectives.needs_trajectory:
            return [score_trajectory(self.problem, law, self.trajectory(law), self._uncontrolled) for law in laws]
        results = self._run([compile_program(law, self._positions, self._state_size) for law in laws])
        return [self._score(law, result) for law, result in zip(laws, results, strict=True)]

    def trajectory(self, law: ControlLaw) -> Trajectory:
        """The state (x, ẋ) of one law at the problem's sample times, from the kernel's dense output.

        The same integration as :meth:`evaluate` (the x columns are the very samples its
        measures read), with ẋ interpolated by the same Dormand–Prince dense output.

        Returns
        -------
        crystalbox.simulation.Trajectory
            ``states`` (n_samples, 2N) as the reference's; after a failure the samples
            not reached are NaN, and ``t_reached`` is the last sample time reached (the
            kernel does not report the exact time of the failing step).
        """
        return self._trajectory_of(compile_program(law, self._positions, self._state_size))

    def _trajectory_of(self, program: Program) -> Trajectory:
        size = self.problem.network.size
        states = np.empty((len(self._t_samples), 2 * size))
        arguments = (self._y0, self._t_samples, *self._budget, *self._network_arrays,
                     program.ops, program.args, program.constants, states, *self._scratch(len(program.ops)))
        check_integrate(*arguments)
        code, steps, rhs_calls = kernel.integrate(*arguments)
        status = STATUS_BY_CODE[code]
        finite = np.all(np.isfinite(states), axis=1)
        if status.ok and not finite.all():  # as the reference: a non-finite sample is a failure
            status = IntegrationStatus.NON_FINITE
        reached = int(np.argmin(finite)) - 1 if not finite.all() else len(finite) - 1
        states.setflags(write=False)
        return Trajectory(t=self._t_samples.copy(), states=states, status=status,
                          t_reached=float(self._t_samples[max(reached, 0)]), steps=int(steps),
                          rhs_calls=int(rhs_calls))

    def evaluate_constants(self, law: ControlLaw, values: Sequence[Mapping[str, float]]) -> list[Evaluation]:
        """Score one law at many constant values (for the constant optimiser), in one call."""
        variants = [law.with_constants(assignment) for assignment in values]
        return self.evaluate_many(variants)


def fast_trajectory(problem: Problem) -> Callable[[ControlLaw], Trajectory]:
    """``law -> Trajectory`` with the compiled kernel (for ``coordinator.run(trajectory=...)``).

    Loads the kernel (from numba's cache) before it returns, so that a caller preparing it
    in the background pays for that there. The function returned is thread-safe (the
    kernel releases the GIL), so several trajectories can be computed at once.
    """
    warm_up(problem)
    return FastEvaluator(problem, flag_quenching=False).trajectory


def _tiny_problem_evaluator(size: int) -> FastEvaluator:
    """A problem of ``size`` uncoupled oscillators over one time unit: what compiles a kernel version quickly."""
    network = OscillatorNetwork(
        omega=(1.0,) * size, alpha=(0.1,) * size, beta=(1.0,) * size, c1=0.0, c2=0.0,
        kappa=((0.0,) * size,) * size, epsilon=((0.0,) * size,) * size,
        actuator=(1.0,) * size, x_initial=(1.0,) * size, xdot_initial=(0.0,) * size,
    )
    tiny = Problem(
        name="warm-up", network=network, primitives=Primitives(sensors=("xdot0",)),
        simulation=SimulationSettings(t_end=1.0, n_samples=3),
    )
    return FastEvaluator(tiny, flag_quenching=False)


def warm_up(problem: Problem | None = None) -> float:
    """Compile the kernel, or load it from numba's cache, and return the seconds it took.

    Workers call this at start so that the first candidate does not pay for compilation.
    With a problem, only the kernel version it runs (:func:`kernel_version`); without one
    (a worker, which learns its problems from requests), both versions.
    """
    started = time.perf_counter()
    if problem is None:
        sizes = [1, kernel.PAIR]
    else:
        pair = kernel_version(network_arrays(problem.network, problem.primitives.sensors)) is not None
        sizes = [kernel.PAIR if pair else 1]
    for size in sizes:
        evaluator = _tiny_problem_evaluator(size)
        evaluator.evaluate(UNCONTROLLED)
        evaluator.trajectory(UNCONTROLLED)
    elapsed = time.perf_counter() - started
    logger.info("evaluation kernel ready in %.2f s", elapsed)
    return elapsed
