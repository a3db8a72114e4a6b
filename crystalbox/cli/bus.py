"""``crystalbox worker`` and ``crystalbox router``: the bus's standing processes."""

from __future__ import annotations

import argparse
import logging

from ..io.endpoints import DEFAULT_ROUTER_ENDPOINT
from .common import add_namespace_argument


def add_commands(commands) -> None:
    wo = commands.add_parser(
        "worker",
        help="serve evaluations to whichever coordinator asks",
        description="Start evaluation processes, each with its own Zenoh session, that connect to a router and "
        "evaluate the candidates any coordinator sends them. SIGTERM or Ctrl-C ends them cleanly.",
    )
    wo.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    wo.add_argument("--procs", type=int, default=1, help="number of single-threaded evaluation processes")
    wo.add_argument("--worker-id", metavar="ID", help="the worker's id (with --procs 1; default <host>-<pid>-<random>)")
    wo.add_argument("--evaluator", choices=["fast", "noop", "sleep"], default="fast",
                    help="the compiled kernel, or a no-op / a 50 ms sleep for measuring the bus")
    add_namespace_argument(wo)
    wo.set_defaults(handler=worker_command)

    ro = commands.add_parser(
        "router", help="run a standalone Zenoh router",
        description="Run a Zenoh router (multicast scouting off) until SIGTERM or Ctrl-C.",
    )
    ro.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on; repeat for each interface (default {DEFAULT_ROUTER_ENDPOINT})")
    ro.set_defaults(handler=router_command)


def worker_command(args: argparse.Namespace) -> int:
    from workers.service import run_worker, run_workers

    from ..errors import ConfigError

    # Serving, fetching a problem, stopping: a worker's log (a file when the coordinator starts it) says so.
    logging.getLogger("workers").setLevel(logging.INFO)
    if args.worker_id is not None:
        if args.procs != 1:
            raise ConfigError("--worker-id names one process: it needs --procs 1")
        run_worker(args.connect, namespace=args.namespace, worker_id=args.worker_id, evaluator=args.evaluator)
        return 0
    if args.procs < 1:
        raise ConfigError(f"--procs must be >= 1, got {args.procs}")
    return run_workers(args.connect, procs=args.procs, namespace=args.namespace, evaluator=args.evaluator)


def router_command(args: argparse.Namespace) -> int:
    from ..io.bus import run_router

    logging.getLogger("crystalbox.io.bus").setLevel(logging.INFO)  # where it listens, with what security
    run_router(args.listen or [DEFAULT_ROUTER_ENDPOINT])
    return 0
