"""``crystalbox analyze``, ``crystalbox validate`` and ``crystalbox analysis-service``."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import logging
import math
import os
import re
import secrets
import subprocess
import sys
import time
import traceback
import weakref
from pathlib import Path

from .common import (
    add_const_argument,
    add_law_arguments,
    add_namespace_argument,
    constant_assignment,
    count_type,
    law_and_problem,
    say,
    seconds_type,
)

#: Seconds the analysis waits for the workers to return one problem's simulations.
ANALYSIS_DISPATCH_TIMEOUT = 300.0

#: The variable through which ``crystalbox run --analyze`` gives its analysis service the
#: nonce it puts in its receipts' receiver id. The environment, not the command line:
#: a process's environment is readable by its user only, its command line by everyone
#: on the host (``ps``), and a nonce read there could be put in a forged receipt.
RECEIPT_NONCE_ENV = "CRYSTALBOX_ANALYSIS_RECEIPT_NONCE"

#: The front deadline of the analysis service of ``crystalbox run --analyze``, in seconds.
RUN_FRONT_DEADLINE = 7200.0

#: Seconds the run waits for its analysis service beyond the front deadline: the service's
#: start-up (sympy, numba, matplotlib on loaded cores) and writing the report.
_WAIT_GRACE = 600.0

#: The receipt nonce of each analysis service this process started (start_analysis_service).
_RECEIPT_NONCES: weakref.WeakKeyDictionary[subprocess.Popen, str] = weakref.WeakKeyDictionary()

#: What the analysis service's child processes use, imported once by the forkserver they
#: are forked from (analysis.isolation), so that each law's process starts at once.
_CHILD_PRELOAD = ("crystalbox.cli.analysis", "analysis.service", "workers", "workers.fast", "matplotlib.figure")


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


def _add_tree_limit_arguments(parser) -> None:
    # The defaults are analysis.service.SERVICE_TREE_LIMITS, read when the command runs
    # (parsing imports no service).
    parser.add_argument("--max-nodes", type=count_type(1), metavar="N",
                        help="analyse only laws of at most N nodes; larger ones are reported, not analysed, whatever "
                        "limits the publisher declares (default 256)")
    parser.add_argument("--max-height", type=count_type(0), metavar="H",
                        help="the same for the tree's height (default 24)")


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
    an.add_argument("--laws", type=count_type(0), default=0, metavar="N",
                    help="analyse only the first N laws of the front (default 0: all)")
    an.add_argument("--quick", action="store_true",
                    help="skip the families, the (c, k) plane, the Floquet shooting, the full system's periodic "
                         "orbits and harmonic balance, and the Arnold tongue")
    an.add_argument("--connect", metavar="ENDPOINT",
                    help="run the direct simulations on the workers of the router at ENDPOINT")
    add_namespace_argument(an)
    an.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    _add_tree_limit_arguments(an)
    an.set_defaults(handler=analyze_command)

    sv = commands.add_parser(
        "analysis-service", help="analyse the final fronts published on the bus",
        description="Serve crystalbox/front: every front a run (or `replay --publish`) publishes is analysed "
        "as `crystalbox analyze RUN.mcap` would. The service writes only under --out: each front into "
        "DIR/<run id>/ (analysis/report.md with figures, and analysis.mcap; if DIR/<run id> exists already, "
        "into DIR/<run id>-2, then -3, ...), with --once into DIR itself (DIR/analysis/, DIR/analysis.mcap). A "
        "publication's run log path is a label only. Each law is analysed in a child process under "
        "--law-deadline and --max-memory, a whole front under --front-deadline; laws beyond --max-nodes, "
        "--max-height or --max-front-nodes are reported, not analysed. A front whose problem is beyond the "
        "service's limits (what a worker would simulate with its default limits, or an analysis needing more "
        "than --max-memory), or that comes when --max-fronts are kept, is refused: its publisher gets no "
        "receipt, and the service logs why.",
    )
    sv.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint, e.g. tcp/127.0.0.1:7447")
    sv.add_argument("--out", metavar="DIR", default="analysis",
                    help="the service's output directory, the only place it writes (default: ./analysis)")
    sv.add_argument("--once", action="store_true",
                    help="take one front (other fronts get no receipt), write its analysis into DIR itself, exit")
    sv.add_argument("--run-id", metavar="ID",
                    help="take only the front of run ID (what `crystalbox run --analyze` asks of its service)")
    sv.add_argument("--quick", action="store_true",
                    help="a shorter analysis of each law: skip the families of continuations, the (c, k) plane, the "
                    "Floquet shooting and the Arnold tongue (as `analyze --quick`)")
    sv.add_argument("--laws", type=count_type(0), default=0, metavar="N",
                    help="analyse only the first N laws of a front; the report says how many it has "
                    "(default 0: the service's cap, 32)")
    sv.add_argument("--law-deadline", type=seconds_type, default=600.0, metavar="S",
                    help="seconds the analysis of one law (and the Arnold tongue) may take before its process is "
                    "stopped and the law reported as failed (default 600)")
    sv.add_argument("--simplification-deadline", type=seconds_type, default=60.0, metavar="S",
                    help="seconds the symbolic simplification of one law may take (default 60)")
    sv.add_argument("--front-deadline", type=seconds_type, default=7200.0, metavar="S",
                    help="seconds the analysis of a whole front may take; the laws not reached by then are reported "
                    "as not analysed (default 7200)")
    sv.add_argument("--max-memory", type=count_type(64), default=None, metavar="MB",
                    help="MiB a law's analysis process may allocate; a stage going beyond fails, and a front whose "
                    "analysis is estimated beyond it is refused (default 2048)")
    sv.add_argument("--max-front-nodes", type=count_type(1), default=None, metavar="N",
                    help="nodes of all the analysed laws of a front together; laws beyond are reported, not "
                    "analysed (default 2048)")
    sv.add_argument("--max-fronts", type=count_type(1), default=None, metavar="N",
                    help="front directories kept under --out; further fronts are refused until old ones are "
                    "removed (default 100)")
    _add_tree_limit_arguments(sv)
    sv.add_argument("--on-workers", action="store_true",
                    help="run the direct simulations on the workers of this router (a standing deployment); "
                    "default: the compiled kernel in each law's analysis process")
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


def _service_settings(quick: bool, laws: int, *, engine=None, tree_limits=None, isolation=None,
                      max_front_nodes: int | None = None):
    """The analysis' settings.

    ``isolation`` None: the operator's own data, studied in this process without
    deadlines, ``laws`` 0 meaning all and no bound on a front's nodes. Else the service's:
    ``laws`` 0 means its cap (:data:`~analysis.service.DEFAULT_MAX_LAWS`).
    """
    from analysis.service import DEFAULT_MAX_FRONT_NODES, DEFAULT_MAX_LAWS, SERVICE_TREE_LIMITS, ServiceSettings
    from analysis.study import StudySettings

    limits = tree_limits or SERVICE_TREE_LIMITS
    if isolation is None:
        bounds = {"max_laws": laws, "max_front_nodes": 0}
    else:
        bounds = {"max_laws": laws or DEFAULT_MAX_LAWS,
                  "max_front_nodes": DEFAULT_MAX_FRONT_NODES if max_front_nodes is None else max_front_nodes}
    if not quick:
        return ServiceSettings(study=StudySettings(engine=engine), tree_limits=limits, isolation=isolation, **bounds)
    study = StudySettings(family_couplings=(), family_fractions=(), grid=0, two_parameter=False, floquet=None,
                          orbits=None, harmonics=0, engine=engine)
    return ServiceSettings(study=study, tongue_detunings=0, tongue_couplings=0, tree_limits=limits,
                           isolation=isolation, **bounds)


def _tree_limits(args: argparse.Namespace):
    from analysis.service import SERVICE_TREE_LIMITS

    return dataclasses.replace(SERVICE_TREE_LIMITS, **{name: getattr(args, name) for name in ("max_nodes", "max_height")
                                                       if getattr(args, name) is not None})


def analyze_run_log(run_log: str | Path, *, report: str | Path | None = None, quick: bool = False, laws: int = 0,
                    connect: str | None = None, namespace: str = "", as_json: bool = False,
                    tree_limits=None) -> None:
    """Study every law of a finished run's front; the report beside the log unless ``report`` is given.

    The operator's own log: the laws are studied in this process (no deadlines; the
    equilibria's integrations have their own bound), within ``tree_limits``.
    """
    from analysis.service import REPORT_DIRECTORY, analyze_publication
    from coordinator import read_run_log
    from coordinator.replay import front_publication
    from workers.fast import warm_up

    from ..io.runlog import ANALYSIS_LOG_NAME

    run_log = Path(run_log)
    publication = front_publication(read_run_log(run_log))
    # A --report given as a symlink is where the user means: resolved here, not replaced.
    directory = Path(report).resolve() if report else run_log.parent / REPORT_DIRECTORY
    warm_up()
    result = analyze_publication(publication, directory, log_path=run_log.parent / ANALYSIS_LOG_NAME,
                                 settings=_service_settings(quick, laws, tree_limits=tree_limits),
                                 evaluator=functools.partial(_evaluator, connect, namespace), trajectory=_trajectory,
                                 progress=say)
    if as_json:
        print(json.dumps({"report": str(result.report.path), "log": str(result.log), "laws": list(result.records)},
                         indent=1))
    else:
        print(f"{len(result.records)} law(s) analysed in {result.seconds:.1f} s; report {result.report.path}, "
              f"log {result.log}")


def analyze_command(args: argparse.Namespace) -> int:
    from ..errors import ConfigError

    if args.run_log:
        if args.law or args.problem or args.continue_in:
            raise ConfigError("analyze RUN.mcap takes no --law, --problem or --continue (those analyse one law)")
        analyze_run_log(args.run_log, report=args.report, quick=args.quick, laws=args.laws, connect=args.connect,
                        namespace=args.namespace, as_json=args.json, tree_limits=_tree_limits(args))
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
        from analysis.parameter_study import study_parameter
        from workers.fast import warm_up

        problem = apply_overrides(problem, dict(args.overrides))
        warnings = analyze(problem, law).warnings
        warm_up(problem)
        with _evaluator(args.connect, args.namespace) as evaluator:
            study = study_parameter(problem, law, args.continue_in, args.range, engine=ENGINES[args.engine](),
                                    evaluator=evaluator, warnings=warnings)
        print(json.dumps(study.to_json(), indent=1, allow_nan=False) if args.json else _format_parameter_study(study))
        return 0
    if args.report:
        from analysis.report import analysis_record, write_report
        from analysis.study import study_law
        from workers.fast import warm_up

        from ..records import json_data

        problem = apply_overrides(problem, dict(args.overrides))
        warm_up(problem)
        settings = _service_settings(args.quick, args.laws, engine=ENGINES[args.engine]())
        with _evaluator(args.connect, args.namespace) as evaluator:
            study = study_law(problem, law, settings.study, evaluator=evaluator, trajectory=_trajectory,
                              progress=say)
        report = write_report(args.report, problem, [study], title=f"Analysis of {args.law} on {problem.name}")
        print(json.dumps(json_data(analysis_record(study, run_id="", source="cli", report=report.path)), indent=1,
                         allow_nan=False)
              if args.json else f"report written to {report.path}")
        return 0
    result = analyze(problem, law, dict(args.overrides))
    print(json.dumps(result.to_json(), indent=1, allow_nan=False) if args.json else result.format_text())
    return 0


def _format_parameter_study(study) -> str:
    """The text form of ``analyze --continue``: branches, special points, regimes, thresholds, notes."""
    name = study.parameter
    lines = []
    result = study.continuation
    if result is not None:
        lines.append(f"continuation in {name} over [{result.bounds[0]:g}, {result.bounds[1]:g}] "
                     f"({result.engine}): {len(result.branches)} branch(es)")
        for i, branch in enumerate(result.branches):
            lines.append(f"  branch {i}: {len(branch)} points, {name} from {branch.values[0]:.6g} to "
                         f"{branch.values[-1]:.6g}, ends: {', '.join(str(e) for e in branch.ends)}")
        lines.append("special points:")
        for point in result.special_points:
            lines.append(f"  {point.kind:<8} {name} = {point.value:.10g}"
                         f"{'' if point.located else ' (bracketed)'}: {point.meaning}")
    for cycle in study.cycles:
        lines.append(f"cycle from the Hopf point at {name} = {cycle.hopf_value:.10g}: {len(cycle)} cycles; "
                     f"{cycle.message}")
        for point in cycle.special_points:
            lines.append(f"  {point.kind:<9} {name} = {point.value:.10g}"
                         f"{'' if point.located else ' (bracketed)'}: {point.meaning}")
    if study.harmonic is not None:
        for balance in study.harmonic.convergence:
            lines.append(f"harmonic balance H = {balance.harmonics}: {balance.status.code}, "
                         f"Omega = {balance.frequency:.8g}")
        if study.harmonic.branch is not None:
            lines.append(f"harmonic balance continued in {name}: {study.harmonic.branch.message}")
    if study.regimes is not None:
        lines.append("regimes (from all attractors of the averaged system)" if result is not None
                     else "regimes (from the full system's periodic orbit: averaging does not see the parameter):")
        for region in study.regimes.regions:
            lines.append(f"  {name} in [{region.low:.6g}, {region.high:.6g}]: {region.regime}"
                         + (f" (attractors: {', '.join(map(str, region.attractors))})"
                            if len(region.attractors) > 1 else ""))
    if study.thresholds:
        lines.append("thresholds (predicted -> full system):")
        for entry in study.thresholds:
            full = f"{entry.full_system:.6g}" if math.isfinite(entry.full_system) else "not located"
            lines.append(f"  {entry.edge.kind:<12} {name} = {entry.predicted:.8g} -> {full} "
                         f"({entry.edge.below} below, {entry.edge.above} above): {entry.method}")
    lines += [f"warning: {w}" for w in study.warnings] + [f"note: {n}" for n in study.notes]
    return "\n".join(lines)


def analysis_service_command(args: argparse.Namespace) -> int:
    from ..io.processes import exit_with_parent

    exit_with_parent()  # the service of `crystalbox run --analyze` ends with its run, even a SIGKILLed one
    from analysis.isolation import DEFAULT_MAX_MEMORY_MB, Isolation, start_forkserver
    from analysis.service import DEFAULT_MAX_FRONTS, REPORT_DIRECTORY, analyze_publication, front_directory
    from analysis.service import serve as serve_analysis
    from workers.fast import warm_up
    from workers.service import default_worker_id

    from ..errors import ConfigError
    from ..io.bus import Bus
    from ..io.keys import is_run_id
    from ..io.runlog import ANALYSIS_LOG_NAME
    from ..terminal import printable

    if args.run_id is not None and not is_run_id(args.run_id):
        raise ConfigError(f"--run-id {args.run_id!r:.80}: a run id is 1 to 128 of A-Z a-z 0-9 _ . -")
    # From the run that started this service (start_analysis_service), and for it alone:
    # not left in the environment of this process' children.
    nonce = os.environ.pop(RECEIPT_NONCE_ENV, "")
    if nonce and not re.fullmatch(r"[0-9a-f]{32}", nonce):
        raise ConfigError(f"{RECEIPT_NONCE_ENV}: expected 32 hex digits")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    isolation = Isolation(law_deadline=args.law_deadline, simplification_deadline=args.simplification_deadline,
                          front_deadline=args.front_deadline,
                          max_memory_mb=args.max_memory or DEFAULT_MAX_MEMORY_MB, preload=_CHILD_PRELOAD)
    start_forkserver(isolation.preload)  # the laws' processes fork from it: it imports their modules once, now
    warm_up()  # compiles the kernel into the cache once, before any law's process needs it
    settings = _service_settings(args.quick, args.laws, tree_limits=_tree_limits(args), isolation=isolation,
                                 max_front_nodes=args.max_front_nodes)
    evaluator = functools.partial(_evaluator, args.connect if args.on_workers else None, args.namespace)
    log = logging.getLogger(__name__)

    def handle(publication) -> None:
        run_id = printable(publication.run_id, max_chars=128)
        try:
            # Only under --out, never where the publication says its run log is.
            front = out if args.once else front_directory(out, publication.run_id)
            analyze_publication(publication, front / REPORT_DIRECTORY, log_path=front / ANALYSIS_LOG_NAME,
                                settings=settings, evaluator=evaluator, trajectory=_trajectory, progress=say)
        except Exception as error:  # the service outlives a front it cannot analyse
            log.error("front of run %s not analysed: %s", run_id,
                      printable("".join(traceback.format_exception(error)), keep_newlines=True, max_chars=20_000))
            say(f"front of run {run_id} not analysed: {printable(error)}")

    receiver = f"analysis-{default_worker_id()}"
    if nonce:  # a receiver id is one key segment of at most 128 characters
        receiver = f"{receiver[:128 - len(nonce) - 1]}-{nonce}"
    with Bus.client(args.connect) as bus:
        serve_analysis(bus, handle, receiver=receiver, namespace=args.namespace, settings=settings, once=args.once,
                       run_id=args.run_id, out=None if args.once else out,
                       max_fronts=args.max_fronts or DEFAULT_MAX_FRONTS)
    return 0


def validate_command(args: argparse.Namespace) -> int:
    from analysis import validate

    problem, law = law_and_problem(args)
    report = validate(problem, law, args.point or [{}])
    print(report.format_text())
    return 0


def analysis_service_invocation(listen: str, laws: int, *, out: Path, run_id: str | None, nonce: str
                                ) -> tuple[list[str], dict[str, str]]:
    """The ``crystalbox`` arguments and environment of a run's analysis service (:func:`start_analysis_service`)."""
    endpoint = listen.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")
    arguments = ["analysis-service", "--connect", endpoint, "--once", "--laws", str(laws), "--out", str(out),
                 "--front-deadline", f"{RUN_FRONT_DEADLINE:g}"]
    if run_id is not None:
        arguments += ["--run-id", run_id]
    return arguments, {RECEIPT_NONCE_ENV: nonce}


