"""Averaging at N: the cost of the reduced system, and its prediction of the order parameter r.

Part 1 (cost). ``analysis.average`` (sympy; symbolic for a linear law, and its quadrature
path) against the closed-form complex-amplitude equations of ``analysis.network`` for a
linear mean-field law ``u = k·Xdot`` on a globally coupled network of N oscillators.
Every symbolic run happens in a child process with a deadline (``--deadline`` seconds),
so an N at which sympy does not finish is reported as "> deadline" instead of hanging.

Part 2 (prediction). For the global-coupling preset (``--preset``; without one, the
built-in network: N = 100, ω_j = 1 + U(−0.01, 0.01), α = 0.1, β = 1, global diffusive
coupling c2 = 0.05, ε = 𝟙𝟙ᵀ/N − I, global actuator, seeded random initial state), a scan
of the mean-field feedback gain k: mean r after the transient predicted by the averaged
system and measured on the full network (reference DOP853 or the compiled kernel), and
the largest relative amplitude error.

    .venv/bin/python -m benchmarks.averaging_network                       # both parts, built-in network
    .venv/bin/python -m benchmarks.averaging_network --part predict --preset examples/network-global-100.toml
    .venv/bin/python -m benchmarks.averaging_network --part cost --sizes 10 30 100 --deadline 600

Timings on a shared machine are noisy: each is the median of ``--repeats`` runs in one
process (symbolic runs: one run each, they take seconds to minutes). Run it with ``-m``: a
script run from ``benchmarks/`` would put that folder first on ``sys.path``, where
``benchmarks/logging.py`` shadows the standard library.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import time
from dataclasses import replace

import numpy as np

from analysis import AveragingMethod, average
from analysis.network import (
    OrderParameterSettings,
    amplitude_equations,
    initial_amplitudes,
    mean_field_law,
    predict_order_parameter,
    simulated_order_parameter,
)
from crystalbox import OscillatorNetwork, Primitives, Problem, SimulationSettings, load_config, simulate
from crystalbox.frequency import FrequencyMeasure, MeasureSettings, amplitudes, observed_frequencies

SCAN_GAINS = (
    0.0, -0.01, -0.02, -0.03, -0.04, -0.06, -0.08, -0.1, -0.2, -0.5, -1.0, -2.0, -5.0, -20.0, -50.0, 0.5, 2.0, 5.0, 10.0,
)


def global_problem(size: int, *, seed: int = 1, t_end: float = 1000.0) -> Problem:
    """The built-in globally coupled network (see the module docstring)."""
    rng = np.random.default_rng(seed)
    omega = 1.0 + 0.01 * rng.uniform(-1.0, 1.0, size)
    epsilon = np.ones((size, size)) / size - np.eye(size)
    zeros = tuple((0.0,) * size for _ in range(size))
    network = OscillatorNetwork(
        omega=tuple(omega), alpha=(0.1,) * size, beta=(1.0,) * size, c1=0.0, c2=0.05, kappa=zeros,
        epsilon=tuple(map(tuple, epsilon)), actuator=(1.0,) * size,
        x_initial=tuple(rng.uniform(-2.0, 2.0, size)), xdot_initial=tuple(rng.uniform(-2.0, 2.0, size)),
    )
    sensors = tuple(f"xdot{j}" for j in range(size))
    return Problem(name=f"global-{size}", network=network, primitives=Primitives(sensors=sensors),
                   simulation=SimulationSettings(t_end=t_end, n_samples=int(8 * t_end)))


def _symbolic_child(size: int, method: str, queue) -> None:
    problem = global_problem(size)
    law = mean_field_law(problem.primitives, size, -0.1)
    started = time.perf_counter()
    average(problem, law, method=AveragingMethod(method))
    queue.put(time.perf_counter() - started)


def timed_average(size: int, method: AveragingMethod, deadline: float) -> float | None:
    """Seconds ``average`` takes in a child process, or None past the deadline."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_symbolic_child, args=(size, method.value, queue))
    child.start()
    child.join(deadline)
    if child.is_alive():
        child.terminate()
        child.join()
        return None
    return queue.get() if child.exitcode == 0 else float("nan")


def cost(sizes: list[int], symbolic_sizes: list[int], numerical_sizes: list[int], deadline: float,
         repeats: int) -> None:
    print("## cost of the reduced system, u = k*Xdot (written as k*(1/N)*sum xdot_j), global coupling")
    print("closed form: first call (sympy's caches cold) and median of the repeats; average: one run in a child")
    print(f"{'N':>5} {'closed form first [s]':>22} {'median [s]':>11} {'average numerical [s]':>22} "
          f"{'average symbolic [s]':>21}")
    for size in sorted(set(sizes) | set(symbolic_sizes) | set(numerical_sizes)):
        problem = global_problem(size)
        law = mean_field_law(problem.primitives, size, -0.1)
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            equations = amplitude_equations(problem, law)
            times.append(time.perf_counter() - started)
        start = initial_amplitudes(problem)
        calls = []
        for _ in range(repeats):
            y = np.concatenate((start.real, start.imag))
            started = time.perf_counter()
            for _ in range(1000):
                equations.real_vector_field(y)
            calls.append((time.perf_counter() - started) / 1000)
        cells = [f"{times[0]:22.4f}", f"{statistics.median(times):11.4f}"]
        for method, width, chosen in ((AveragingMethod.NUMERICAL, 22, numerical_sizes),
                                      (AveragingMethod.SYMBOLIC, 21, symbolic_sizes)):
            text = "-"
            if size in chosen:
                seconds = timed_average(size, method, deadline)
                text = f"> {deadline:g}" if seconds is None else f"{seconds:.1f}"
            cells.append(text.rjust(width))
        vector_field_us = 1e6 * statistics.median(calls)
        print(f"{size:>5} {' '.join(cells)}   (one vector-field call {vector_field_us:.1f} us)", flush=True)


