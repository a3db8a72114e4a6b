"""Start-up time of the command line, against the bare interpreter, in one run.

``crystalbox --version`` and ``--help`` build the whole parser but load no service (the
handlers import theirs when they run): the goal is < 0.3 s on this machine. For scale it
also times ``python -c pass`` (the floor: the interpreter alone) and the import of the
science core (``crystalbox.evaluation``, what a command that evaluates loads first).
Each command runs ``--repeats`` times, interleaved so that all see the same machine load;
the medians and their ratios to the floor are printed::

    python benchmarks/cli_startup.py --repeats 21
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

GOAL_SECONDS = 0.3


def _commands() -> dict[str, list[str]]:
    script = Path(sys.executable).with_name("crystalbox")
    crystalbox = [str(script)] if script.exists() else [shutil.which("crystalbox") or "crystalbox"]
    return {
        "python -c pass": [sys.executable, "-c", "pass"],
        "crystalbox --version": [*crystalbox, "--version"],
        "crystalbox --help": [*crystalbox, "--help"],
        "import crystalbox.evaluation": [sys.executable, "-c", "import crystalbox.evaluation"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    commands = _commands()
    times: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.repeats):
        for name, command in commands.items():
            started = time.perf_counter()
            subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
            times[name].append(time.perf_counter() - started)
    floor = statistics.median(times["python -c pass"])
    print(f"{'command':<30} {'median s':>9} {'min s':>7} {'× floor':>8}")
    for name, samples in times.items():
        median = statistics.median(samples)
        print(f"{name:<30} {median:9.3f} {min(samples):7.3f} {median / floor:8.1f}")
    version = statistics.median(times["crystalbox --version"])
    verdict = "meets" if version < GOAL_SECONDS else "misses"
    print(f"crystalbox --version: median {version:.3f} s, {verdict} the goal of {GOAL_SECONDS} s")
    return 0 if version < GOAL_SECONDS else 1


if __name__ == "__main__":
    sys.exit(main())