def start_analysis_service(listen: str, laws: int, log: Path, *, out: Path, run_id: str | None = None
                           ) -> subprocess.Popen:
    """The analysis service as a child process, connecting to the run's embedded router.

    It takes one front (``--once``), only run ``run_id``'s when given, and writes its
    analysis into ``out`` (the run directory: ``out/analysis/report.md``,
    ``out/analysis.mcap``, where ``crystalbox analyze RUN.mcap`` writes too). Its output
    goes to ``log``, not to the terminal: the search's live display and final table own
    the terminal until the run ends; :func:`finish_analysis` then relays it.

    A random nonce, given to the child in its environment (:data:`RECEIPT_NONCE_ENV`) and
    nowhere else, ends its receipts' receiver id: :func:`finish_analysis` takes only a
    receipt carrying it for a sign that this child has the front.
    """
    from ..io.processes import start_crystalbox

    nonce = secrets.token_hex(16)
    arguments, environment = analysis_service_invocation(listen, laws, out=out, run_id=run_id, nonce=nonce)
    service = start_crystalbox(arguments, log=log, environment=environment)
    _RECEIPT_NONCES[service] = nonce
    return service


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
        from ..terminal import printable

        # The service filters what it prints; this filters whatever else reached its log.
        text = printable(complete.decode("utf-8", errors="replace"), keep_newlines=True,
                         max_chars=10 * len(complete) + 16)
        sys.stderr.write(text if text.endswith("\n") else text + "\n")  # a child cut short ends mid-line
        sys.stderr.flush()
    return offset + len(complete)


