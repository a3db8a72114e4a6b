"""Milliseconds per candidate of the compiled kernel against the network size N.

Networks of N van der Pol oscillators (ω ~ normal(1, 0.02), α = 0.5, β = 1, seeded
random initial state) on a window of 300 time units (3000 samples, an FFT-friendly 1800 after the transient), the law
``k·Ẋ`` (k = −0.1, a mean-field sensor) and the uncontrolled one, for

- ``ring``: diffusive ring coupling, 2 neighbours a side (sparse: 4N + N entries);
- ``global``: diffusive all-to-all coupling normalised by N (dense, but the kernel's
  sparse form takes out the uniform part, leaving the diagonal: O(N) per call), and the
  same forced onto the dense N × 2N product for comparison (O(N²) per call).

Each cell is the median over ``--repeat`` runs in one process (the machine is shared;
medians and ratios measured in one run are what to quote). The scaling exponent is the
least-squares slope of log(ms) against log(N) over the sizes ≥ 10 (N = 2 runs the
dense path). ``--threshold`` compares the dense and the sparse path for small N on
global coupling, which is how ``workers.fast.DENSE_MAX_SIZE`` was chosen.

    python -m benchmarks.network_scaling --sizes 2 10 100 300 --repeat 5
    python -m benchmarks.network_scaling --threshold
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from crystalbox import parse_config, parse_infix
from workers.fast import DENSE_MAX_SIZE, FastEvaluator, warm_up


def network_problem(size: int, topology: str, costs: tuple[str, ...] = ("abs_freq_diff", "length")):
    """The benchmark's problem of ``size`` oscillators with the given coupling topology."""
    epsilon = {"topology": topology, "form": "diffusive"}
    if topology == "ring":
        epsilon["neighbours"] = min(2, max((size - 1) // 2, 1))
    else:
        epsilon["normalise"] = "size"
    data = {
        "oscillators": {
            "count": size, "alpha": 0.5, "beta": 1.0,
            "omega": {"distribution": "normal", "mean": 1.0, "std": 0.02, "seed": 1},
            "x_initial": {"distribution": "uniform", "low": -2.0, "high": 2.0, "seed": 2},
            "xdot_initial": {"distribution": "uniform", "low": -2.0, "high": 2.0, "seed": 3},
        },
        "coupling": {"c2": 0.15, "epsilon": epsilon},
        "control": {"sensors": ["X", "Xdot"]},
        "simulation": {"t_end": 300.0, "n_samples": 3000},
        "measure": {"transient_fraction": 0.4},
        "objectives": {"costs": list(costs)},
        "gp": {"seed": 1},
    }
    return parse_config(data).problem


def time_candidates(evaluator: FastEvaluator, repeat: int) -> tuple[float, float]:
    """Median ms per candidate over the benchmark's two laws, and µs per step."""
    primitives = evaluator.problem.primitives
    laws = [parse_infix("0.0", primitives), parse_infix("k*Xdot", primitives, {"k": -0.1})]
    evaluator.evaluate_many(laws)  # first call outside the timing
    times, steps = [], 0
    for _ in range(repeat):
        started = time.perf_counter()
        results = evaluator.evaluate_many(laws)
        times.append((time.perf_counter() - started) / len(laws))
        steps = sum(r.steps for r in results) / len(laws)
    ms = statistics.median(times) * 1e3
    return ms, 1e3 * ms / steps


def exponent(sizes: list[int], ms: list[float]) -> float:
    """Least-squares slope of log(ms) against log(N) over N >= 10."""
    chosen = [(n, m) for n, m in zip(sizes, ms) if n >= 10]
    if len(chosen) < 2:
        return float("nan")
    n, m = np.log(np.array(chosen, dtype=float)).T
    return float(np.polyfit(n, m, 1)[0])


def scaling(sizes: list[int], repeat: int) -> None:
    for costs in (("abs_freq_diff", "length"), ("mean_r", "effort", "length")):
        print(f"costs {', '.join(costs)}")
        for topology, forced_dense in (("ring", False), ("global", False), ("global", True)):
            if forced_dense and costs[0] != "abs_freq_diff":
                continue  # the dense path's cost is the integration's; once is enough
            ms = []
            for size in sizes:
                dense_max_size = size if forced_dense else DENSE_MAX_SIZE
                evaluator = FastEvaluator(network_problem(size, topology, costs), flag_quenching=False,
                                          dense_max_size=dense_max_size)
                per_candidate, per_step = time_candidates(evaluator, repeat)
                ms.append(per_candidate)
                path = "sparse" if evaluator.arrays.sparse else "dense"
                print(f"  {topology:6s} N={size:4d} {path:6s} {evaluator.arrays.nonzeros:6d} coupling entries: "
                      f"{per_candidate:9.2f} ms/candidate  {per_step:8.2f} µs/step")
            print(f"  {topology:6s} scaling exponent (N >= 10): {exponent(sizes, ms):.2f}")


def threshold(repeat: int) -> None:
    for size in (2, 4, 8, 12, 16, 32):
        problem = network_problem(size, "global")
        dense = time_candidates(FastEvaluator(problem, flag_quenching=False, dense_max_size=size), repeat)[0]
        sparse = time_candidates(FastEvaluator(problem, flag_quenching=False, dense_max_size=0), repeat)[0]
        print(f"N={size:3d}: dense {dense:8.2f} ms, sparse {sparse:8.2f} ms, sparse/dense {sparse / dense:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2, 10, 100, 300])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threshold", action="store_true", help="compare dense and sparse coupling for small N")
    args = parser.parse_args()
    warm_up()
    if args.threshold:
        threshold(args.repeat)
    else:
        scaling(args.sizes, args.repeat)


if __name__ == "__main__":
    main()
