"""``crystalbox worker`` and ``crystalbox router``: the bus's standing processes."""

from __future__ import annotations

import argparse
import logging

from ..io.endpoints import DEFAULT_ROUTER_ENDPOINT
from ..io.limits import WorkerLimits, option_of
from .common import add_namespace_argument

# What each limit bounds, for --help (the defaults, and why, are WorkerLimits' docstring).
_LIMIT_HELP = {
    "max_oscillators": ("N", "the most oscillators of a problem"),
    "max_samples": ("N", "the most samples of a simulation, simulation.n_samples"),
    "max_window": ("T", "the longest integration window, simulation.t_end - t_start, in the model's time unit"),
    "max_steps": ("N", "the most integration steps of one simulation, simulation.max_steps"),
    "max_work": ("N", "the most arithmetic of one simulation: max_steps × the vector field's terms, "
                 "N + nonzero couplings + mean-field members"),
    "max_fit_budget": ("N", "the most simulations of one candidate's constant fit, constant_fit.budget"),
    "max_request_work": ("N", "the most arithmetic of one request: its simulations × max_steps × the terms, "
                         "counting one simulation per candidate, the fit budget per fitted one and one to set "
                         "a new problem up"),
    "max_memory_mb": ("MIB", "the most memory one evaluation's arrays may take, in MiB, estimated before "
                      "they are allocated"),
    "max_magnitude": ("X", "the largest |value| of a network's parameters and initial state, and of "
                      "simulation.t_start"),
    "max_nodes": ("N", "the most nodes of a law; the stricter of this and the problem's limit applies"),
    "max_height": ("N", "the greatest height of a law; the stricter of this and the problem's limit applies"),
}


def _shown(default: float) -> str:
    """A default as --help shows it: 1,024 and 100,000 (not 100,000.0)."""
    if isinstance(default, float) and default.is_integer():
        return f"{default:,.0f}"
    return f"{default:,}"


def add_commands(commands) -> None:
    wo = commands.add_parser(
        "worker",
        help="serve evaluations to whichever coordinator asks",
        description="Start evaluation processes, each with its own Zenoh session, that connect to a router and "
        "evaluate the candidates any coordinator sends them. A problem beyond this worker's limits (the --max-* "
        "options) is refused with an error reply naming the field, its value and the limit. With --procs N a "
        "supervisor restarts a process that dies (backoff 1, 2, 4 ... s; given up after 5 deaths in a row). "
        "SIGTERM or Ctrl-C ends them cleanly: the request in hand gets 3 s more, a second signal abandons it.",
    )
    wo.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    wo.add_argument("--procs", type=int, default=1, metavar="N",
                    help="number of single-threaded evaluation processes, kept running by a supervisor")
    wo.add_argument("--worker-id", metavar="ID", help="the worker's id (with --procs 1; default <host>-<pid>-<random>)")
    wo.add_argument("--evaluator", choices=["fast", "noop", "sleep"], default="fast",
                    help="the compiled kernel, or a no-op / a 50 ms sleep for measuring the bus")
    add_namespace_argument(wo)
    limits = wo.add_argument_group("limits", "what this worker accepts of a received problem")
    defaults = WorkerLimits()
    for field, (metavar, what) in _LIMIT_HELP.items():
        default = getattr(defaults, field)
        limits.add_argument(option_of(field), dest=field, type=float if isinstance(default, float) else int,
                            default=default, metavar=metavar, help=f"{what} (default {_shown(default)})")
    wo.set_defaults(handler=worker_command)

    ro = commands.add_parser(
        "router", help="run a standalone Zenoh router",
        description="Run a Zenoh router (multicast scouting off) until SIGTERM or Ctrl-C.",
    )
    ro.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on; repeat for each interface (default {DEFAULT_ROUTER_ENDPOINT})")
    ro.add_argument("--insecure", action="store_true",
                    help="allow a non-loopback endpoint without TLS (anyone who reaches it can read the traffic)")
    ro.set_defaults(handler=router_command)


def worker_command(args: argparse.Namespace) -> int:
    from ..errors import ConfigError
    from ..io.processes import exit_with_parent

    # First: a worker started by a coordinator or a supervisor stops when that process dies,
    # even while it compiles the kernel.
    exit_with_parent()
    from workers.service import run_worker, run_workers

    # Serving, fetching a problem, stopping, restarts: a worker's log (a file when the coordinator starts it) says so.
    logging.getLogger("workers").setLevel(logging.INFO)
    logging.getLogger("crystalbox.io.processes").setLevel(logging.INFO)
    try:
        limits = WorkerLimits(**{field: getattr(args, field) for field in _LIMIT_HELP})
    except ValueError as error:
        raise ConfigError(f"{error} (crystalbox worker --max-*)") from None
    if args.worker_id is not None:
        if args.procs != 1:
            raise ConfigError("--worker-id names one process: it needs --procs 1")
        run_worker(args.connect, namespace=args.namespace, worker_id=args.worker_id, evaluator=args.evaluator,
                   limits=limits)
        return 0
    if args.procs < 1:
        raise ConfigError(f"--procs must be >= 1, got {args.procs}")
    return run_workers(args.connect, procs=args.procs, namespace=args.namespace, evaluator=args.evaluator,
                       limits=limits)


def router_command(args: argparse.Namespace) -> int:
    from ..io.bus import run_router

    logging.getLogger("crystalbox.io.bus").setLevel(logging.INFO)  # where it listens, with what security
    run_router(args.listen or [DEFAULT_ROUTER_ENDPOINT], insecure=args.insecure)
    return 0
