"""Benchmark the evaluation bus: round trips, per-candidate overhead, speed-up of 2 workers.

Everything runs on loopback: an embedded router and the dispatcher in this process,
workers as ``crystalbox worker`` processes (killed on exit).

1. Round trips per second with the no-op evaluator (one candidate per request), 1 and 2 workers.
2. Overhead per candidate with the no-op evaluator and batches of ``--batch`` candidates.
3. Speed-up of 2 workers over 1 on real evaluations (the sync preset, ``--periods`` periods).

Run ``.venv/bin/python benchmarks/dispatch.py [--quick]``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

from crystalbox import Problem, load_config
from crystalbox.io.bus import Bus, free_tcp_endpoint
from crystalbox.corpus import random_laws
from crystalbox.io.dispatch import Dispatcher, DispatchSettings
from crystalbox.io.processes import start_crystalbox, stop_processes

ROOT = Path(__file__).resolve().parent.parent


def shortened(problem: Problem, periods: int, samples: int) -> Problem:
    period = 2 * math.pi / problem.network.omega[0]
    simulation = dataclasses.replace(problem.simulation, t_end=periods * period, n_samples=samples)
    return dataclasses.replace(problem, simulation=simulation)


@contextlib.contextmanager
def workers(endpoint: str, count: int, evaluator: str) -> Iterator[list[str]]:
    names = [f"bench-{evaluator}-{i}-{time.monotonic_ns() % 10**6}" for i in range(count)]
    processes = [start_crystalbox(["worker", "--connect", endpoint, "--worker-id", name, "--evaluator", evaluator],
                                  log=os.devnull) for name in names]
    try:
        yield names
    finally:
        stop_processes(processes, 10.0)


def timed(bus: Bus, problem: Problem, laws: list, names: list[str], settings: DispatchSettings) -> float:
    """Seconds to evaluate ``laws`` once the workers are live (after one warm-up batch)."""
    with Dispatcher(bus, problem, settings=settings) as dispatcher:
        if not dispatcher.wait_for(lambda live: set(names) <= live, timeout=60):
            raise RuntimeError("workers did not come up within 60 s")
        dispatcher.evaluate(laws[: max(1, len(laws) // 10)], timeout=300)  # fetch the problem, fill caches
        started = time.perf_counter()
        dispatcher.evaluate(laws, timeout=600)
        return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer candidates (a smoke run)")
    parser.add_argument("--batch", type=int, default=32, help="candidates per request for the overhead figure")
    parser.add_argument("--periods", type=int, default=500, help="periods of the real evaluations")
    args = parser.parse_args()
    base = load_config(ROOT / "examples" / "sync.toml").problem
    tiny = shortened(base, 5, 100)
    real = shortened(base, args.periods, 20 * args.periods)
    n_trips = 500 if args.quick else 3000
    n_overhead = 2000 if args.quick else 20000
    n_real = 40 if args.quick else 200
    noop_laws = random_laws(tiny.primitives, max(n_trips, n_overhead), seed=1)
    real_laws = random_laws(real.primitives, n_real, seed=2)
    endpoint = free_tcp_endpoint()
    rows = []
    with Bus.router(endpoint), Bus.client(endpoint) as bus:
        for count in (1, 2):
            with workers(endpoint, count, "noop") as names:
                one = DispatchSettings(batch_size=1, credits=2)
                seconds = timed(bus, tiny, noop_laws[:n_trips], names, one)
                rows.append((f"round trips/s, no-op, {count} worker(s), 1 candidate/request",
                             f"{n_trips / seconds:,.0f}"))
                batched = DispatchSettings(batch_size=args.batch, credits=2)
                seconds = timed(bus, tiny, noop_laws[:n_overhead], names, batched)
                rows.append((f"overhead per candidate, no-op, {count} worker(s), {args.batch}/request",
                             f"{seconds / n_overhead * 1e6:,.1f} µs"))
        real_seconds = {}
        for count in (1, 2):
            with workers(endpoint, count, "fast") as names:
                real_seconds[count] = timed(bus, real, real_laws, names, DispatchSettings(batch_size=4, credits=2))
                rows.append((f"real evaluations, {count} worker(s), {n_real} laws, {args.periods} periods",
                             f"{real_seconds[count]:.2f} s ({real_seconds[count] / n_real * 1e3:.1f} ms/law)"))
        rows.append(("speed-up of 2 workers over 1", f"{real_seconds[1] / real_seconds[2]:.2f}x"))
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
