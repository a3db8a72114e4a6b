"""``crystalbox run`` (the GP search) and ``crystalbox replay`` (its log)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from ..io.endpoints import DEFAULT_ROUTER_ENDPOINT
from .common import add_measure_argument, add_namespace_argument, say


def add_commands(commands) -> None:
    rn = commands.add_parser(
        "run",
        help="run the GP search: embedded router, local workers, the final front",
        description="Run the NSGA-II genetic-programming search of a problem: host a Zenoh router, start one "
        "worker per core (or --workers N), evaluate generation after generation, print the final front and "
        "write it to the run directory (front.json, front.txt).",
    )
    rn.add_argument("config", help="problem configuration (TOML), e.g. examples/sync.toml")
    rn.add_argument("--population", type=int, help="override gp.population")
    rn.add_argument("--generations", type=int, help="override gp.generations")
    rn.add_argument("--seed", type=int, help="override gp.seed")
    rn.add_argument("--workers", type=int, help="local worker processes (default one per core; 0 = in this process)")
    rn.add_argument("--out", metavar="DIR", help="run directory (default runs/<name>-<time>)")
    rn.add_argument("--listen", metavar="ENDPOINT", help=f"embedded router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")
    rn.add_argument("--no-workers", action="store_true", help="start no local worker; wait for remote ones")
    add_measure_argument(rn)
    rn.add_argument("--resume", metavar="RUN.mcap",
                    help="continue a killed run from its last complete generation (same config and overrides)")
    rn.add_argument("--analyze", action="store_true",
                    help="start the analysis service: when the run ends it analyses the final front and writes "
                    "report.md with figures into DIR/analysis")
    rn.add_argument("--analysis-laws", type=int, default=0, metavar="N",
                    help="with --analyze: only the first N laws of the front")
    rn.set_defaults(handler=run_command)

    rp = commands.add_parser(
        "replay", help="summarise a run log",
        description="Print a run's settings, a per-generation table and the final front from its MCAP log "
        "(a log cut short by a crash is read up to its last complete generation).",
    )
    rp.add_argument("run_log", metavar="RUN.mcap")
    rp.add_argument("--generation", type=int, metavar="G", help="show generation G's front")
    rp.add_argument("--json", action="store_true", help="print one JSON object")
    rp.add_argument("--publish", action="store_true",
                    help="re-publish the final front on the bus, as if the run had just ended "
                    "(a running analysis service picks it up)")
    rp.add_argument("--connect", default=DEFAULT_ROUTER_ENDPOINT, metavar="ENDPOINT",
                    help=f"with --publish: the router (default {DEFAULT_ROUTER_ENDPOINT})")
    add_namespace_argument(rp)
    rp.set_defaults(handler=replay_command)


def _show_progress(report) -> None:
    best = "-" if report.best_first_cost is None else f"{report.best_first_cost:.6g}"
    print(
        f"\rgeneration {report.generation}: {report.done}/{report.total} evaluated, "
        f"{report.per_second:.0f}/s, {report.workers_alive} workers, best first cost {best}, "
        f"cache hits {report.cache_hits}   ",
        end="", file=sys.stderr, flush=True,
    )


def run_command(args: argparse.Namespace) -> int:
    from coordinator import run as run_search
    from workers.fast import fast_trajectory
    from workers.service import fast_evaluator

    from ..config import load_config
    from ..evaluation import with_measure
    from ..frequency import FrequencyMeasure
    from ..io.processes import stop_processes
    from .analysis import finish_analysis, start_analysis_service

    config = load_config(args.config)
    if args.measure:
        config = dataclasses.replace(config, problem=with_measure(config.problem, FrequencyMeasure(args.measure)))
    out = args.out or Path("runs") / f"{config.problem.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if args.no_workers:  # show remote workers joining and leaving while the run waits for them
        logging.getLogger("crystalbox.io.dispatch").setLevel(logging.INFO)
    service = None
    if args.analyze:
        if args.workers == 0:
            from ..errors import ConfigError

            raise ConfigError("--analyze receives the front over the bus; it needs workers (not --workers 0)")
        service = start_analysis_service(args.listen or DEFAULT_ROUTER_ENDPOINT, args.analysis_laws)
    try:
        result = run_search(
            config, out_dir=out, workers=args.workers, population=args.population, generations=args.generations,
            seed=args.seed, listen=args.listen, no_workers=args.no_workers, progress=_show_progress,
            local_evaluator=fast_evaluator, resume=args.resume,
            config_toml=Path(args.config).read_text(encoding="utf-8"), trajectory_function=fast_trajectory,
        )
    except BaseException:
        if service is not None:
            stop_processes([service], 10.0)
        raise
    print(file=sys.stderr)
    print(result.front_table.read_text(), end="")
    print(
        f"{len(result.generations)} generation(s), {result.evaluations} evaluations, {result.cache_hits} cache hits, "
        f"{result.seconds:.1f} s{' (stopped early: target reached)' if result.stopped_early else ''}; "
        f"front written to {result.front_json}, log to {result.run_log}",
        flush=True,
    )
    if service is not None:
        finish_analysis(service, result, args.analysis_laws)
    return 0


def replay_command(args: argparse.Namespace) -> int:
    from coordinator import RunLogError, format_replay, read_run_log, replay_json
    from coordinator.replay import publish_replay

    log = read_run_log(args.run_log)
    if args.publish:
        receipts = publish_replay(log, args.connect, namespace=args.namespace)
        taken = ", ".join(r.receiver for r in receipts) or "no receiver answered"
        print(f"final front of run {log.run_id} published on {args.connect}: {taken}")
        return 0
    if args.json:
        print(json.dumps(replay_json(log), indent=1))
        return 0
    try:
        print(format_replay(log, generation=args.generation), end="")
    except ValueError as error:
        raise RunLogError(str(error)) from None
    return 0
