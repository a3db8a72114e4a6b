"""The compiled evaluation kernel: Dormand–Prince 5(4) with an interpreted control law.

One numba compilation serves every candidate and every network of the model's family:
the control law is not compiled, it is a small stack program (opcodes, arguments and a
constant table) that the right-hand side interprets at each call, and the network comes
in as arrays (N oscillators, any coupling).

Control law
    :func:`control_value` switches on the opcodes of the primitive registry
    (:data:`crystalbox.primitives.FUNCTIONS`, each entry's ``opcode`` and ``kernel``
    expression). Its source is generated from the registry and kept in this file, between
    the markers below, rather than ``exec``-ed at import: numba caches a function by its
    file, and the callers that inline it (:func:`integrate`) would keep stale machine code
    from their cache if a primitive changed elsewhere. Importing this module checks that
    the generated block matches the registry; after changing a primitive, run
    ``python workers/kernel.py --write``.

Integrator
    Dormand & Prince, "A family of embedded Runge–Kutta formulae", J. Comp. Appl. Math.
    6 (1980): order 5 with an embedded order-4 error estimate, FSAL, seven stages of
    which six are new per step. Step-size control is scipy's ``RK45`` exactly (RMS
    error norm scaled by ``atol + max(|y|, |y_new|) rtol``, safety 0.9, factors in
    [0.2, 10], no growth right after a rejection, Hairer's initial step). Samples come
    from Shampine's quartic dense output (Math. Comp. 46, 1986), as scipy's.
Networks
    The coupling is either the dense N × 2N product (small N) or, for large N, a uniform
    part ``a_x Σ x + a_v Σ ẋ`` shared by every row plus a CSR remainder: global coupling
    costs O(N) per call instead of O(N²), sparse topologies O(N + nnz)
    (``workers.fast.network_arrays`` chooses). Mean-field sensors (``X``, ``Xdot_c0``)
    are CSR read-outs of the state computed once per call (``OP_READING``).
Measurement
    The frequency measures and amplitudes of :mod:`crystalbox.frequency`, computed on
    the samples inside the kernel; only the numbers leave it.
Speed
    The hot loop does no reference counting: the kernel is compiled without numba's
    runtime (``_nrt=False``) and works on scratch arrays that the caller allocates
    (with the runtime, every inlined right-hand side paid an atomic increment and
    decrement per array argument: 60 % of the time). The right-hand side is inlined at
    two call sites only (numba types inlined copies with the whole function, and each
    copy cost seconds of compilation). The two-oscillator dense case has a version of
    its own with constant sizes (``pair``). The law interpreter keeps the top of its
    stack in a register. ``benchmarks/evaluator.py`` prints the cost of each part and
    the ratio to a hand-written C build of the same computation.
Failure
    Integer status codes, mapped onto :class:`crystalbox.IntegrationStatus` by
    ``workers.fast.STATUS_BY_CODE``: a non-finite state or control, a state beyond the
    bound, a step size below the minimum, or a step count (or pace) beyond the budget.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
from numba import njit

from crystalbox.primitives import FUNCTIONS, KERNEL_LEAF_OPCODES

# --- opcodes of the control-law program, evaluated in reversed prefix order -------------
OP_SENSOR = 0  # push state[arg]
OP_CONST = 1  # push constants[arg]
OP_READING = 9  # push readings[arg], a mean-field sensor computed once per right-hand side
if {OP_SENSOR, OP_CONST, OP_READING} != KERNEL_LEAF_OPCODES:
    raise RuntimeError("the kernel's leaf opcodes differ from crystalbox.primitives.KERNEL_LEAF_OPCODES")

OPCODES = {function.name: function.opcode for function in FUNCTIONS.values()}
"""Function opcodes by primitive name, from the registry."""

# Names for the paper's primitives, for readers of programs (benchmarks/lockstep.py).
OP_ADD, OP_SUB, OP_MUL, OP_NEG, OP_SIN, OP_COS, OP_EXP = (
    OPCODES[name] for name in ("add", "sub", "mul", "neg", "sin", "cos", "exp")
)

# --- status codes --------------------------------------------------------------------
SUCCESS = 0
NON_FINITE = 1
STATE_BOUND = 2
MAX_STEPS = 3
STEP_COLLAPSE = 4

PACE_CHECK = 1000  # as the reference: steps between checks of the projected step count

# Every compiled function: cached on disk, GIL released, IEEE semantics except that a*b + c
# may be fused, and no numba runtime (see "Speed" above): nothing here allocates, the
# callers pass the scratch arrays.
_NO_RUNTIME = dict(cache=True, nogil=True, error_model="numpy", fastmath={"contract"}, _nrt=False)

# --- Dormand–Prince 5(4) tableau -------------------------------------------------------
# (The stage times c_i are not needed: the controlled network is autonomous.)
_A = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0],
        [1 / 5, 0.0, 0.0, 0.0, 0.0],
        [3 / 40, 9 / 40, 0.0, 0.0, 0.0],
        [44 / 45, -56 / 15, 32 / 9, 0.0, 0.0],
        [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0.0],
        [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656],
    ]
)
_B = np.array([35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
_E = np.array([-71 / 57600, 0.0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
# Dense output: y(t_old + x h) = y_old + h Σ_i K_i Σ_p P[i, p] x^(p+1)
_P = np.array(
    [
        [1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
        [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
        [0.0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
        [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
        [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
    ]
)
for _table in (_A, _B, _E, _P):
    _table.setflags(write=False)


# --- begin of code generated from crystalbox.primitives.FUNCTIONS by `python workers/kernel.py --write` ---
@njit(**_NO_RUNTIME, inline="always")
def control_value(ops, args, constants, y, readings, stack):
    """Run a control-law program on the state ``y`` and the sensor ``readings``; ``stack`` is scratch space
    as long as the program (its entry 0 receives the meaningless value below the first leaf)."""
    top = -1
    acc = 0.0
    for i in range(ops.shape[0]):
        op = ops[i]
        if op == OP_SENSOR:
            top += 1
            stack[top] = acc
            acc = y[args[i]]
        elif op == OP_CONST:
            top += 1
            stack[top] = acc
            acc = constants[args[i]]
        elif op == OP_READING:
            top += 1
            stack[top] = acc
            acc = readings[args[i]]
        elif op == 2:  # add
            a = acc
            b = stack[top]
            top -= 1
            acc = a + b
        elif op == 3:  # sub
            a = acc
            b = stack[top]
            top -= 1
            acc = a - b
        elif op == 4:  # mul
            a = acc
            b = stack[top]
            top -= 1
            acc = a * b
        elif op == 5:  # neg
            a = acc
            acc = -a
        elif op == 6:  # sin
            a = acc
            acc = math.sin(a)
        elif op == 7:  # cos
            a = acc
            acc = math.cos(a)
        elif op == 8:  # exp
            a = acc
            acc = math.exp(a)
        elif op == 10:  # tanh
            a = acc
            acc = math.tanh(a)
        elif op == 11:  # pdiv
            a = acc
            b = stack[top]
            top -= 1
            acc = 1.0 if abs(b) < 1e-06 else a / b
        else:
            return math.nan
    return acc
# --- end of generated code ---


@njit(**_NO_RUNTIME, inline="always")
def _rhs(y, out, n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
         sensor_ptr, sensor_idx, sensor_w, readings, ops, args, constants, stack):
    """Controlled vector field into ``out``; returns False if the control is non-finite.

    Coupling: ``sparse`` False is the dense product ``linear @ y`` (N × 2N); True is
    ``uniform[0] Σ x + uniform[1] Σ ẋ`` added to every row plus the CSR remainder
    (``row_ptr``, ``col_idx``, ``values``), O(N + nnz) instead of O(N²). Mean-field
    sensors are the CSR read-out ``sensor_*`` into ``readings``, before the law runs.

    A non-finite state is caught once per step through the error norm (see
    :func:`integrate`): checking every stage input cost a third of the kernel's time.
    """
    for r in range(sensor_ptr.shape[0] - 1):
        total = 0.0
        for k in range(sensor_ptr[r], sensor_ptr[r + 1]):
            total += sensor_w[k] * y[sensor_idx[k]]
        readings[r] = total
    u = control_value(ops, args, constants, y, readings, stack)
    if not u - u == 0.0:  # NaN or ±inf; cheaper than math.isfinite here
        return False
    if sparse:
        sum_x = 0.0
        sum_v = 0.0
        for i in range(n):
            sum_x += y[i]
            sum_v += y[n + i]
        shared = uniform[0] * sum_x + uniform[1] * sum_v
        for i in range(n):
            x = y[i]
            v = y[n + i]
            acc = (alpha[i] - alpha_beta[i] * x * x) * v + actuator[i] * u + shared
            for k in range(row_ptr[i], row_ptr[i + 1]):
                acc += values[k] * y[col_idx[k]]
            out[i] = v
            out[n + i] = acc
        return True
    for i in range(n):
        x = y[i]
        v = y[n + i]
        acc = (alpha[i] - alpha_beta[i] * x * x) * v + actuator[i] * u
        for j in range(2 * n):
            acc += linear[i, j] * y[j]
        out[i] = v
        out[n + i] = acc
    return True


@njit(**_NO_RUNTIME, inline="always")
def _ulp_above(t):
    """Distance from |t| to the next larger double, ``nextafter(|t|, inf) - |t|``, for normal t
    (for subnormal t the ldexp underflows to 0: only its use below, a bound, matters there)."""
    if t == 0.0:
        return 5e-324
    _, exponent = math.frexp(abs(t))
    return math.ldexp(1.0, exponent - 53)


@njit(**_NO_RUNTIME, inline="always")
def _below_smallest_step(h_abs, t):
    """``h_abs < 10 ulp(t)``, scipy's smallest step at t, without computing ulp(t) when h_abs
    is above the bound 10 (|t| 2^-52 + 2^-1074) >= 10 ulp(t): the exact value costs a frexp
    and an ldexp, a tenth of a step's time, and is almost never needed."""
    if h_abs >= 10.0 * (abs(t) * 2.220446049250313e-16 + 5e-324):
        return False
    return h_abs < 10 * _ulp_above(t)


