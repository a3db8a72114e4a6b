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
import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from analysis import analyze, apply_overrides, validate
from analysis.auto07p import auto07p_available, continue_law_with_auto
from analysis.continuation import continue_law
from analysis.report import analysis_record, write_report
from analysis.service import REPORT_DIRECTORY, ServiceSettings, analyze_publication, report_directory
from analysis.service import serve as serve_analysis
from analysis.study import StudySettings, study_law
from coordinator import Progress, RunLogError, format_replay, read_run_log, replay_json
from coordinator.replay import front_publication, publish_replay
from coordinator import run as run_search
from workers.fast import FastEvaluator, fast_trajectory, warm_up
from workers.service import default_worker_id, fast_evaluator, run_workers

from . import __version__
from .bus import BUS_CONFIG_ENV, DEFAULT_ROUTER_ENDPOINT, Bus, run_router
from .config import ProblemConfig, load_config
from .dispatch import Dispatcher, DispatchSettings
from .errors import ConfigError, CrystalboxError, ExpressionError
from .evaluation import Evaluation, evaluate, uncontrolled_amplitudes, with_measure
from .expression import parse_infix
from .frequency import FrequencyMeasure
from .problem import CostKind, Problem
from .processes import stop_processes
from .runlog import ANALYSIS_LOG_NAME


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
    parser.add_argument("--bus-config", metavar="FILE",
                        help=f"bus security settings (TLS, user/password, access control; see deploy/README.md); "
                        f"default ${BUS_CONFIG_ENV}, else an open bus on loopback")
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
    rn.add_argument("--analyze", action="store_true",
                    help="start the analysis service: when the run ends it analyses the final front and writes "
                    "report.md with figures into DIR/analysis")
    rn.add_argument("--analysis-laws", type=int, default=0, metavar="N",
                    help="with --analyze: only the first N laws of the front")
    rn.set_defaults(handler=_run_command)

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
    _namespace_argument(rp)
    rp.set_defaults(handler=_replay_command)

    wo = commands.add_parser(
        "worker",
        help="serve evaluations to whichever coordinator asks",
        description="Start evaluation processes, each with its own Zenoh session, that connect to a router and "
        "evaluate the candidates any coordinator sends them. SIGTERM or Ctrl-C ends them cleanly.",
    )
    wo.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    wo.add_argument("--procs", type=int, default=1, help="number of single-threaded evaluation processes")
    wo.add_argument("--evaluator", choices=["fast", "noop", "sleep"], default="fast",
                    help="the compiled kernel, or a no-op / a 50 ms sleep for measuring the bus")
    _namespace_argument(wo)
    wo.set_defaults(handler=_worker_command)

    ro = commands.add_parser(
        "router", help="run a standalone Zenoh router",
        description="Run a Zenoh router (multicast scouting off) until SIGTERM or Ctrl-C.",
    )
    ro.add_argument("--listen", action="append", metavar="ENDPOINT",
                    help=f"endpoint to listen on; repeat for each interface (default {DEFAULT_ROUTER_ENDPOINT})")
    ro.set_defaults(handler=_router_command)

    an = commands.add_parser(
        "analyze",
        help="analyse a run's final front, or one law: averaging, continuation, bifurcations, report",
        description="With RUN.mcap: study every law of the run's final front (simplification, averaged "
        "equations, equilibria, continuation in the law's constant (or a gain) and in c, folds and Hopf "
        "points, the (c, k) plane, direct-simulation checks, Floquet multipliers) and write report.md with "
        "figures and analysis.mcap. With --law and --problem: the averaged equations, equilibria and "
        "stability of one law; --continue NAME --range LOW:HIGH continues its equilibria; --report DIR "
        "writes the full study of that law.",
    )
    an.add_argument("run_log", nargs="?", metavar="RUN.mcap", help="a finished run's log")
    an.add_argument("--law", help="formula, e.g. '-k*xdot0' (write --law=-k*xdot0)")
    an.add_argument("--problem", help="problem configuration (TOML)")
    _const_argument(an)
    an.add_argument(
        "--set", action="append", type=_constant_assignment, default=[], metavar="NAME=VALUE", dest="overrides",
        help="override a model parameter: c (the coupling), c1, c2, alpha, beta, omega<j>, alpha<j>, beta<j>",
    )
    an.add_argument("--continue", dest="continue_in", metavar="NAME",
                    help="continue the equilibria in NAME: a law constant (k), gamma (a gain on the law), c, c1, "
                    "delta_omega")
    an.add_argument("--range", type=_range, metavar="LOW:HIGH", help="interval of the continuation parameter")
    an.add_argument("--engine", choices=["crystalbox", "auto07p"], default="crystalbox",
                    help="continuation engine: ours (default) or AUTO-07p where installed")
    an.add_argument("--report", metavar="DIR", help="write report.md and figures here "
                    "(default for RUN.mcap: an 'analysis' directory beside it)")
    an.add_argument("--laws", type=int, default=0, metavar="N", help="analyse only the first N laws of the front")
    an.add_argument("--quick", action="store_true",
                    help="skip the families, the (c, k) plane, the Floquet shooting and the Arnold tongue")
    an.add_argument("--connect", metavar="ENDPOINT",
                    help="run the direct simulations on the workers of the router at ENDPOINT")
    _namespace_argument(an)
    an.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    an.set_defaults(handler=_analyze_command)

    sv = commands.add_parser(
        "analysis-service", help="analyse the final fronts published on the bus",
        description="Serve crystalbox/front: every front a run (or `replay --publish`) publishes is analysed "
        "as `crystalbox analyze RUN.mcap` would, the report written beside the run's log.",
    )
    sv.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    sv.add_argument("--out", metavar="DIR", default="analysis",
                    help="report directory for fronts that do not name their run log")
    sv.add_argument("--once", action="store_true", help="exit after the first front")
    sv.add_argument("--quick", action="store_true", help="as for analyze")
    sv.add_argument("--laws", type=int, default=0, metavar="N", help="analyse only the first N laws of a front")
    sv.add_argument("--on-workers", action="store_true",
                    help="run the direct simulations on the workers of this router (a standing deployment); "
                    "default: the compiled kernel in this process")
    _namespace_argument(sv)
    sv.set_defaults(handler=_analysis_service_command)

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


