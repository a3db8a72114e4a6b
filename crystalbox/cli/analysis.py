"""``crystalbox analyze``, ``crystalbox validate`` and ``crystalbox analysis-service``."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import subprocess
import sys
from pathlib import Path

from .common import (
    add_const_argument,
    add_law_arguments,
    add_namespace_argument,
    constant_assignment,
    law_and_problem,
    say,
)

#: Seconds the analysis waits for the workers to return one problem's simulations.
ANALYSIS_DISPATCH_TIMEOUT = 300.0


def _crystalbox_engine():
    from analysis.continuation import CRYSTALBOX

    return CRYSTALBOX


def _auto07p_engine():
    from analysis.auto07p import AutoEngine

    return AutoEngine()


#: ``--engine NAME`` → a function making the engine (imported only when the command runs).
#: The engine itself reports what it needs and lacks (AUTO-07p: the package, gfortran).
ENGINES = {"crystalbox": _crystalbox_engine, "auto07p": _auto07p_engine}


def _point(text: str) -> dict[str, float]:
    if not text.strip():
        return {}
    return dict(constant_assignment(part) for part in text.split(","))


def _range(text: str) -> tuple[float, float]:
    low, sep, high = text.partition(":")
    try:
        bounds = (float(low), float(high))
    except ValueError:
        bounds = None
    if not sep or bounds is None or not all(math.isfinite(b) for b in bounds) or not bounds[0] < bounds[1]:
        raise argparse.ArgumentTypeError(f"expected LOW:HIGH with finite LOW < HIGH, got {text!r}")
    return bounds


def add_commands(commands) -> None:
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
    an.add_argument("--law", help="formula, e.g. '-k*xdot0'")
    an.add_argument("--problem", help="problem configuration (TOML)")
    add_const_argument(an)
    an.add_argument(
        "--set", action="append", type=constant_assignment, default=[], metavar="NAME=VALUE", dest="overrides",
        help="override a model parameter: c (the coupling), c1, c2, alpha, beta, omega<j>, alpha<j>, beta<j>",
    )
    an.add_argument("--continue", dest="continue_in", metavar="NAME",
                    help="continue the equilibria in NAME: a law constant (k), gamma (a gain on the law), c, c1, "
                    "delta_omega")
    an.add_argument("--range", type=_range, metavar="LOW:HIGH", help="interval of the continuation parameter")
    an.add_argument("--engine", choices=sorted(ENGINES), default="crystalbox",
                    help="engine of the one-parameter continuations (--continue, and --report with --law): "
                    "ours (default) or AUTO-07p where installed")
    an.add_argument("--report", metavar="DIR", help="write report.md and figures here "
                    "(default for RUN.mcap: an 'analysis' directory beside it)")
    an.add_argument("--laws", type=int, default=0, metavar="N", help="analyse only the first N laws of the front")
    an.add_argument("--quick", action="store_true",
                    help="skip the families, the (c, k) plane, the Floquet shooting and the Arnold tongue")
    an.add_argument("--connect", metavar="ENDPOINT",
                    help="run the direct simulations on the workers of the router at ENDPOINT")
    add_namespace_argument(an)
    an.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    an.set_defaults(handler=analyze_command)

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
    add_namespace_argument(sv)
    sv.set_defaults(handler=analysis_service_command)

    va = commands.add_parser(
        "validate",
        help="compare the averaged prediction with full simulations",
        description="At each --point (model parameters overridden by name) compare the averaged system's "
        "prediction (synchronised or not, stationary amplitudes) with a reference simulation of the full "
        "oscillators.",
    )
    add_law_arguments(va)
    va.add_argument(
        "--point", action="append", type=_point, default=[], metavar="NAME=VALUE[,NAME=VALUE...]",
        help="one parameter point; repeatable (default: the problem as given)",
    )
    va.set_defaults(handler=validate_command)


@contextlib.contextmanager
def _evaluator(connect: str | None, namespace: str):
    """The analysis' :class:`~crystalbox.evaluator.Evaluator`: the compiled kernel here, or the workers at ``connect``."""
    if connect is None:
        from workers import LocalEvaluator

        yield LocalEvaluator()
        return
    from ..io.bus import Bus
    from ..io.dispatch import DispatchedEvaluator

    # A deadline: with no worker connected the analysis records the failed stage instead of waiting.
    with Bus.client(connect) as bus, DispatchedEvaluator(bus, namespace=namespace,
                                                         timeout=ANALYSIS_DISPATCH_TIMEOUT) as evaluator:
        yield evaluator