@njit(**_NO_RUNTIME, inline="always")
def _rms(values, scale):
    total = 0.0
    for i in range(values.shape[0]):
        r = values[i] / scale[i]
        total += r * r
    return math.sqrt(total / values.shape[0])


# Tableau entries by name, so the stages below read as the method's definition.
_A21 = _A[1, 0]
_A31, _A32 = _A[2, 0], _A[2, 1]
_A41, _A42, _A43 = _A[3, 0], _A[3, 1], _A[3, 2]
_A51, _A52, _A53, _A54 = _A[4, 0], _A[4, 1], _A[4, 2], _A[4, 3]
_A61, _A62, _A63, _A64, _A65 = _A[5, 0], _A[5, 1], _A[5, 2], _A[5, 3], _A[5, 4]
_B1, _B3, _B4, _B5, _B6 = _B[0], _B[2], _B[3], _B[4], _B[5]
_E1, _E3, _E4, _E5, _E6, _E7 = _E[0], _E[2], _E[3], _E[4], _E[5], _E[6]
_P10, _P11, _P12, _P13 = _P[0]  # (row 1, for K2, is zero)
_P30, _P31, _P32, _P33 = _P[2]
_P40, _P41, _P42, _P43 = _P[3]
_P50, _P51, _P52, _P53 = _P[4]
_P60, _P61, _P62, _P63 = _P[5]
_P70, _P71, _P72, _P73 = _P[6]


