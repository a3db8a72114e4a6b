"""Seconds per Floquet computation (transient, section returns, shooting) and its verdicts.

For the sync preset's table laws and ``-k*xdot0`` on the desync preset at several k,
run :func:`analysis.floquet.floquet` ``--repeat`` times on one core and print the median
wall time with the status, period, largest non-trivial multiplier and Newton iterations.
With ``--scan`` it also brackets, by bisection in k on the desync preset, the value where
the locked orbit of the full system loses stability.

    python benchmarks/floquet.py --repeat 3 --transient 1000 --scan
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from analysis.floquet import FloquetSettings, floquet
from crystalbox import load_config, parse_infix
from crystalbox.corpus import SYNC_TABLE_LAWS

ROOT = Path(__file__).resolve().parent.parent


def _row(label: str, problem, law, settings: FloquetSettings, repeat: int) -> None:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        result = floquet(problem, law, settings)
        times.append(time.perf_counter() - start)
    largest = max((abs(m) for m in result.nontrivial_multipliers), default=float("nan"))
    print(
        f"{label:<28} {result.status.code:<15} T={result.period:<12.8g} max|μ|={largest:<10.6g} "
        f"newton={result.newton_iterations:<3d} {statistics.median(times):6.2f} s (median of {repeat})"
    )


def main(repeat: int, transient: float, scan: bool) -> None:
    settings = FloquetSettings(transient=transient)
    sync = load_config(ROOT / "examples" / "sync.toml").problem
    desync = load_config(ROOT / "examples" / "desync.toml").problem
    print(f"transient {transient:g}, rtol {settings.rtol:g}, shooting tolerance {settings.newton_tolerance:g}")
    for formula in ("0", *SYNC_TABLE_LAWS):
        _row(f"sync  {formula}", sync, parse_infix(formula, sync.primitives), settings, repeat)
    for k in (0.0, 0.02, 0.05, 0.1):
        _row(f"desync -k*xdot0 k={k:g}", desync, parse_infix("-k*xdot0", desync.primitives, {"k": k}), settings, repeat)
    if scan:
        low, high = 0.02, 0.05  # unlocked at 0.02, locked at 0.05 (see the rows above)
        long_transient = FloquetSettings(transient=max(transient, 3000.0))
        start = time.perf_counter()
        for _ in range(8):
            middle = 0.5 * (low + high)
            result = floquet(desync, parse_infix("-k*xdot0", desync.primitives, {"k": middle}), long_transient)
            if result.stable:
                high = middle
            else:
                low = middle
        print(f"desync -k*xdot0: stable locked orbit for k >= {high:.5f}, none stable at k = {low:.5f} "
              f"({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--transient", type=float, default=1000.0)
    parser.add_argument("--scan", action="store_true", help="bisect the loss of the stable locked orbit in k")
    arguments = parser.parse_args()
    main(arguments.repeat, arguments.transient, arguments.scan)
