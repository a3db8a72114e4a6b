"""Benchmark the ceiling of one coordinator: dispatch capacity with many synthetic workers.

Everything runs on loopback, as ``crystalbox run`` does it: the dispatcher on the
embedded router's own session in this process, workers as ``crystalbox worker``
processes (stopped on exit). The machine's cores are shared by the dispatcher and every
worker, so the figures are what *this* machine sustains, not a network's.

1. Tasks per second with synthetic workers for 2, 8, 32 and 64 worker processes:
   ``noop`` (no evaluation: the dispatcher, the router and the codec alone) and
   ``sleep`` (50 ms per law without CPU: a worker farm much larger than the machine;
   the ideal is ``workers / 0.05 s``). Median over ``--repeats`` batches, each after a
   warm-up batch; the pool grows from one size to the next (workers are reused).
2. The real speed-up of 2 workers over 1: the same laws with the compiled kernel on
   ``examples/sync.toml`` (``--periods`` periods), median over the repeats.

Run ``.venv/bin/python benchmarks/scaling.py [--quick]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from crystalbox import Problem, load_config
from crystalbox.io.bus import OPEN_BUS, Bus, free_tcp_endpoint
from crystalbox.corpus import random_laws
from crystalbox.io.dispatch import Dispatcher, DispatchSettings
from crystalbox.io.processes import start_crystalbox, stop_processes
from workers.service import SLEEP_PER_LAW

ROOT = Path(__file__).resolve().parent.parent
START_TIMEOUT = 300.0  # 64 processes importing numpy and scipy on two cores take a while


def shortened(problem: Problem, periods: int, samples: int) -> Problem:
    period = 2 * math.pi / problem.network.omega[0]
    simulation = dataclasses.replace(problem.simulation, t_end=periods * period, n_samples=samples)
    return dataclasses.replace(problem, simulation=simulation)


class Pool:
    """Worker processes of one evaluator, grown on demand; :meth:`close` stops them all."""

    def __init__(self, endpoint: str, evaluator: str) -> None:
        self.endpoint = endpoint
        self.evaluator = evaluator
        self.names: list[str] = []
        self.processes: list[subprocess.Popen] = []

    def grow(self, count: int) -> None:
        stamp = time.monotonic_ns() % 10**6
        while len(self.names) < count:
            name = f"scale-{self.evaluator}-{len(self.names)}-{stamp}"
            self.processes.append(start_crystalbox(
                ["--bus-config", "", "worker", "--connect", self.endpoint, "--worker-id", name,
                 "--evaluator", self.evaluator], log=os.devnull))
            self.names.append(name)

    def close(self) -> None:
        stop_processes(self.processes, 20.0)


def rates(dispatcher: Dispatcher, names: list[str], laws: list, repeats: int) -> list[float]:
    """Tasks/s of ``repeats`` batches of ``laws`` on exactly the workers ``names`` (after a warm-up)."""
    wanted = set(names)
    if not dispatcher.wait_for(lambda live: wanted <= live, START_TIMEOUT):
        raise RuntimeError(f"{len(wanted - dispatcher.workers())} of {len(wanted)} workers did not come up "
                           f"within {START_TIMEOUT:.0f} s")
    dispatcher.evaluate(laws[: max(len(names) * 8, len(laws) // 10)], timeout=600)  # every worker fetches the problem
    measured = []
    for _ in range(repeats):
        started = time.perf_counter()
        dispatcher.evaluate(laws, timeout=600)
        measured.append(len(laws) / (time.perf_counter() - started))
    return measured


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="sizes 2 and 8 only, fewer tasks (a smoke run)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="worker counts (default 2 8 32 64)")
    parser.add_argument("--repeats", type=int, default=3, help="timed batches per figure (median)")
    parser.add_argument("--periods", type=int, default=2000, help="periods of the real evaluations")
    parser.add_argument("--real-laws", type=int, default=96, help="laws in a real-evaluation batch")
    parser.add_argument("--real-only", action="store_true", help="only the 1 -> 2 worker speed-up")
    args = parser.parse_args()
    sizes = args.sizes or ([2, 8] if args.quick else [2, 8, 32, 64])
    base = load_config(ROOT / "examples" / "sync.toml").problem
    tiny = shortened(base, 5, 100)
    real = shortened(base, args.periods, 20 * args.periods)
    n_noop = 1000 if args.quick else 4000
    corpus = random_laws(tiny.primitives, n_noop, seed=11)
    settings = DispatchSettings()  # what crystalbox run uses: 4 laws a request, 2 requests in flight
    endpoint = free_tcp_endpoint()
    rows: list[tuple[str, str]] = []
    with Bus.router(endpoint, settings=OPEN_BUS) as bus:
        for evaluator in () if args.real_only else ("noop", "sleep"):
            pool = Pool(endpoint, evaluator)
            try:
                with Dispatcher(bus, tiny, settings=settings) as dispatcher:
                    for size in sizes:
                        pool.grow(size)
                        if evaluator == "noop":
                            laws = corpus
                        else:  # about 2 s of work at the ideal rate
                            laws = corpus[: min(len(corpus), int(2.0 * size / SLEEP_PER_LAW))]
                        measured = rates(dispatcher, pool.names, laws, args.repeats)
                        median = statistics.median(measured)
                        spread = f"{min(measured):,.0f}-{max(measured):,.0f}"
                        if evaluator == "noop":
                            rows.append((f"noop, {size} workers, {len(laws)} tasks", f"{median:,.0f} tasks/s ({spread})"))
                        else:
                            ideal = size / SLEEP_PER_LAW
                            rows.append((f"sleep 50 ms, {size} workers, {len(laws)} tasks",
                                         f"{median:,.0f} tasks/s ({spread}); ideal {ideal:,.0f}, "
                                         f"{100 * median / ideal:.0f} %"))
                        print(f"{rows[-1][0]}: {rows[-1][1]}", file=sys.stderr, flush=True)
            finally:
                pool.close()
        real_laws = random_laws(real.primitives, args.real_laws, seed=12)
        seconds: dict[int, float] = {}
        pool = Pool(endpoint, "fast")
        try:
            with Dispatcher(bus, real, settings=settings) as dispatcher:
                for count in (1, 2):
                    pool.grow(count)
                    measured = rates(dispatcher, pool.names, real_laws, args.repeats)
                    seconds[count] = len(real_laws) / statistics.median(measured)
                    rows.append((f"real evaluations ({args.periods} periods), {count} worker(s), {len(real_laws)} laws",
                                 f"{seconds[count]:.2f} s ({1e3 * seconds[count] / len(real_laws):.1f} ms/law)"))
                    print(f"{rows[-1][0]}: {rows[-1][1]}", file=sys.stderr, flush=True)
        finally:
            pool.close()
        rows.append(("real speed-up, 2 workers over 1", f"{seconds[1] / seconds[2]:.2f}x"))
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