def finish_analysis(service: subprocess.Popen, result, laws: int, log: Path, *, nonce: str | None = None,
                    deadline: float = RUN_FRONT_DEADLINE + _WAIT_GRACE) -> None:
    """Wait for the service to analyse the published front, relaying its log; if it did not take it, analyse here.

    The service has the front only if a receipt's receiver id ends with the nonce given to
    it (``nonce``; None: the one :func:`start_analysis_service` gave ``service``): a
    receiver names itself, and any peer on the bus can answer a publication. A receipt
    goes back to its publisher alone, so no other peer learns the nonce before the run
    has its receipts. The wait ends after ``deadline`` seconds: the service is stopped and
    the run's log analysed here, as when no receipt came.
    """
    from ..errors import CrystalboxError
    from ..io.processes import stop_processes

    nonce = nonce if nonce is not None else _RECEIPT_NONCES.get(service)
    if nonce and any(receipt.receiver.endswith(f"-{nonce}") for receipt in result.receipts):
        say(f"the analysis service is analysing the front ({len(result.front)} laws; its log: {log})")
        ends = time.monotonic() + deadline
        offset = 0
        status = None
        try:
            while time.monotonic() < ends:
                try:
                    status = service.wait(timeout=max(0.0, min(_RELAY_PERIOD, ends - time.monotonic())))
                except subprocess.TimeoutExpired:
                    status = None
                offset = _relay(log, offset, final=status is not None)
                if status is not None:
                    break
        except KeyboardInterrupt:
            stop_processes([service], 10.0)
            raise
        if status is None:
            stop_processes([service], 10.0)
            _relay(log, offset, final=True)
            say(f"the analysis service did not finish in {deadline:g} s (its log: {log}): analysing the run log here")
            analyze_run_log(result.run_log, laws=laws)
            return
        if status != 0:
            raise CrystalboxError(f"the analysis service ended with exit status {status} (its log: {log})")
        return
    stop_processes([service], 10.0)
    say(f"the analysis service did not take the front in time (its log: {log}): analysing the run log here")
    analyze_run_log(result.run_log, laws=laws)