# Rows of the scratch array ``work`` (WORK_ROWS × 2N) of :func:`integrate`.
_K1, _K2, _K3, _K4, _K5, _K6, _K7, _Y, _STAGE, _ERROR, _SCALE = range(11)
WORK_ROWS = _SCALE + 1
PAIR = 2
"""The network size with a version of its own (``pair`` argument of :func:`integrate`)."""


@njit(**_NO_RUNTIME)
def integrate(
    y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
    n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
    sensor_ptr, sensor_idx, sensor_w, ops, args, constants, positions, work, stack, readings, pair,
):
    """Integrate one candidate; the samples of the state go into ``positions``.

    ``positions`` has shape (n_samples, m): its m columns receive the first m state
    components at the sample times, so m = N gives the positions x(t_k) the measures
    need and m = 2N the whole state (x, ẋ) for trajectories. The columns are computed
    independently from the same dense output, so the first N are the same bits either way.
    Scratch space, from the caller: ``work`` (WORK_ROWS × 2N), ``stack`` (as long as the
    program), ``readings`` (one per mean-field sensor, at least 1). ``pair`` is None for
    any network, or ``PAIR`` for two oscillators with the dense coupling: then numba
    compiles a second version in which the sizes are constants (unrolled loops, vector
    instructions; 10 % faster on -xdot0, docs/kernel-performance.md); each version is
    compiled when first used. Returns ``(status, steps, rhs_calls)``. Mirrors the
    reference's loop order: step, sample, bound check, end check, step budget and pace,
    minimum step.
    """
    if pair is None:
        size = n
        coupling_sparse = sparse
    else:  # numba prunes the branch that the argument's type rules out
        size = PAIR
        coupling_sparse = False
    dim = 2 * size
    stored = positions.shape[1]
    n_samples = t_samples.shape[0]
    t0 = t_samples[0]
    t_end = t_samples[n_samples - 1]
    span = t_end - t0
    k1 = work[_K1]
    k2 = work[_K2]
    k3 = work[_K3]
    k4 = work[_K4]
    k5 = work[_K5]
    k6 = work[_K6]
    k7 = work[_K7]
    y = work[_Y]
    y_new = work[_STAGE]  # the last stage's input is the new state
    stage = work[_STAGE]
    error = work[_ERROR]
    scale = work[_SCALE]
    for i in range(dim):
        y[i] = y0[i]
    for j in range(stored):
        positions[0, j] = y[j]
    for k in range(1, n_samples):
        for j in range(stored):
            positions[k, j] = math.nan
    # f(y0), then Hairer's initial step (scipy's select_initial_step, error estimator
    # order 4) from f(y0 + h0 f(y0)); one call site, as for the stages below
    d1 = 0.0
    h0 = 0.0
    rhs_calls = 0
    for probe in range(2):
        if probe == 0:
            for i in range(dim):
                stage[i] = y[i]
        else:
            for i in range(dim):
                scale[i] = atol + abs(y[i]) * rtol
            d0 = _rms(y, scale)
            d1 = _rms(k1, scale)
            h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
            h0 = min(h0, span)
            for i in range(dim):
                stage[i] = y[i] + h0 * k1[i]
        rhs_calls += 1
        if not _rhs(stage, work[_K1 + probe], size, linear, alpha, alpha_beta, actuator, coupling_sparse, row_ptr, col_idx,
                    values, uniform, sensor_ptr, sensor_idx, sensor_w, readings, ops, args, constants, stack):
            return NON_FINITE, 0, rhs_calls
    for i in range(dim):
        error[i] = k2[i] - k1[i]
    d2 = _rms(error, scale) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1 / 5)
    h_abs = min(100 * h0, h1, span)

    t = t0
    steps = 0
    next_sample = 1
    while True:
        if _below_smallest_step(h_abs, t):
            h_abs = 10 * _ulp_above(t)
        rejected = False
        while True:
            if _below_smallest_step(h_abs, t):
                return STEP_COLLAPSE, steps, rhs_calls
            t_new = t + h_abs
            if t_new > t_end:
                t_new = t_end
            h = t_new - t
            h_abs = abs(h)
            # Stages 2..7 through one call site: one inlined copy of the right-hand side
            # instead of six (numba types the inlined copies with the whole function, so
            # each copy cost seconds of compilation).
            ok = True
            for r in range(6):
                if r == 0:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_A21 * k1[i])
                elif r == 1:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_A31 * k1[i] + _A32 * k2[i])
                elif r == 2:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_A41 * k1[i] + _A42 * k2[i] + _A43 * k3[i])
                elif r == 3:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_A51 * k1[i] + _A52 * k2[i] + _A53 * k3[i] + _A54 * k4[i])
                elif r == 4:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_A61 * k1[i] + _A62 * k2[i] + _A63 * k3[i] + _A64 * k4[i] + _A65 * k5[i])
                else:
                    for i in range(dim):
                        stage[i] = y[i] + h * (_B1 * k1[i] + _B3 * k3[i] + _B4 * k4[i] + _B5 * k5[i] + _B6 * k6[i])
                if not _rhs(stage, work[r + 1], size, linear, alpha, alpha_beta, actuator, coupling_sparse, row_ptr, col_idx,
                            values, uniform, sensor_ptr, sensor_idx, sensor_w, readings, ops, args, constants, stack):
                    ok = False
                    break
            rhs_calls += 6
            if not ok:
                return NON_FINITE, steps, rhs_calls
            for i in range(dim):
                error[i] = h * (_E1 * k1[i] + _E3 * k3[i] + _E4 * k4[i] + _E5 * k5[i] + _E6 * k6[i] + _E7 * k7[i])
                scale[i] = atol + max(abs(y[i]), abs(y_new[i])) * rtol
            error_norm = _rms(error, scale)
            if not error_norm < math.inf:  # a stage left the floats (NaN compares False)
                return NON_FINITE, steps, rhs_calls
            if error_norm < 1:
                factor = 10.0 if error_norm == 0 else min(10.0, 0.9 * error_norm ** -0.2)
                if rejected:
                    factor = min(1.0, factor)
                h_abs *= factor
                break
            h_abs *= max(0.2, 0.9 * error_norm ** -0.2)
            rejected = True
        steps += 1
        # samples in (t, t_new] from the dense output
        while next_sample < n_samples and t_samples[next_sample] <= t_new:
            x = (t_samples[next_sample] - t) / h
            x2 = x * x
            x3 = x2 * x
            x4 = x2 * x2
            q1 = _P10 * x + _P11 * x2 + _P12 * x3 + _P13 * x4
            q3 = _P30 * x + _P31 * x2 + _P32 * x3 + _P33 * x4
            q4 = _P40 * x + _P41 * x2 + _P42 * x3 + _P43 * x4
            q5 = _P50 * x + _P51 * x2 + _P52 * x3 + _P53 * x4
            q6 = _P60 * x + _P61 * x2 + _P62 * x3 + _P63 * x4
            q7 = _P70 * x + _P71 * x2 + _P72 * x3 + _P73 * x4
            for j in range(stored):
                positions[next_sample, j] = y[j] + h * (
                    q1 * k1[j] + q3 * k3[j] + q4 * k4[j] + q5 * k5[j] + q6 * k6[j] + q7 * k7[j]
                )
            next_sample += 1
        for i in range(dim):
            y[i] = y_new[i]
            k1[i] = k7[i]  # first same as last
        t = t_new
        for i in range(dim):
            if abs(y[i]) > max_abs_state:
                return STATE_BOUND, steps, rhs_calls
        if t >= t_end:
            return SUCCESS, steps, rhs_calls
        if steps >= max_steps or (steps % PACE_CHECK == 0 and steps * span > max_steps * (t - t0)):
            return MAX_STEPS, steps, rhs_calls
        if abs(h) < min_step:
            return STEP_COLLAPSE, steps, rhs_calls