def _range(text: str) -> tuple[float, float]:
    low, sep, high = text.partition(":")
    try:
        bounds = (float(low), float(high))
    except ValueError:
        bounds = None
    if not sep or bounds is None or not all(math.isfinite(b) for b in bounds) or not bounds[0] < bounds[1]:
        raise argparse.ArgumentTypeError(f"expected LOW:HIGH with finite LOW < HIGH, got {text!r}")
    return bounds


def _pair_evaluator(connect: str | None, namespace: str):
    """``evaluate(pairs)`` for the analysis: the compiled kernel here, or the workers at ``connect``.

    Pairs are grouped by problem (one kernel set-up or one dispatcher per problem) and the
    results returned in the order given.
    """
    def evaluate_pairs(pairs):
        groups: dict[Problem, list[int]] = {}
        for i, (problem, _) in enumerate(pairs):
            groups.setdefault(problem, []).append(i)
        results: list[Evaluation | None] = [None] * len(pairs)
        with contextlib.ExitStack() as stack:
            bus = stack.enter_context(Bus.client(connect)) if connect else None
            for problem, indices in groups.items():
                laws = [pairs[i][1] for i in indices]
                if bus is not None:
                    # A deadline: with no worker connected the analysis notes the failure instead of waiting.
                    with Dispatcher(bus, problem, namespace=namespace) as dispatcher:
                        evaluations = dispatcher.evaluate(laws, timeout=ANALYSIS_DISPATCH_TIMEOUT)
                else:
                    evaluations = FastEvaluator(problem).evaluate_many(laws)
                for i, evaluation in zip(indices, evaluations, strict=True):
                    results[i] = evaluation
        return results
    return evaluate_pairs


#: Seconds the analysis waits for the workers to return one problem's simulations.
ANALYSIS_DISPATCH_TIMEOUT = 300.0


def _trajectory(problem: Problem, law):
    return FastEvaluator(problem, flag_quenching=False).trajectory(law)