def _trajectory(problem, law):
    from workers.fast import FastEvaluator

    return FastEvaluator(problem, flag_quenching=False).trajectory(law)


def _service_settings(quick: bool, laws: int, *, engine=None):
    from analysis.service import ServiceSettings
    from analysis.study import StudySettings

    if not quick:
        return ServiceSettings(study=StudySettings(engine=engine), max_laws=laws)
    study = StudySettings(family_couplings=(), family_fractions=(), grid=0, two_parameter=False, floquet=None,
                          engine=engine)
    return ServiceSettings(study=study, tongue_detunings=0, tongue_couplings=0, max_laws=laws)


def analyze_run_log(run_log: str | Path, *, report: str | Path | None = None, quick: bool = False, laws: int = 0,
                    connect: str | None = None, namespace: str = "", as_json: bool = False) -> None:
    """Study every law of a finished run's front; the report beside the log unless ``report`` is given."""
    from analysis.report import analysis_record
    from analysis.service import REPORT_DIRECTORY, analyze_publication
    from coordinator import read_run_log
    from coordinator.replay import front_publication
    from workers.fast import warm_up

    from ..io.runlog import ANALYSIS_LOG_NAME

    run_log = Path(run_log)
    publication = front_publication(read_run_log(run_log))
    directory = Path(report) if report else run_log.parent / REPORT_DIRECTORY
    warm_up()
    with _evaluator(connect, namespace) as evaluator:
        result = analyze_publication(publication, directory, settings=_service_settings(quick, laws),
                                     evaluator=evaluator, trajectory=_trajectory, progress=say,
                                     log_path=run_log.parent / ANALYSIS_LOG_NAME)
    if as_json:
        print(json.dumps({"report": str(result.report.path), "log": str(result.log),
                          "laws": [analysis_record(s, run_id=result.run_id, source="cli", report=result.report.path)
                                   for s in result.studies]}, indent=1))
    else:
        print(f"{len(result.studies)} law(s) analysed in {result.seconds:.1f} s; report {result.report.path}, "
              f"log {result.log}")


def analyze_command(args: argparse.Namespace) -> int:
    from ..errors import ConfigError

    if args.run_log:
        if args.law or args.problem or args.continue_in:
            raise ConfigError("analyze RUN.mcap takes no --law, --problem or --continue (those analyse one law)")
        analyze_run_log(args.run_log, report=args.report, quick=args.quick, laws=args.laws, connect=args.connect,
                        namespace=args.namespace, as_json=args.json)
        return 0
    if not (args.law and args.problem):
        raise ConfigError("analyze needs RUN.mcap, or --law and --problem")
    from analysis import analyze, apply_overrides
    from analysis.study import StudySettings

    problem, law = law_and_problem(args)
    limit = StudySettings().symbolic_size_limit
    if problem.network.size > limit and not args.report:
        # Symbolic averaging takes minutes at N = 10 and does not finish at N = 100.
        raise ConfigError(f"{problem.network.size} oscillators: the averaged equations, equilibria and continuation "
                          f"are derived for networks of at most {limit}; use --report DIR, which gives a linear "
                          "law's closed-form amplitude equations and its predicted Kuramoto r")
    if args.continue_in:
        if args.range is None:
            raise ConfigError("--continue needs --range LOW:HIGH")
        from analysis.engine import continue_law

        problem = apply_overrides(problem, dict(args.overrides))
        result = continue_law(problem, law, args.continue_in, args.range, engine=ENGINES[args.engine]())
        print(json.dumps(result.to_json(), indent=1) if args.json else _format_continuation(result))
        return 0
    if args.report:
        from analysis.report import analysis_record, write_report
        from analysis.study import study_law
        from workers.fast import warm_up

        problem = apply_overrides(problem, dict(args.overrides))
        warm_up()
        settings = _service_settings(args.quick, args.laws, engine=ENGINES[args.engine]())
        with _evaluator(args.connect, args.namespace) as evaluator:
            study = study_law(problem, law, settings.study, evaluator=evaluator, trajectory=_trajectory,
                              progress=say)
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


