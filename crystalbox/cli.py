"""The ``crystalbox`` command: the one module that wires the services together.

Sub-commands
------------
``evaluate CONFIG LAW ...``
    Score control laws on a problem with the workers' compiled kernel (or
    ``--evaluator reference``) and print a table (or ``--json``). ``0`` is the
    uncontrolled system; put ``--`` before laws that begin with ``-``.
``analyze --law LAW --problem CONFIG``
    The law's averaged amplitude/phase equations, their equilibria and stability, and
    a synchronisation prediction (``--set NAME=VALUE`` overrides model parameters).
``validate --law LAW --problem CONFIG --point NAME=VALUE,...``
    The averaged prediction against a full simulation at each point.
``run CONFIG``
    The GP search: embedded router, local workers, the final front (``front.json``).
``replay RUN.mcap``
    A run log's settings, generations and front (``--resume`` on ``run`` continues it).
``worker --connect ENDPOINT [--procs N]``, ``router --listen ENDPOINT``
    The bus: evaluation processes and a standalone Zenoh router;
    ``evaluate --connect ENDPOINT`` evaluates through them.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from analysis import analyze, validate
from coordinator import Progress, RunLogError, format_replay, read_run_log, replay_json
from coordinator import run as run_search
from workers.fast import FastEvaluator, warm_up
from workers.service import fast_evaluator, run_workers

from . import __version__
from .bus import DEFAULT_ROUTER_ENDPOINT, Bus, run_router
from .config import ProblemConfig, load_config
from .dispatch import Dispatcher, DispatchSettings
from .errors import CrystalboxError, ExpressionError
from .evaluation import Evaluation, evaluate, uncontrolled_amplitudes, with_measure
from .expression import parse_infix
from .frequency import FrequencyMeasure
from .problem import CostKind, Problem


def _constant_assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not sep or not name.strip() or not math.isfinite(number):
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with a finite number, got {text!r}")
    return name.strip(), number


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crystalbox", description="Explainable machine-learning control: find control laws, prove them robust."
    )
    parser.add_argument("--version", action="version", version=f"crystalbox {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    ev = commands.add_parser(
        "evaluate",
        help="score control laws on a problem",
        description="Score control laws on a problem. "
        "The law 0 is the uncontrolled system; write '--' before laws that begin with '-'.",
    )
    ev.add_argument("config", help="problem configuration (TOML), e.g. examples/sync.toml")
    ev.add_argument("laws", nargs="+", metavar="LAW", help="formula, e.g. '-xdot0' or 'cos(xdot1)'")
    ev.add_argument("--measure", choices=[m.value for m in FrequencyMeasure], help="override measure.kind")
    _const_argument(ev)
    ev.add_argument(
        "--evaluator", choices=["fast", "reference"], default="fast",
        help="the workers' compiled kernel (default) or the scipy reference (seconds per law)",
    )
    ev.add_argument("--json", action="store_true", help="print one JSON array instead of a table")
    ev.add_argument("--connect", metavar="ENDPOINT", help="evaluate on the workers of the router at ENDPOINT")
    _namespace_argument(ev)
    ev.set_defaults(handler=_evaluate_command)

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
    rn.add_argument("--measure", choices=[m.value for m in FrequencyMeasure], help="override measure.kind")
    rn.add_argument("--resume", metavar="RUN.mcap",
                    help="continue a killed run from its last complete generation (same config and overrides)")
    rn.set_defaults(handler=_run_command)

    rp = commands.add_parser(
        "replay", help="summarise a run log",
        description="Print a run's settings, a per-generation table and the final front from its MCAP log "
        "(a log cut short by a crash is read up to its last complete generation).",
    )
    rp.add_argument("run_log", metavar="RUN.mcap")
    rp.add_argument("--generation", type=int, metavar="G", help="show generation G's front")
    rp.add_argument("--json", action="store_true", help="print one JSON object")
    rp.set_defaults(handler=_replay_command)

    wo = commands.add_parser(
        "worker",
        help="serve evaluations to whichever coordinator asks",
        description="Start evaluation processes, each with its own Zenoh session, that connect to a router and "
        "evaluate the candidates any coordinator sends them. SIGTERM or Ctrl-C ends them cleanly.",
    )
    wo.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    wo.add_argument("--procs", type=int, default=1, help="number of single-threaded evaluation processes")
    wo.add_argument("--evaluator", choices=["fast", "noop"], default="fast",
                    help="the compiled kernel, or a no-op for measuring the bus")
    _namespace_argument(wo)
    wo.set_defaults(handler=_worker_command)

    ro = commands.add_parser(
        "router", help="run a standalone Zenoh router",
        description="Run a Zenoh router (multicast scouting off) until SIGTERM or Ctrl-C.",
    )
    ro.add_argument("--listen", default=DEFAULT_ROUTER_ENDPOINT, metavar="ENDPOINT",
                    help=f"endpoint to listen on (default {DEFAULT_ROUTER_ENDPOINT})")
    ro.set_defaults(handler=_router_command)

    an = commands.add_parser(
        "analyze",
        help="averaged equations, equilibria and stability of a law",
        description="Fold and classify a control law, derive the averaged amplitude/phase equations of the "
        "controlled network, find their equilibria and stability, and predict synchronisation.",
    )
    _law_arguments(an)
    an.add_argument(
        "--set", action="append", type=_constant_assignment, default=[], metavar="NAME=VALUE", dest="overrides",
        help="override a model parameter: c (the coupling), c1, c2, alpha, beta, omega<j>, alpha<j>, beta<j>",
    )
    an.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    an.set_defaults(handler=_analyze_command)

    va = commands.add_parser(
        "validate",
        help="compare the averaged prediction with full simulations",
        description="At each --point (model parameters overridden by name) compare the averaged system's "
        "prediction (synchronised or not, stationary amplitudes) with a reference simulation of the full "
        "oscillators.",
    )
    _law_arguments(va)
    va.add_argument(
        "--point", action="append", type=_point, default=[], metavar="NAME=VALUE[,NAME=VALUE...]",
        help="one parameter point; repeatable (default: the problem as given)",
    )
    va.set_defaults(handler=_validate_command)
    return parser


def _namespace_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--namespace", default="", help="key prefix, so that deployments can share a router")


def _const_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--const", action="append", type=_constant_assignment, default=[], metavar="NAME=VALUE",
        help="value of a constant (default 1.0, the paper's initial guess); repeatable",
    )


def _law_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--law", required=True, help="formula, e.g. '-k*xdot0' (write --law=-k*xdot0)")
    parser.add_argument("--problem", required=True, help="problem configuration (TOML)")
    _const_argument(parser)


def _parse_laws(formulas: Sequence[str], config: ProblemConfig, assignments: Sequence[tuple[str, float]]):
    """Laws typed on the command line, with the --const values checked against the problem."""
    problem = config.problem
    constants = dict(assignments)
    for name in constants:
        if name not in problem.primitives.constants:
            raise ExpressionError(f"--const {name}=...: no constant {name!r} (constants: "
                                  f"{', '.join(problem.primitives.constants) or 'none'})")
    return [
        parse_infix(formula, problem.primitives, constants, limits=problem.limits,
                    default_constant=config.gp.initial_constant)
        for formula in formulas
    ]


def _point(text: str) -> dict[str, float]:
    if not text.strip():
        return {}
    return dict(_constant_assignment(part) for part in text.split(","))


def _law_and_problem(args: argparse.Namespace):
    config = load_config(args.problem)
    (law,) = _parse_laws([args.law], config, args.const)
    return config.problem, law


def _analyze_command(args: argparse.Namespace) -> int:
    problem, law = _law_and_problem(args)
    result = analyze(problem, law, dict(args.overrides))
    print(json.dumps(result.to_json(), indent=1) if args.json else result.format_text())
    return 0


def _validate_command(args: argparse.Namespace) -> int:
    problem, law = _law_and_problem(args)
    report = validate(problem, law, args.point or [{}])
    print(report.format_text())
    return 0


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def evaluation_record(formula: str, evaluation: Evaluation, elapsed_ms: float) -> dict:
    """The JSON object ``crystalbox evaluate --json`` prints for one law."""
    return {
        "law": formula,
        "length": evaluation.law.length,
        "omega": [_finite_or_none(w) for w in evaluation.omega],
        "amplitude": [_finite_or_none(a) for a in evaluation.amplitude],
        "costs": list(evaluation.costs),
        "flags": list(evaluation.flags),
        "penalty": evaluation.penalty,
        "elapsed_ms": elapsed_ms,
    }


class _Table:
    """Rows printed as they are computed, in fixed-width columns."""

    def __init__(self, problem: Problem, law_width: int) -> None:
        size = problem.network.size
        cost_names = ["Γ1" if kind is not CostKind.LENGTH else "length" for kind in problem.objectives.costs]
        self.law_width = max(law_width, 3)
        self.columns = (
            [("law", self.law_width)]
            + [(f"Ω{j}", 9) for j in range(size)]
            + [(name, 9 if name == "Γ1" else 6) for name in cost_names]
            + [(f"amp{j}", 9) for j in range(size)]
        )

    def header(self) -> str:
        cells = [name.ljust(width) if i == 0 else name.rjust(width) for i, (name, width) in enumerate(self.columns)]
        line = "  ".join(cells) + "  flags / penalty"
        return f"{line}\n{'-' * len(line)}"

    def row(self, formula: str, evaluation: Evaluation) -> str:
        values = [formula.ljust(self.law_width)]
        numbers = list(evaluation.omega) + list(evaluation.costs) + list(evaluation.amplitude)
        for (name, width), value in zip(self.columns[1:], numbers, strict=True):
            if name == "length":
                values.append(f"{int(value)}".rjust(width))
            elif math.isnan(value):
                values.append("-".rjust(width))
            else:
                values.append(f"{value:.4g}".rjust(width) if name.startswith("amp") else f"{value:.6f}".rjust(width))
        notes = list(evaluation.flags)
        if evaluation.penalty:
            notes.append(f"PENALTY {evaluation.penalty}: {evaluation.penalty_message}")
        return "  ".join(values) + "  " + ", ".join(notes)


def _local_evaluations(problem: Problem, laws, evaluator: str):
    """(evaluation, elapsed ms) per law, in this process."""
    # Compilation and the quenching yardstick (the uncontrolled system) are start-up,
    # outside the per-law timings.
    if evaluator == "fast":
        warm_up()
        score = FastEvaluator(problem).evaluate
    else:
        uncontrolled_amplitudes(problem)
        score = functools.partial(evaluate, problem)
    for law in laws:
        started = time.perf_counter()
        evaluation = score(law)
        yield evaluation, 1000.0 * (time.perf_counter() - started)


def _bus_evaluations(problem: Problem, laws, connect: str, namespace: str):
    """(evaluation, ms of the request that carried it) per law, from the workers at ``connect``."""
    settings = DispatchSettings(batch_size=1)  # one law per request, so its duration is its own
    with Bus.client(connect) as bus, Dispatcher(bus, problem, namespace=namespace, settings=settings) as dispatcher:
        outcomes = dispatcher.evaluate_outcomes(laws)
    for outcome in outcomes:
        yield outcome.evaluation, 1000.0 * outcome.duration


def _evaluate_command(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    problem = config.problem
    if args.measure:
        problem = with_measure(problem, FrequencyMeasure(args.measure))
    laws = _parse_laws(args.laws, config, args.const)
    if args.connect:
        results = _bus_evaluations(problem, laws, args.connect, args.namespace)
    else:
        results = _local_evaluations(problem, laws, args.evaluator)
    table = None if args.json else _Table(problem, max(len(f) for f in args.laws))
    if table:
        print(table.header(), flush=True)
    records = []
    for formula, (evaluation, elapsed_ms) in zip(args.laws, results, strict=True):
        if table:
            print(table.row(formula, evaluation), flush=True)
        else:
            records.append(evaluation_record(formula, evaluation, elapsed_ms))
    if not table:
        print(json.dumps(records, indent=1))
    return 0


def _show_progress(report: Progress) -> None:
    best = "-" if report.best_first_cost is None else f"{report.best_first_cost:.6g}"
    print(
        f"\rgeneration {report.generation}: {report.done}/{report.total} evaluated, "
        f"{report.per_second:.0f}/s, {report.workers_alive} workers, best Γ1 {best}, "
        f"cache hits {report.cache_hits}   ",
        end="", file=sys.stderr, flush=True,
    )


def _run_command(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.measure:
        config = dataclasses.replace(config, problem=with_measure(config.problem, FrequencyMeasure(args.measure)))
    out = args.out or Path("runs") / f"{config.problem.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    result = run_search(
        config, out_dir=out, workers=args.workers, population=args.population, generations=args.generations,
        seed=args.seed, listen=args.listen, no_workers=args.no_workers, progress=_show_progress,
        local_evaluator=fast_evaluator, resume=args.resume,
        config_toml=Path(args.config).read_text(encoding="utf-8"),
    )
    print(file=sys.stderr)
    print(result.front_table.read_text(), end="")
    print(
        f"{len(result.generations)} generation(s), {result.evaluations} evaluations, {result.cache_hits} cache hits, "
        f"{result.seconds:.1f} s{' (stopped early: target reached)' if result.stopped_early else ''}; "
        f"front written to {result.front_json}, log to {result.front_json.with_name('run.mcap')}"
    )
    return 0


def _replay_command(args: argparse.Namespace) -> int:
    log = read_run_log(args.run_log)
    if args.json:
        print(json.dumps(replay_json(log), indent=1))
        return 0
    try:
        print(format_replay(log, generation=args.generation), end="")
    except ValueError as error:
        raise RunLogError(str(error)) from None
    return 0


def _worker_command(args: argparse.Namespace) -> int:
    return run_workers(args.connect, procs=args.procs, namespace=args.namespace, evaluator=args.evaluator)


def _router_command(args: argparse.Namespace) -> int:
    run_router(args.listen)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.handler(args)
    except (CrystalboxError, OSError) as error:
        print(f"crystalbox: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("crystalbox: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader (| head) went away: nothing left to say
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