def _say(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def _service_settings(args: argparse.Namespace) -> ServiceSettings:
    if not args.quick:
        return ServiceSettings(max_laws=args.laws)
    study = StudySettings(family_couplings=(), family_fractions=(), grid=0, two_parameter=False, floquet=None)
    return ServiceSettings(study=study, tongue_detunings=0, tongue_couplings=0, max_laws=args.laws)


def _analyze_command(args: argparse.Namespace) -> int:
    if args.run_log:
        if args.law or args.problem or args.continue_in:
            raise ConfigError("analyze RUN.mcap takes no --law, --problem or --continue (those analyse one law)")
        publication = front_publication(read_run_log(args.run_log))
        directory = Path(args.report) if args.report else Path(args.run_log).parent / REPORT_DIRECTORY
        warm_up()
        result = analyze_publication(publication, directory, settings=_service_settings(args),
                                     evaluate=_pair_evaluator(args.connect, args.namespace), trajectory=_trajectory,
                                     progress=_say, log_path=Path(args.run_log).parent / ANALYSIS_LOG_NAME)
        if args.json:
            print(json.dumps({"report": str(result.report.path), "log": str(result.log),
                              "laws": [analysis_record(s, run_id=result.run_id, source="cli", report=result.report.path)
                                       for s in result.studies]}, indent=1))
        else:
            print(f"{len(result.studies)} law(s) analysed in {result.seconds:.1f} s; report {result.report.path}, "
                  f"log {result.log}")
        return 0
    if not (args.law and args.problem):
        raise ConfigError("analyze needs RUN.mcap, or --law and --problem")
    problem, law = _law_and_problem(args)
    limit = StudySettings().symbolic_size_limit
    if problem.network.size > limit and not args.report:
        # Symbolic averaging takes minutes at N = 10 and does not finish at N = 100.
        raise ConfigError(f"{problem.network.size} oscillators: the averaged equations, equilibria and continuation "
                          f"are derived for networks of at most {limit}; use --report DIR, which gives a linear "
                          "law's closed-form amplitude equations and its predicted Kuramoto r")
    if args.continue_in:
        if args.range is None:
            raise ConfigError("--continue needs --range LOW:HIGH")
        problem = apply_overrides(problem, dict(args.overrides))
        if args.engine == "auto07p":
            available, reason = auto07p_available()
            if not available:
                raise ConfigError(f"--engine auto07p: {reason}")
            result = continue_law_with_auto(problem, law, args.continue_in, args.range)
        else:
            result = continue_law(problem, law, args.continue_in, args.range)
        print(json.dumps(result.to_json(), indent=1) if args.json else _format_continuation(result))
        return 0
    if args.report:
        problem = apply_overrides(problem, dict(args.overrides))
        warm_up()
        settings = _service_settings(args)
        study = study_law(problem, law, settings.study, evaluate=_pair_evaluator(args.connect, args.namespace),
                          trajectory=_trajectory, progress=_say)
        report = write_report(args.report, problem, [study], title=f"Analysis of {args.law} on {problem.name}")
        print(json.dumps(analysis_record(study, run_id="", source="cli", report=report.path), indent=1)
              if args.json else f"report written to {report.path}")
        return 0
    result = analyze(problem, law, dict(args.overrides))
    print(json.dumps(result.to_json(), indent=1) if args.json else result.format_text())
    return 0


def _format_continuation(result) -> str:
    lines = [f"continuation in {result.parameter} over [{result.bounds[0]:g}, {result.bounds[1]:g}] "
             f"({result.engine}): {len(result.branches)} branch(es)"]
    for i, branch in enumerate(result.branches):
        lines.append(f"  branch {i}: {len(branch)} points, {result.parameter} from {branch.values[0]:.6g} to "
                     f"{branch.values[-1]:.6g}, ends: {', '.join(str(e) for e in branch.ends)}")
    lines.append("special points:")
    for point in result.special_points:
        lines.append(f"  {point.kind:<8} {result.parameter} = {point.value:.10g}"
                     f"{'' if point.located else ' (bracketed)'}: {point.meaning}")
    return "\n".join(lines)


def _analysis_service_command(args: argparse.Namespace) -> int:
    warm_up()
    settings = _service_settings(args)

    def handle(publication) -> None:
        directory = report_directory(publication, Path(args.out))
        try:
            evaluate = _pair_evaluator(args.connect if args.on_workers else None, args.namespace)
            analyze_publication(publication, directory, settings=settings, evaluate=evaluate,
                                trajectory=_trajectory, progress=_say)
        except Exception as error:  # the service outlives a front it cannot analyse
            logging.getLogger(__name__).exception("front of run %s not analysed", publication.run_id)
            _say(f"front of run {publication.run_id} not analysed: {error}")

    with Bus.client(args.connect) as bus:
        serve_analysis(bus, handle, receiver=f"analysis-{default_worker_id()}",
                       namespace=args.namespace, once=args.once)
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


_PER_OSCILLATOR_COLUMNS = 4


class _Table:
    """Rows printed as they are computed, in fixed-width columns."""

    def __init__(self, problem: Problem, law_width: int) -> None:
        # A population's Ω and amplitudes do not fit a row: from this size on only the costs.
        self.size = size = problem.network.size if problem.network.size <= _PER_OSCILLATOR_COLUMNS else 0
        cost_names = [
            "length" if kind is CostKind.LENGTH else "Γ1" if kind.value.endswith("freq_diff") else kind.value
            for kind in problem.objectives.costs
        ]
        self.law_width = max(law_width, 3)
        self.columns = (
            [("law", self.law_width)]
            + [(f"Ω{j}", 9) for j in range(size)]
            + [(name, 6 if name == "length" else max(9, len(name))) for name in cost_names]
            + [(f"amp{j}", 9) for j in range(size)]
        )

    def header(self) -> str:
        cells = [name.ljust(width) if i == 0 else name.rjust(width) for i, (name, width) in enumerate(self.columns)]
        line = "  ".join(cells) + "  flags / penalty"
        return f"{line}\n{'-' * len(line)}"

    def row(self, formula: str, evaluation: Evaluation) -> str:
        values = [formula.ljust(self.law_width)]
        numbers = list(evaluation.omega[:self.size]) + list(evaluation.costs) + list(evaluation.amplitude[:self.size])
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
        f"{report.per_second:.0f}/s, {report.workers_alive} workers, best first cost {best}, "
        f"cache hits {report.cache_hits}   ",
        end="", file=sys.stderr, flush=True,
    )


