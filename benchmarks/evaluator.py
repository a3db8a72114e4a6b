"""Milliseconds per candidate: the compiled kernel against scipy with a Python right-hand side.

All three evaluators integrate the same candidates of one preset at the same tolerance
(the kernel's, rtol 1e-6 / atol 1e-9 by default) on one core, in one run:

- ``kernel``: workers' compiled Dormand–Prince 5(4) (median of ``--repeat`` runs);
- ``ode_dopri5``: ``scipy.integrate.ode("dopri5")`` integrating sample to sample, what
  the paper (Glyph) ran;
- ``rk45``: ``scipy.integrate.solve_ivp(method="RK45", t_eval=samples)``.

The Python right-hand side is crystalbox's reference one (``controlled_rhs``). The
corpus is the paper's table laws plus seeded random trees from its initialiser. Also
printed: the kernel's first-call time with an empty numba cache (compilation) and with a
warm one (cache load), each measured in a fresh process.

    python benchmarks/evaluator.py --preset examples/sync.toml --random 20
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
from scipy.integrate import ode, solve_ivp

from crystalbox import load_config
from crystalbox.corpus import random_laws, table_laws
from crystalbox.simulation import _Stop, controlled_rhs
from workers.fast import FastEvaluator, warm_up


def _python_rhs(problem, law):
    """The reference right-hand side, returning NaN (and remembering it) where it would stop."""
    rhs = controlled_rhs(problem.network, law, problem.primitives.sensors)
    failed = []

    def guarded(t, y):
        if failed:
            return np.full_like(y, np.nan)
        try:
            return rhs(t, y)
        except _Stop:
            failed.append(True)
            return np.full_like(y, np.nan)

    return guarded, failed


def time_ode_dopri5(problem, law) -> tuple[float, int]:
    rhs, failed = _python_rhs(problem, law)
    calls = [0]

    def counted(t, y):
        calls[0] += 1
        return rhs(t, y)

    t_samples = problem.simulation.sample_times()
    started = time.perf_counter()
    solver = ode(counted).set_integrator(
        "dopri5", rtol=problem.kernel.rtol, atol=problem.kernel.atol, nsteps=problem.simulation.max_steps
    )
    solver.set_initial_value(problem.network.initial_state(), t_samples[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for t in t_samples[1:]:
            solver.integrate(t)
            if failed or not solver.successful():
                break
    return time.perf_counter() - started, calls[0]


def time_rk45(problem, law) -> tuple[float, int]:
    rhs, failed = _python_rhs(problem, law)
    t_samples = problem.simulation.sample_times()

    def blown_up(t, y):
        return 0.0 if failed else 1.0

    blown_up.terminal = True
    started = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = solve_ivp(
            rhs, (t_samples[0], t_samples[-1]), problem.network.initial_state(), method="RK45",
            t_eval=t_samples, rtol=problem.kernel.rtol, atol=problem.kernel.atol, events=blown_up,
        )
    return time.perf_counter() - started, int(result.nfev)


def time_kernel(evaluator, law, repeat: int) -> tuple[float, int]:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        result = evaluator.evaluate(law)
        times.append(time.perf_counter() - started)
    return statistics.median(times), result.rhs_calls


def first_call_seconds(cache_dir: str) -> float:
    code = "from workers.fast import warm_up; print(warm_up())"
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="examples/sync.toml")
    parser.add_argument("--random", type=int, default=20, help="random trees besides the table laws")
    parser.add_argument("--seed", type=int, default=3464542173339676227)
    parser.add_argument("--repeat", type=int, default=3, help="kernel runs per candidate (median)")
    parser.add_argument("--skip-baselines", action="store_true", help="time the kernel only")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as cache_dir:
        compile_s = first_call_seconds(cache_dir)
        load_s = first_call_seconds(cache_dir)
    print(f"kernel first call: {compile_s:.2f} s compiling (empty cache), {load_s:.2f} s loading the cache")

    problem = load_config(args.preset).problem
    warm_up()
    evaluator = FastEvaluator(problem, flag_quenching=False)
    laws = table_laws(problem.primitives) + random_laws(problem.primitives, args.random, seed=args.seed)
    rows = []
    print(f"{'law':42s} {'kernel ms':>10s} {'calls':>9s} {'dopri5 ms':>10s} {'calls':>9s} {'rk45 ms':>10s} {'calls':>9s}")
    for law in laws:
        kernel_s, kernel_calls = time_kernel(evaluator, law, args.repeat)
        if args.skip_baselines:
            dopri_s = dopri_calls = rk45_s = rk45_calls = float("nan")
        else:
            dopri_s, dopri_calls = time_ode_dopri5(problem, law)
            rk45_s, rk45_calls = time_rk45(problem, law)
        rows.append((kernel_s, dopri_s, rk45_s))
        print(
            f"{str(law)[:42]:42s} {kernel_s * 1e3:10.2f} {kernel_calls:9d} {dopri_s * 1e3:10.1f} {dopri_calls:9.0f}"
            f" {rk45_s * 1e3:10.1f} {rk45_calls:9.0f}",
            flush=True,
        )
    kernel_ms = statistics.median(r[0] for r in rows) * 1e3
    print(f"\nmedian over {len(rows)} candidates ({args.preset}): kernel {kernel_ms:.2f} ms/candidate")
    if not args.skip_baselines:
        dopri_ms = statistics.median(r[1] for r in rows) * 1e3
        rk45_ms = statistics.median(r[2] for r in rows) * 1e3
        ratio_dopri = statistics.median(r[1] / r[0] for r in rows)
        ratio_rk45 = statistics.median(r[2] / r[0] for r in rows)
        print(f"  ode('dopri5'): {dopri_ms:.1f} ms/candidate; median per-candidate ratio {ratio_dopri:.0f}x")
        print(f"  solve_ivp(RK45): {rk45_ms:.1f} ms/candidate; median per-candidate ratio {ratio_rk45:.0f}x")
        print(f"  ratio of medians: {dopri_ms / kernel_ms:.0f}x (dopri5), {rk45_ms / kernel_ms:.0f}x (RK45)")


if __name__ == "__main__":
    main()
