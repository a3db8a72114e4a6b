"""Experiment: candidates in interleaved lanes (independent step control each), against one at a time.

Item 3 of the native-speed issue: would a kernel that advances L candidates together,
stage by stage (lane-minor, so that the out-of-order core overlaps their independent
chains of stages), beat the production kernel's one candidate after another? Each lane
keeps its own step size, rejections and law, so a lane's steps are exactly its solo
steps (determinism across worker counts would hold). This stripped-down integrator
(no samples, no dense output, no budgets; the production right-hand side
``workers.kernel._rhs``, the pair version) runs the same laws with L = 1 (one at a
time) and L = 2, 4, 8; it prints ns per right-hand-side call.

Measured (2026-12-18, 2 shared cores, sync preset, 28 mixed laws): 57.1, 55.8, 55.8,
59.1 ns/call for L = 1, 2, 4, 8 — lanes do not pay, so production evaluates a batch one
candidate after another in one call (``workers.kernel.evaluate_batch``).

    python benchmarks/lanes.py --preset examples/sync.toml
"""
import argparse
import statistics
import time

import numpy as np
from numba import njit

from crystalbox.config import load_config, search_problem
from crystalbox.corpus import random_laws, table_laws
from workers.kernel import (
    _A21, _A31, _A32, _A41, _A42, _A43, _A51, _A52, _A53, _A54, _A61, _A62, _A63, _A64, _A65,
    _B1, _B3, _B4, _B5, _B6, _E1, _E3, _E4, _E5, _E6, _E7, _NO_RUNTIME, _rhs, _rms,
)
from workers.fast import FastEvaluator, compile_program


@njit(**_NO_RUNTIME)
def lanes(y0, t_end, rtol, atol, n, linear, alpha, alpha_beta, actuator, sparse, row_ptr, col_idx, values, uniform,
          sensor_ptr, sensor_idx, sensor_w, ops, args, offsets, constants, coffsets, work, stack, readings,
          t, h_abs, rejected, active, steps, calls, pair):
    L = offsets.shape[0] - 1
    if pair is None:
        size = n
        coupling_sparse = sparse
    else:
        size = 2
        coupling_sparse = False
    dim = 2 * size
    for l in range(L):
        w = work[l]
        for i in range(dim):
            w[7, i] = y0[i]
        p0, p1 = offsets[l], offsets[l + 1]
        c0, c1 = coffsets[l], coffsets[l + 1]
        _rhs(w[7], w[0], size, linear, alpha, alpha_beta, actuator, coupling_sparse, row_ptr, col_idx, values, uniform,
             sensor_ptr, sensor_idx, sensor_w, readings, ops[p0:p1], args[p0:p1], constants[c0:c1], stack[l])
        t[l] = 0.0
        h_abs[l] = 0.01
        rejected[l] = 0
        active[l] = 1
        steps[l] = 0
        calls[l] = 1
    left = L
    while left > 0:
        for r in range(6):
            for l in range(L):
                if active[l] == 0:
                    continue
                w = work[l]
                y = w[7]
                stage = w[9]
                k1 = w[0]; k2 = w[1]; k3 = w[2]; k4 = w[3]; k5 = w[4]; k6 = w[5]
                if r == 0:
                    t_new = t[l] + h_abs[l]
                    if t_new > t_end:
                        t_new = t_end
                    h_abs[l] = t_new - t[l]
                h = h_abs[l]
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
                p0, p1 = offsets[l], offsets[l + 1]
                c0, c1 = coffsets[l], coffsets[l + 1]
                _rhs(stage, w[r + 1], size, linear, alpha, alpha_beta, actuator, coupling_sparse, row_ptr, col_idx, values, uniform,
                     sensor_ptr, sensor_idx, sensor_w, readings, ops[p0:p1], args[p0:p1], constants[c0:c1], stack[l])
        for l in range(L):
            if active[l] == 0:
                continue
            w = work[l]
            y = w[7]; y_new = w[8]; stage = w[9]; error = w[10]; scale = w[11]
            k1 = w[0]; k3 = w[2]; k4 = w[3]; k5 = w[4]; k6 = w[5]; k7 = w[6]
            h = h_abs[l]
            calls[l] += 6
            for i in range(dim):
                y_new[i] = stage[i]
                error[i] = h * (_E1 * k1[i] + _E3 * k3[i] + _E4 * k4[i] + _E5 * k5[i] + _E6 * k6[i] + _E7 * k7[i])
                scale[i] = atol + max(abs(y[i]), abs(y_new[i])) * rtol
            error_norm = _rms(error, scale)
            if error_norm < 1:
                factor = 10.0 if error_norm == 0 else min(10.0, 0.9 * error_norm ** -0.2)
                if rejected[l]:
                    factor = min(1.0, factor)
                for i in range(dim):
                    y[i] = y_new[i]
                    k1[i] = k7[i]
                t[l] += h
                h_abs[l] = h * factor
                rejected[l] = 0
                steps[l] += 1
                if t[l] >= t_end:
                    active[l] = 0
                    left -= 1
            else:
                h_abs[l] = h * max(0.2, 0.9 * error_norm ** -0.2)
                rejected[l] = 1