def analysis_service_command(args: argparse.Namespace) -> int:
    from analysis.service import analyze_publication, report_directory
    from analysis.service import serve as serve_analysis
    from workers.fast import warm_up
    from workers.service import default_worker_id

    from ..io.bus import Bus

    warm_up()
    settings = _service_settings(args.quick, args.laws)

    def handle(publication) -> None:
        directory = report_directory(publication, Path(args.out))
        try:
            with _evaluator(args.connect if args.on_workers else None, args.namespace) as evaluator:
                analyze_publication(publication, directory, settings=settings, evaluator=evaluator,
                                    trajectory=_trajectory, progress=say)
        except Exception as error:  # the service outlives a front it cannot analyse
            logging.getLogger(__name__).exception("front of run %s not analysed", publication.run_id)
            say(f"front of run {publication.run_id} not analysed: {error}")

    with Bus.client(args.connect) as bus:
        serve_analysis(bus, handle, receiver=f"analysis-{default_worker_id()}",
                       namespace=args.namespace, once=args.once)
    return 0


def validate_command(args: argparse.Namespace) -> int:
    from analysis import validate

    problem, law = law_and_problem(args)
    report = validate(problem, law, args.point or [{}])
    print(report.format_text())
    return 0


def start_analysis_service(listen: str, laws: int, log: Path) -> subprocess.Popen:
    """The analysis service as a child process, connecting to the run's embedded router.

    Its output goes to ``log``, not to the terminal: the search's live display and final
    table own the terminal until the run ends; :func:`finish_analysis` then relays it.
    """
    from ..io.processes import start_crystalbox

    endpoint = listen.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")
    return start_crystalbox(["analysis-service", "--connect", endpoint, "--once", "--laws", str(laws)], log=log)


#: Seconds between two looks at the analysis service's log while it works.
_RELAY_PERIOD = 0.5


def _relay(log: Path, offset: int, *, final: bool = False) -> int:
    """Copy what ``log`` holds beyond ``offset`` to stderr, whole lines only (all of it when ``final``); the new offset."""
    try:
        with open(log, "rb") as source:
            source.seek(offset)
            data = source.read()
    except FileNotFoundError:
        return offset
    complete = data if final else data[: data.rfind(b"\n") + 1]
    if complete:
        text = complete.decode("utf-8", errors="replace")
        sys.stderr.write(text if text.endswith("\n") else text + "\n")  # a child cut short ends mid-line
        sys.stderr.flush()
    return offset + len(complete)


def finish_analysis(service: subprocess.Popen, result, laws: int, log: Path) -> None:
    """Wait for the service to analyse the published front, relaying its log; if nobody took it, analyse here."""
    from ..errors import CrystalboxError
    from ..io.processes import stop_processes

    # Receiver names end in <host>-<pid>-<random>: only our own child's receipt means it has the front.
    if any(f"-{service.pid}-" in receipt.receiver for receipt in result.receipts):
        say(f"the analysis service is analysing the front ({len(result.front)} laws; its log: {log})")
        offset = 0
        try:
            while True:
                try:
                    status = service.wait(timeout=_RELAY_PERIOD)
                except subprocess.TimeoutExpired:
                    status = None
                offset = _relay(log, offset, final=status is not None)
                if status is not None:
                    break
        except KeyboardInterrupt:
            stop_processes([service], 10.0)
            raise
        if status != 0:
            raise CrystalboxError(f"the analysis service ended with exit status {status} (its log: {log})")
        return
    stop_processes([service], 10.0)
    say(f"the analysis service did not take the front in time (its log: {log}): analysing the run log here")
    analyze_run_log(result.run_log, laws=laws)
