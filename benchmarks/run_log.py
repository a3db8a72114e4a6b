"""Overhead of the MCAP run log on a full GP run, and the log's size per 10 000 evaluations.

Runs the preset (default ``examples/sync.toml``, its own seed) ``--repeats`` times in each
of three ways: without a log (``run(log=False)``), with the log, and with the log and the
final front's trajectories (``/trajectory``, as ``crystalbox run`` does), rotating the
order so that all three see the same machine load. It prints the median wall time of
each and their ratios to the run without a log, the log's size scaled to 10 000
evaluations (per candidate asked for, each of which has an /evaluation message, and per
fresh evaluation; from the log without trajectories) and what the trajectories add per
front law::

    python benchmarks/run_log.py                       # sync preset, 3 runs of each
    python benchmarks/run_log.py examples/desync.toml --repeats 5 --workers 2

All runs must find the same front (same seed); the benchmark checks it. Timings on a
shared machine are noisy: compare the medians of one invocation only.
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, this file's directory comes first on sys.path, and this file would stand
# in for the standard library's ``logging`` everywhere: take the directory off first.
if sys.path and Path(sys.path[0] or ".").resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402

from coordinator import RunSettings, load_search_config, run  # noqa: E402
from crystalbox.io.bus import free_tcp_endpoint  # noqa: E402
from workers import LocalEvaluator  # noqa: E402
from workers.fast import fast_trajectory  # noqa: E402


VARIANTS = ("no log", "log", "log + trajectories")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("preset", nargs="?", default=str(ROOT / "examples" / "sync.toml"))
    parser.add_argument("--repeats", type=int, default=3, help="runs of each variant")
    parser.add_argument("--workers", type=int, default=None, help="as `crystalbox run --workers` (default per core)")
    args = parser.parse_args()
    config = load_search_config(args.preset)
    timings: dict[str, list[float]] = {variant: [] for variant in VARIANTS}
    shares: dict[str, list[float]] = {variant: [] for variant in VARIANTS[1:]}  # log_seconds / wall time
    fronts: set[bytes] = set()
    sizes: dict[str, tuple[int, int, int, int]] = {}  # variant -> (bytes, asked, fresh, front size)
    for repeat in range(args.repeats):
        order = VARIANTS[repeat % 3:] + VARIANTS[:repeat % 3]
        for variant in order:
            with tempfile.TemporaryDirectory() as out:
                settings = RunSettings(out_dir=out, workers=args.workers, listen=free_tcp_endpoint(),
                                       log=variant != "no log")
                result = run(config, settings, evaluator=LocalEvaluator() if settings.in_process else None,
                             trajectory=fast_trajectory if variant == "log + trajectories" else None)
                fronts.add(result.front_json.read_bytes())
                timings[variant].append(result.seconds)
                if result.run_log is not None:
                    shares[variant].append(result.log_seconds / result.seconds)
                    sizes[variant] = (result.run_log.stat().st_size, result.evaluations + result.cache_hits,
                                      result.evaluations, len(result.front))
            print(f"repeat {repeat + 1}, {variant}: {result.seconds:.2f} s, {len(result.generations)} "
                  f"generation(s), {result.evaluations} fresh evaluations, {result.log_seconds:.3f} s logging",
                  flush=True)
    if len(fronts) != 1:
        raise SystemExit("the runs found different fronts: the comparison is void")
    medians = {variant: statistics.median(values) for variant, values in timings.items()}
    base = medians["no log"]
    print(f"{args.preset}, {args.repeats} runs of each, workers {args.workers or 'per core'}: median "
          + ", ".join(f"{variant} {medians[variant]:.2f} s" for variant in VARIANTS) + "; ratios to no log: "
          + ", ".join(f"{variant} {medians[variant] / base:.3f}" for variant in VARIANTS[1:]))
    print("time spent logging on the run's thread (RunResult.log_seconds), median share of the wall time: "
          + ", ".join(f"{variant} {100 * statistics.median(values):.2f} %" for variant, values in shares.items()))
    size, asked, fresh, front = sizes["log"]
    with_trajectories = sizes["log + trajectories"][0]
    print(f"run.mcap without trajectories: {size / 1e6:.3f} MB for {asked} candidates asked ({fresh} fresh): "
          f"{size / asked * 1e4 / 1e6:.2f} MB per 10 000 asked, {size / fresh * 1e4 / 1e6:.2f} MB per 10 000 fresh; "
          f"trajectories add {(with_trajectories - size) / 1e6:.3f} MB for {front} front law(s) "
          f"({(with_trajectories - size) / max(front, 1) / 1e3:.0f} kB each)")


if __name__ == "__main__":
    main()