def run(problem, laws, L):
    """Integrate ``laws`` L at a time; per group, (steps, rhs calls) per lane."""
    ev = FastEvaluator(problem, flag_quenching=False)
    progs = [compile_program(l, ev._positions, ev._state_size) for l in laws]
    n = problem.network.size
    def call(group):
        count = len(group)
        po = np.zeros(count + 1, np.int64); co = np.zeros(count + 1, np.int64)
        po[1:] = np.cumsum([len(p.ops) for p in group]); co[1:] = np.cumsum([len(p.constants) for p in group])
        ops = np.concatenate([p.ops for p in group]); a = np.concatenate([p.args for p in group])
        cs = np.concatenate([p.constants for p in group] + [np.empty(0)])
        work = np.zeros((count, 12, 2 * n)); stack = np.zeros((count, 64)); readings = np.zeros(1)
        t = np.zeros(count); h = np.zeros(count); rej = np.zeros(count, np.int64); act = np.zeros(count, np.int64)
        st = np.zeros(count, np.int64); ca = np.zeros(count, np.int64)
        lanes(ev._y0, problem.simulation.t_end, problem.kernel.rtol, problem.kernel.atol, *ev._network_arrays,
              ops, a, po, cs, co, work, stack, readings, t, h, rej, act, st, ca, ev._pair)
        return st, ca
    out = []
    for i in range(0, len(progs), L):
        out.append(call(progs[i:i + L]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="examples/sync.toml")
    parser.add_argument("--laws", type=int, default=32)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    problem = search_problem(load_config(args.preset))
    corpus = table_laws(problem.primitives) + random_laws(problem.primitives, 2 * args.laws, seed=5)
    laws = [law for law in corpus if not law.constants][: args.laws]
    results = FastEvaluator(problem, flag_quenching=False).evaluate_many(laws)
    laws = [law for law, result in zip(laws, results) if result.penalty is None]  # no budgets here
    print(f"{len(laws)} laws that integrate, {args.preset}")
    solo = None
    for lanes_count in (1, 2, 4, 8):
        run(problem, laws[:lanes_count], lanes_count)  # compile
        times = []
        for _ in range(args.repeat):
            started = time.perf_counter()
            out = run(problem, laws, lanes_count)
            times.append(time.perf_counter() - started)
        calls = sum(int(c.sum()) for _, c in out)
        per_call = statistics.median(times) / calls * 1e9
        solo = solo or per_call
        print(f"L = {lanes_count}: {statistics.median(times) * 1e3:8.1f} ms, {per_call:5.1f} ns/call, "
              f"{per_call / solo:.2f} x one at a time")


if __name__ == "__main__":
    main()