@njit(**_NO_RUNTIME)
def measure(t_samples, positions, robust, transient_start, amplitude_threshold, window_start, omega, amplitude):
    """Observed frequencies and amplitudes into ``omega`` and ``amplitude`` (see crystalbox.frequency)."""
    n_samples, n = positions.shape
    for j in range(n):
        low = math.inf
        high = -math.inf
        for k in range(window_start, n_samples):
            low = min(low, positions[k, j])
            high = max(high, positions[k, j])
        amplitude[j] = 0.5 * (high - low)
        start = transient_start if robust else 0
        mean = 0.0
        low = math.inf
        high = -math.inf
        for k in range(start, n_samples):
            mean += positions[k, j]
            low = min(low, positions[k, j])
            high = max(high, positions[k, j])
        mean /= n_samples - start
        if robust and 0.5 * (high - low) < amplitude_threshold:
            omega[j] = math.nan
            continue
        count = 0
        first = 0.0
        last = 0.0
        previous = positions[start, j] - mean
        for k in range(start + 1, n_samples):
            current = positions[k, j] - mean
            if (previous > 0.0) != (current > 0.0):
                if robust:
                    crossing = t_samples[k - 1] - previous * (t_samples[k] - t_samples[k - 1]) / (current - previous)
                    if count == 0:
                        first = crossing
                    last = crossing
                count += 1
            previous = current
        if not robust:
            omega[j] = math.pi * count / (t_samples[n_samples - 1] - t_samples[0])
        elif count >= 3:
            omega[j] = math.pi * (count - 1) / (last - first)
        else:
            omega[j] = math.nan