def predict(problem: Problem, gains: tuple[float, ...], kernel: bool, settings: OrderParameterSettings) -> None:
    size = problem.network.size
    trajectory_function = None
    if kernel:
        from workers.fast import fast_trajectory  # the benchmark, not the analysis, may use the kernel

        trajectory_function = fast_trajectory(problem)
    which = "compiled kernel" if kernel else "reference DOP853"
    print(f"\n## predicted vs simulated mean r, {problem.name}: N = {size}, window {problem.simulation.t_end:g}, "
          f"transient fraction {settings.transient_fraction}, full system by the {which}")
    print(f"{'k':>7} {'predicted r':>12} {'simulated r':>12} {'difference':>11} {'amplitude err':>14} "
          f"{'Omega pred':>10} {'Omega sim':>9} {'predict [s]':>11} {'simulate [s]':>12}  status")
    window = (problem.simulation.t_start, problem.simulation.t_end)
    beta = np.asarray(problem.network.beta, dtype=float)
    for k in gains:
        law = mean_field_law(problem.primitives, size, k)
        started = time.perf_counter()
        equations = amplitude_equations(problem, law)
        prediction = predict_order_parameter(equations, initial_amplitudes(problem), window, settings, beta=beta)
        predict_seconds = time.perf_counter() - started
        started = time.perf_counter()
        if trajectory_function is None:
            trajectory = simulate(problem.network, law, problem.primitives.sensors, problem.simulation)
        else:
            trajectory = trajectory_function(law)
        simulate_seconds = time.perf_counter() - started
        simulated = simulated_order_parameter(trajectory, settings.transient_fraction)
        error = np.max(np.abs(np.asarray(prediction.final_amplitudes) - amplitudes(trajectory.x))
                       / amplitudes(trajectory.x)) if trajectory.status.ok else float("nan")
        status = f"{prediction.status.code}/{trajectory.status.code}"
        # Mean observed frequency (robust zero crossings over the kept window) against ω + mean θ̇_j.
        measure = MeasureSettings(kind=FrequencyMeasure.ROBUST, transient_fraction=settings.transient_fraction)
        observed = observed_frequencies(trajectory.t, trajectory.x, measure) if trajectory.status.ok else [np.nan]
        omega_predicted = float(np.mean(prediction.final_frequencies))
        print(f"{k:>7g} {prediction.mean_r:>12.4f} {simulated:>12.4f} {prediction.mean_r - simulated:>11.4f} "
              f"{error:>14.2%} {omega_predicted:>10.4f} {float(np.nanmean(observed)):>9.4f} "
              f"{predict_seconds:>11.2f} {simulate_seconds:>12.1f}  {status}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("cost", "predict", "both"), default="both")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 100])
    parser.add_argument("--symbolic-sizes", type=int, nargs="*", default=[2, 3, 4, 10])
    parser.add_argument("--numerical-sizes", type=int, nargs="*", default=[2, 3, 4, 10, 30])
    parser.add_argument("--deadline", type=float, default=300.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default=None, help="a global-coupling preset; default the built-in N = 100")
    parser.add_argument("--size", type=int, default=100, help="N of the built-in network")
    parser.add_argument("--t-end", type=float, default=1000.0)
    parser.add_argument("--gains", type=float, nargs="+", default=list(SCAN_GAINS))
    parser.add_argument("--kernel", action="store_true", help="simulate with the compiled kernel")
    args = parser.parse_args()
    if args.part in ("cost", "both"):
        cost(args.sizes, args.symbolic_sizes, args.numerical_sizes, args.deadline, args.repeats)
    if args.part in ("predict", "both"):
        if args.preset:
            problem = load_config(args.preset).problem
        else:
            problem = global_problem(args.size, t_end=args.t_end)
            problem = replace(problem, simulation=replace(problem.simulation, rtol=1e-8, atol=1e-10))
        # The transient the preset's Kuramoto cost leaves out, so both r are over its window.
        settings = OrderParameterSettings(transient_fraction=problem.measure.transient_fraction) if args.preset \
            else OrderParameterSettings()
        predict(problem, tuple(args.gains), args.kernel, settings)


if __name__ == "__main__":
    main()
