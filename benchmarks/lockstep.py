"""Experiment: integrate many constant values of one law in lockstep, against one at a time.

The constant optimiser evaluates one tree at many values of k. Lockstep integration
runs all lanes with one shared step (the largest error norm of the lanes decides) and
interprets the law's program once per stage for all lanes, amortising the interpreter's
dispatch; one-at-a-time (the production path, ``FastEvaluator.evaluate_constants``)
integrates each lane with its own steps. Lockstep lanes are not bit-identical to their
solo runs (they take smaller common steps), which is why production does not use it;
this script measures whether it would pay.

    python benchmarks/lockstep.py --preset examples/sync.toml --lanes 8
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
from numba import njit

from crystalbox import load_config, parse_infix, vector_field_coefficients
from workers import kernel
from workers.fast import FastEvaluator, compile_program, warm_up


@njit(cache=True, nogil=True, error_model="numpy")
def _lanes_control(ops, args, constants, y, stack, u):
    lanes = y.shape[0]
    top = -1
    for i in range(ops.shape[0]):
        op = ops[i]
        if op == kernel.OP_SENSOR or op == kernel.OP_CONST:
            top += 1
            for lane in range(lanes):
                stack[top, lane] = y[lane, args[i]] if op == kernel.OP_SENSOR else constants[lane, args[i]]
        elif op == kernel.OP_NEG or op == kernel.OP_SIN or op == kernel.OP_COS or op == kernel.OP_EXP:
            for lane in range(lanes):
                a = stack[top, lane]
                if op == kernel.OP_NEG:
                    stack[top, lane] = -a
                elif op == kernel.OP_SIN:
                    stack[top, lane] = math.sin(a)
                elif op == kernel.OP_COS:
                    stack[top, lane] = math.cos(a)
                else:
                    stack[top, lane] = math.exp(a)
        else:
            top -= 1
            for lane in range(lanes):
                first = stack[top + 1, lane]
                second = stack[top, lane]
                if op == kernel.OP_ADD:
                    stack[top, lane] = first + second
                elif op == kernel.OP_SUB:
                    stack[top, lane] = first - second
                else:
                    stack[top, lane] = first * second
    for lane in range(lanes):
        u[lane] = stack[0, lane]


@njit(cache=True, nogil=True, error_model="numpy")
def _lanes_rhs(y, out, n, linear, alpha, alpha_beta, actuator, ops, args, constants, stack, u):
    _lanes_control(ops, args, constants, y, stack, u)
    for lane in range(y.shape[0]):
        for i in range(n):
            x = y[lane, i]
            v = y[lane, n + i]
            acc = (alpha[i] - alpha_beta[i] * x * x) * v + actuator[i] * u[lane]
            for j in range(2 * n):
                acc += linear[i, j] * y[lane, j]
            out[lane, i] = v
            out[lane, n + i] = acc


@njit(cache=True, nogil=True, error_model="numpy")
def lockstep(y0, t_samples, rtol, atol, n, linear, alpha, alpha_beta, actuator, ops, args, constants, positions):
    """Shared-step Dormand–Prince 5(4) over lanes; returns (steps, rhs calls per lane)."""
    lanes = constants.shape[0]
    dim = 2 * n
    A, B, E, P = kernel._A, kernel._B, kernel._E, kernel._P
    K = np.empty((7, lanes, dim))
    y = np.empty((lanes, dim))
    for lane in range(lanes):
        y[lane] = y0
    stage = np.empty((lanes, dim))
    y_new = np.empty((lanes, dim))
    stack = np.empty((max(ops.shape[0], 1), lanes))
    u = np.empty(lanes)
    _lanes_rhs(y, K[0], n, linear, alpha, alpha_beta, actuator, ops, args, constants, stack, u)
    t = t_samples[0]
    t_end = t_samples[-1]
    h_abs = 0.01
    steps = 0
    calls = 1
    next_sample = 1
    while t < t_end:
        rejected = False
        while True:
            t_new = min(t + h_abs, t_end)
            h = t_new - t
            for s in range(1, 7):
                for lane in range(lanes):
                    for i in range(dim):
                        acc = 0.0
                        if s < 6:
                            for m in range(s):
                                acc += A[s, m] * K[m, lane, i]
                        else:
                            for m in range(6):
                                acc += B[m] * K[m, lane, i]
                        if s < 6:
                            stage[lane, i] = y[lane, i] + h * acc
                        else:
                            y_new[lane, i] = y[lane, i] + h * acc
                _lanes_rhs(stage if s < 6 else y_new, K[s], n, linear, alpha, alpha_beta, actuator, ops, args,
                           constants, stack, u)
            calls += 6
            worst = 0.0
            for lane in range(lanes):
                total = 0.0
                for i in range(dim):
                    err = 0.0
                    for m in range(7):
                        err += E[m] * K[m, lane, i]
                    scale = atol + max(abs(y[lane, i]), abs(y_new[lane, i])) * rtol
                    total += (h * err / scale) ** 2
                worst = max(worst, math.sqrt(total / dim))
            if not worst < math.inf:
                return steps, calls
            if worst < 1:
                factor = 10.0 if worst == 0 else min(10.0, 0.9 * worst ** -0.2)
                h_abs *= min(1.0, factor) if rejected else factor
                break
            h_abs *= max(0.2, 0.9 * worst ** -0.2)
            rejected = True
        steps += 1
        while next_sample < t_samples.shape[0] and t_samples[next_sample] <= t_new:
            x = (t_samples[next_sample] - t) / h
            for lane in range(lanes):
                for j in range(n):
                    acc = 0.0
                    for m in range(7):
                        acc += K[m, lane, j] * (P[m, 0] * x + P[m, 1] * x**2 + P[m, 2] * x**3 + P[m, 3] * x**4)
                    positions[lane, next_sample, j] = y[lane, j] + h * acc
            next_sample += 1
        y[:] = y_new
        K[0] = K[6]
        t = t_new
    return steps, calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="examples/sync.toml")
    parser.add_argument("--lanes", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    problem = load_config(args.preset).problem
    warm_up()
    evaluator = FastEvaluator(problem, flag_quenching=False)
    coefficients = vector_field_coefficients(problem.network)
    t_samples = problem.simulation.sample_times()
    positions = {name: i for i, name in enumerate(("x0", "x1", "xdot0", "xdot1"))}
    for formula in ("-k*xdot0", "sin(k*xdot1)", "cos(exp(xdot1 + cos(k*xdot0)))"):
        law = parse_infix(formula, problem.primitives)
        values = [{"k": k} for k in np.linspace(0.5, 1.5, args.lanes)]
        program = compile_program(law, positions)
        constants = np.array([[v["k"]] + list(program.constants[1:]) for v in values])
        buffer = np.empty((args.lanes, len(t_samples), problem.network.size))
        lockstep_args = (
            problem.network.initial_state(), t_samples, problem.kernel.rtol, problem.kernel.atol,
            problem.network.size, coefficients.linear, coefficients.alpha, coefficients.alpha_beta,
            coefficients.actuator, program.ops, program.args, constants, buffer,
        )
        lockstep(*lockstep_args)  # compile
        solo, shared = [], []
        for _ in range(args.repeat):
            started = time.perf_counter()
            results = evaluator.evaluate_constants(law, values)
            solo.append(time.perf_counter() - started)
            started = time.perf_counter()
            steps, calls = lockstep(*lockstep_args)
            shared.append(time.perf_counter() - started)
        solo_steps = sum(r.steps for r in results)
        print(
            f"{formula:32s} {args.lanes} lanes: one at a time {statistics.median(solo) * 1e3:8.1f} ms"
            f" ({solo_steps} steps in all), lockstep {statistics.median(shared) * 1e3:8.1f} ms"
            f" ({steps} shared steps); lockstep/solo = {statistics.median(shared) / statistics.median(solo):.2f}"
        )


if __name__ == "__main__":
    main()