@njit(**_NO_RUNTIME)
def evaluate_batch(
    y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
    n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
    sensor_ptr, sensor_idx, sensor_w,
    ops, args, program_offsets, constants, constant_offsets,
    robust, transient_start, amplitude_threshold, window_start,
    status, steps, rhs_calls, omega, amplitude,
    positions, work, stack, readings, pair,
):
    """Integrate and measure candidates one after another, in one call.

    Candidate b's program is ``ops[program_offsets[b]:program_offsets[b + 1]]`` (and
    ``args``), its constants ``constants[constant_offsets[b]:constant_offsets[b + 1]]``.
    Results go into the per-candidate output arrays. Scratch space as for
    :func:`integrate`, with ``positions`` of shape (n_samples, N) and ``stack`` as long as
    the longest program.
    """
    for b in range(program_offsets.shape[0] - 1):
        p0, p1 = program_offsets[b], program_offsets[b + 1]
        c0, c1 = constant_offsets[b], constant_offsets[b + 1]
        code, taken, calls = integrate(
            y0, t_samples, rtol, atol, max_steps, min_step, max_abs_state,
            n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
            sensor_ptr, sensor_idx, sensor_w, ops[p0:p1], args[p0:p1], constants[c0:c1],
            positions, work, stack, readings, pair,
        )
        status[b] = code
        steps[b] = taken
        rhs_calls[b] = calls
        if code == SUCCESS:
            measure(t_samples, positions, robust, transient_start, amplitude_threshold, window_start,
                    omega[b], amplitude[b])
        else:
            for j in range(n):
                omega[b, j] = math.nan
                amplitude[b, j] = math.nan


