"""Wall time of full GP runs on this machine: evaluations per second and cache hit rate.

Runs ``crystalbox run`` on each preset (the paper's settings and seeds, one worker per
core unless ``--workers``) and prints, per preset, the wall time, the number of
generations, fresh evaluations, evaluations per second, the cache hit rate and the best
first cost on the final front.

    python benchmarks/runs.py examples/sync.toml examples/desync.toml
"""

from __future__ import annotations

import argparse
import tempfile

from coordinator import RunSettings, load_search_config, run
from workers import LocalEvaluator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("presets", nargs="+")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--population", type=int, default=None)
    parser.add_argument("--generations", type=int, default=None)
    args = parser.parse_args()
    for preset in args.presets:
        with tempfile.TemporaryDirectory() as out:
            settings = RunSettings(out_dir=out, workers=args.workers, population=args.population,
                                   generations=args.generations)
            result = run(load_search_config(preset), settings,
                         evaluator=LocalEvaluator() if settings.in_process else None)
        asked = result.evaluations + result.cache_hits
        best = min(member.costs[0] for member in result.front)
        print(
            f"{preset}: {result.seconds:.1f} s wall, {len(result.generations)} generation(s), "
            f"{result.evaluations} evaluations ({result.evaluations / result.seconds:.1f}/s), "
            f"cache hit rate {result.cache_hits / asked:.1%}, best Γ1 {best:.6g}"
            f"{', stopped early' if result.stopped_early else ''}"
        )


if __name__ == "__main__":
    main()