def _run_command(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    if args.measure:
        config = dataclasses.replace(config, problem=with_measure(config.problem, FrequencyMeasure(args.measure)))
    out = args.out or Path("runs") / f"{config.problem.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if args.no_workers:  # show remote workers joining and leaving while the run waits for them
        logging.getLogger("crystalbox.dispatch").setLevel(logging.INFO)
    service = None
    if args.analyze:
        if args.workers == 0:
            raise ConfigError("--analyze receives the front over the bus; it needs workers (not --workers 0)")
        service = _start_analysis_service(args.listen or DEFAULT_ROUTER_ENDPOINT, args.analysis_laws)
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
        f"front written to {result.front_json}, log to {result.run_log}"
    )
    if service is not None:
        _finish_analysis(service, result, args.analysis_laws)
    return 0


def _start_analysis_service(listen: str, laws: int) -> subprocess.Popen:
    """The analysis service as a child process, connecting to the run's embedded router."""
    endpoint = listen.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")
    command = [sys.executable, "-m", "crystalbox.cli", "analysis-service", "--connect", endpoint, "--once",
               "--laws", str(laws)]
    return subprocess.Popen(command)


def _finish_analysis(service: subprocess.Popen, result, laws: int) -> None:
    """Wait for the service to analyse the published front; if nobody took it, analyse the log here."""
    # Receiver names end in <host>-<pid>-<random>: only our own child's receipt means it has the front.
    if any(f"-{service.pid}-" in receipt.receiver for receipt in result.receipts):
        _say(f"the analysis service is analysing the front ({len(result.front)} laws)")
        try:
            status = service.wait()
        except KeyboardInterrupt:
            stop_processes([service], 10.0)
            raise
        if status != 0:
            raise CrystalboxError(f"the analysis service ended with exit status {status}")
        return
    stop_processes([service], 10.0)
    _say("the analysis service did not take the front in time: analysing the run log here")
    args = argparse.Namespace(run_log=str(result.run_log), law=None, problem=None, continue_in=None, report=None,
                              quick=False, laws=laws, connect=None, namespace="", json=False)
    _analyze_command(args)


def _replay_command(args: argparse.Namespace) -> int:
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


def _worker_command(args: argparse.Namespace) -> int:
    return run_workers(args.connect, procs=args.procs, namespace=args.namespace, evaluator=args.evaluator)


def _router_command(args: argparse.Namespace) -> int:
    logging.getLogger("crystalbox.bus").setLevel(logging.INFO)  # where it listens, with what security
    run_router(args.listen or [DEFAULT_ROUTER_ENDPOINT])
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if args.bus_config is not None:
        # Every session (router, coordinator, workers and their child processes) reads it from here.
        os.environ[BUS_CONFIG_ENV] = str(Path(args.bus_config).resolve()) if args.bus_config else ""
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