# --- generation of control_value from the registry --------------------------------------

_BEGIN = "# --- begin of code generated from crystalbox.primitives.FUNCTIONS by `python workers/kernel.py --write` ---"
_END = "# --- end of generated code ---"


def dispatch_source() -> str:
    """The source of :func:`control_value` for the current registry, between the markers.

    Each function primitive becomes one case ``op == opcode`` whose body is its
    ``kernel`` expression of ``a`` (the first operand, on top of the stack) and ``b``.
    The top of the stack lives in the local ``acc`` (a register), the rest in
    ``stack[1..top]``: a unary function never touches memory, a leaf spills the old
    top, a binary function pops its second operand. An opcode no case knows returns
    NaN, so a program the kernel cannot run fails as a non-finite control instead of
    giving a wrong number.
    """
    lines = [
        _BEGIN,
        '@njit(**_NO_RUNTIME, inline="always")',
        "def control_value(ops, args, constants, y, readings, stack):",
        '    """Run a control-law program on the state ``y`` and the sensor ``readings``; ``stack`` is scratch space',
        '    as long as the program (its entry 0 receives the meaningless value below the first leaf)."""',
        "    top = -1",
        "    acc = 0.0",
        "    for i in range(ops.shape[0]):",
        "        op = ops[i]",
        "        if op == OP_SENSOR:",
        "            top += 1",
        "            stack[top] = acc",
        "            acc = y[args[i]]",
        "        elif op == OP_CONST:",
        "            top += 1",
        "            stack[top] = acc",
        "            acc = constants[args[i]]",
        "        elif op == OP_READING:",
        "            top += 1",
        "            stack[top] = acc",
        "            acc = readings[args[i]]",
    ]
    for function in FUNCTIONS.values():
        lines.append(f"        elif op == {function.opcode}:  # {function.name}")
        lines.append("            a = acc")
        if function.arity != 1:
            lines += [
                "            b = stack[top]",
                "            top -= 1",
            ]
        lines.append(f"            acc = {function.kernel}")
    lines += [
        "        else:",
        "            return math.nan",
        "    return acc",
        _END,
    ]
    return "\n".join(lines) + "\n"


def _written_dispatch(text: str) -> str:
    start = text.index(_BEGIN)
    end = text.index(_END, start) + len(_END)
    return text[start:end] + "\n"


def _check_dispatch() -> None:
    text = Path(__file__).read_text(encoding="utf-8")
    if _written_dispatch(text) != dispatch_source():
        raise RuntimeError(
            "workers/kernel.py: control_value was generated from another primitive registry than "
            "crystalbox.primitives.FUNCTIONS; run `python workers/kernel.py --write`"
        )


def _write_dispatch() -> None:
    path = Path(__file__)
    text = path.read_text(encoding="utf-8")
    written = _written_dispatch(text)
    path.write_text(text.replace(written, dispatch_source()), encoding="utf-8")


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python workers/kernel.py --write   (regenerates control_value from the primitive registry)")
    _write_dispatch()
else:
    _check_dispatch()
