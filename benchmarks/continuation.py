"""Time the continuation of one branch of the 3-D reduced system over k ∈ [0, 0.2].

The desync preset with u = −k ẋ0 at its coupling c = 0.022: two branches from k = 0 traced
in both directions with fold and Hopf detection and location (``trace_branch`` +
``make_branch``), repeated; the median and the spread are printed, with the one-off costs
(averaging, the automatic start search, the whole multi-branch ``continuation``).

    .venv/bin/python -m benchmarks.continuation --repeats 20

(``-m``: a script run from ``benchmarks/`` would put that folder first on ``sys.path``.)
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from analysis.arclength import ContinuationProblem, ContinuationSettings, correct_start, start_points

from analysis.continuation import continuation, make_branch, trace_branch
from analysis.parameters import continuation_parameter
from crystalbox import load_config, parse_infix


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="examples/desync.toml")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    problem = load_config(args.preset).problem
    law = parse_infix("-k*xdot0", problem.primitives, {"k": 0.0})
    started = time.perf_counter()
    system, parameter = continuation_parameter(problem, law, "k")
    averaging = time.perf_counter() - started
    continued = ContinuationProblem(system=system, parameter=parameter, bounds=(0.0, 0.2))
    settings = ContinuationSettings()
    # Two branches from k = 0: the synchronised state (R0 = R1 ≈ 1.94), which folds back at
    # k ≈ 0.016, and the state with R0 < R1 that runs through the Hopf point to k = 0.2.
    guesses = {"synchronised": [1.94, 1.94, -5.53], "spanning [0, 0.2]": [0.48, 1.70, -3.51]}
    for label, guess in guesses.items():
        start = correct_start(continued, np.array(guess), 0.0, settings)
        if start is None:
            raise SystemExit(f"no start state found at k = 0 near {guess}")
        times = []
        for _ in range(args.repeats):
            began = time.perf_counter()
            branch = make_branch(continued, trace_branch(continued, start, 0.0, settings), settings)
            times.append(time.perf_counter() - began)
        specials = ", ".join(f"{p.kind} k={p.value:.6g}" for p in branch.special_points)
        print(f"branch {label}: {len(branch)} points, k in [{branch.values.min():.3g}, {branch.values.max():.3g}], "
              f"special points: {specials}")
        print(f"  median {1e3 * statistics.median(times):.1f} ms over {args.repeats} repeats "
              f"(min {1e3 * min(times):.1f} ms, max {1e3 * max(times):.1f} ms)")
    began = time.perf_counter()
    starts = start_points(continued, settings)
    search = time.perf_counter() - began
    began = time.perf_counter()
    result = continuation(continued, settings)
    everything = time.perf_counter() - began
    print(f"one-off: averaging {1e3 * averaging:.0f} ms; start search ({len(starts)} equilibria at "
          f"{settings.start_values} values) {1e3 * search:.0f} ms; all {len(result.branches)} branches with starts "
          f"and special points {1e3 * everything:.0f} ms")


if __name__ == "__main__":
    main()
