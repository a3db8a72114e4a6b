"""``crystalbox run`` (the GP search) and ``crystalbox replay`` (its log)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from ..io.endpoints import DEFAULT_ROUTER_ENDPOINT
from .common import add_measure_argument, add_namespace_argument, count_type, say, seconds_type

if TYPE_CHECKING:
    from coordinator import RunSettings, SearchConfig

    from ..io.rundir import RunDirectory


def add_commands(commands) -> None:
    rn = commands.add_parser(
        "run",
        help="run the GP search: embedded router, local workers, the final front",
        description="Run the NSGA-II genetic-programming search of a problem: host a Zenoh router, start one "
        "worker per core (or --workers N), evaluate generation after generation, print the final front and "
        "write it to the run directory (front.json, front.txt, run.mcap). One run at a time holds a run "
        "directory. To continue a killed run: crystalbox run --resume DIR/run.mcap --out DIR (its "
        "configuration and overrides come from the log).",
    )
    rn.add_argument("config", nargs="?",
                    help="problem configuration (TOML), e.g. examples/sync.toml; with --resume it may be left out "
                    "(the logged one is used)")
    rn.add_argument("--population", type=int, help="override gp.population")
    rn.add_argument("--generations", type=int, help="override gp.generations")
    rn.add_argument("--seed", type=int, help="override gp.seed")
    rn.add_argument("--workers", type=int, help="local worker processes (default one per core; 0 = in this process)")
    rn.add_argument("--out", metavar="DIR", help="run directory (default runs/<name>-<time>)")
    rn.add_argument("--listen", metavar="ENDPOINT", help=f"embedded router endpoint (default {DEFAULT_ROUTER_ENDPOINT})")
    rn.add_argument("--no-workers", action="store_true", help="start no local worker; wait for remote ones")
    add_measure_argument(rn)
    rn.add_argument("--resume", metavar="RUN.mcap",
                    help="continue a killed run from its last complete generation; the configuration and overrides "
                    "are the logged ones (any given must match); a log with no complete generation starts the "
                    "run again from its configuration and seed")
    rn.add_argument("--worker-wait", type=seconds_type, metavar="S",
                    help="fail the run (its log resumable) after S seconds with no worker connected "
                    "(default: wait, warning every few seconds); for runs over the bus, refused with --workers 0")
    rn.add_argument("--insecure", action="store_true",
                    help="allow a non-loopback --listen without TLS")
    rn.add_argument("--analyze", action="store_true",
                    help="start the analysis service: when the run ends it analyses the final front and writes "
                    "report.md with figures into DIR/analysis")
    rn.add_argument("--analysis-laws", type=count_type(0), default=0, metavar="N",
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


class ProgressDisplay:
    """``crystalbox run``'s progress on stderr: a live display on a terminal, plain lines otherwise.

    On a terminal one region is redrawn in place (rich's ``Live``): the generation, the
    evaluations done of the generation's total, the rate, the ETA of the generation and of
    the run, the workers alive, the best costs and the cache hits. Log records are printed
    above it (the root logger's stream handlers write through rich while it is live), so
    they never tear the display. When stderr is not a terminal (a pipe, CI, ``make demo``
    into a file), one plain line per generation, once it is told (with its best costs).

    Parameters
    ----------
    generations
        The bred generations the run asks for (the display counts generation 0 too).
    costs
        The names of the costs, in order, for the "best" column.
    stream
        Where to draw (default ``sys.stderr``).
    over_bus
        The run evaluates over the bus: no worker connected is shown as such ("no worker
        connected", in red on a terminal, and at once as a plain line), not as "0 workers".
    """

    def __init__(self, generations: int, costs: list[str], stream=None, *, over_bus: bool = False) -> None:
        self.generations = generations
        self.costs = costs
        self.stream = sys.stderr if stream is None else stream
        self.over_bus = over_bus
        self._workers: int | None = None  # the workers count last reported
        self.started = time.perf_counter()
        self._live = None
        self._swapped: list = []
        self._finished: dict[int, float] = {}  # generation -> perf_counter when its evaluations completed

    def __enter__(self) -> ProgressDisplay:
        if self.stream.isatty():
            from rich.console import Console
            from rich.live import Live

            self._live = Live(self._render(None), console=Console(file=self.stream), refresh_per_second=4,
                              transient=False, redirect_stdout=False, redirect_stderr=False)
            self._live.start()
            # Log records through rich, above the live region, instead of into it.
            for handler in logging.getLogger().handlers:
                if isinstance(handler, logging.StreamHandler) and getattr(handler, "stream", None) is self.stream:
                    self._swapped.append(handler)
                    handler.setStream(_ConsoleStream(self._live.console))
        return self

    def __exit__(self, *_exc: object) -> None:
        for handler in self._swapped:
            handler.setStream(self.stream)
        self._swapped = []
        if self._live is not None:
            self._live.stop()
            self._live = None

    def __call__(self, report) -> None:
        if report.done == report.total:
            self._finished.setdefault(report.generation, time.perf_counter())
        gone = self.over_bus and report.workers_alive == 0 and self._workers != 0
        self._workers = report.workers_alive
        if self._live is not None:
            self._live.update(self._render(report))
        elif report.told or gone:  # the last worker gone is news now, not at the end of the generation
            print(self.line(report), file=self.stream, flush=True)

    def _workers_text(self, report) -> str:
        if self.over_bus and report.workers_alive == 0:
            return "no worker connected"
        return f"{report.workers_alive} workers"

    def eta(self, report) -> tuple[float | None, float | None]:
        """Seconds left in this generation and in the run (None until a rate is known)."""
        left = (report.total - report.done) / report.per_second if report.per_second > 0 else None
        if report.done == report.total:
            left = 0.0
        done = sorted(self._finished.items())
        if left is None or not done:
            return left, None
        per_generation = (done[-1][1] - self.started) / len(done)
        remaining = max(self.generations - report.generation, 0)
        return left, left + remaining * per_generation

    def line(self, report) -> str:
        """The report as one plain line."""
        left, total_left = self.eta(report)
        return (f"generation {report.generation}/{self.generations}: {report.done}/{report.total} evaluated, "
                f"{report.per_second:.0f}/s, ETA {_duration(total_left if total_left is not None else left)}, "
                f"{self._workers_text(report)}, best {self._best(report)}, cache hits {report.cache_hits}")

    def _best(self, report) -> str:
        if report.best_costs is None:
            return "-"
        return ", ".join(f"{name} {value:.6g}" for name, value in zip(self.costs, report.best_costs))

    def _render(self, report):
        from rich.progress_bar import ProgressBar
        from rich.table import Table

        table = Table.grid(padding=(0, 1))
        if report is None:
            table.add_row("starting: the router, the workers, the first generation ...")
            return table
        left, total_left = self.eta(report)
        table.add_row(f"[bold]generation {report.generation}[/]/{self.generations}",
                      ProgressBar(total=max(report.total, 1), completed=report.done, width=30),
                      f"{report.done}/{report.total} evaluated", f"{report.per_second:.0f}/s",
                      f"ETA generation {_duration(left)}, run {_duration(total_left)}")
        workers = self._workers_text(report)
        table.add_row(f"[bold red]{workers}[/]" if report.workers_alive == 0 and self.over_bus else workers,
                      f"best {self._best(report)}",
                      f"cache hits {report.cache_hits}", "", f"elapsed {_duration(time.perf_counter() - self.started)}")
        return table


class _ConsoleStream:
    """A text stream that prints through a rich console (above its live region)."""

    def __init__(self, console) -> None:
        self.console = console

    def write(self, text: str) -> int:
        self.console.print(text.rstrip("\n"), markup=False, highlight=False, soft_wrap=True)
        return len(text)

    def flush(self) -> None:
        pass


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def run_command(args: argparse.Namespace) -> int:
    from coordinator import RunSettings, load_search_config
    from coordinator.run import logged_search_config

    from ..errors import ConfigError
    from ..io.rundir import RunDirectory

    # Everything that can be checked without the run directory is checked before it is
    # touched (the configuration loads, the options and overrides are valid): a typo
    # leaves no directory behind. The directory is held next, before the workers'
    # kernel and the analysis service are loaded (seconds on a loaded machine), so that
    # a second run on it fails without that wait.
    if args.config is not None:
        config = load_search_config(args.config)
        config_toml = Path(args.config).read_text(encoding="utf-8")
    elif args.resume is not None:  # the logged configuration, overrides included; given ones are checked
        config, config_toml = logged_search_config(args.resume)
    else:
        raise ConfigError("crystalbox run needs a configuration file, or --resume RUN.mcap to continue a logged run")
    out = args.out or Path("runs") / f"{config.problem.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    settings = RunSettings(out_dir=out, workers=args.workers, population=args.population,
                           generations=args.generations, seed=args.seed, measure=args.measure, listen=args.listen,
                           no_workers=args.no_workers, resume=args.resume, config_toml=config_toml,
                           worker_wait=args.worker_wait, insecure=args.insecure,
                           run_id=uuid.uuid4().hex if args.analyze else None)
    if args.analyze and settings.in_process:
        raise ConfigError("--analyze receives the front over the bus; it needs workers (not --workers 0)")
    with RunDirectory(settings.out_dir) as directory:
        try:
            return _run_held(args, config, settings, directory)
        except BaseException:
            # A run that failed before it started (a resume refused, a busy port, Ctrl-C while
            # the kernel loads) leaves no directory it created; one with anything in it stays.
            directory.discard_unused()
            raise


def _run_held(args: argparse.Namespace, config: SearchConfig, settings: RunSettings,
              directory: RunDirectory) -> int:
    """``crystalbox run`` in its held run directory, with its configuration and settings checked."""
    from coordinator import run as run_search
    from workers import LocalEvaluator
    from workers.fast import fast_trajectory, warm_up

    from ..io.processes import stop_processes
    from .analysis import finish_analysis, start_analysis_service

    out = settings.out_dir
    if args.no_workers:  # show remote workers joining and leaving while the run waits for them
        logging.getLogger("crystalbox.io.dispatch").setLevel(logging.INFO)
    # Compile the kernel once, here, before any child starts: on a cold numba cache every
    # worker (and the analysis service) would otherwise compile it at once, on shared cores,
    # and outlast the wait for workers; from a warm cache each loads it in a fraction of a second.
    compiled = warm_up(config.problem if settings.in_process else None)  # workers warm both versions
    if compiled > 2.0:
        say(f"evaluation kernel compiled in {compiled:.0f} s (cached for the workers and later runs)")
    service = None
    service_log = Path(out) / "logs" / "analysis-service.log"
    searched = settings.applied(config)
    display = ProgressDisplay(searched.gp.generations, [kind.value for kind in searched.problem.objectives.costs],
                              over_bus=not settings.in_process)
    try:
        if args.analyze:
            service = start_analysis_service(args.listen or DEFAULT_ROUTER_ENDPOINT, args.analysis_laws, service_log,
                                             out=Path(out), run_id=settings.run_id)
        with display:
            result = run_search(config, settings, evaluator=LocalEvaluator() if settings.in_process else None,
                                progress=display, trajectory=fast_trajectory, directory=directory)
    except BaseException:
        if service is not None:
            stop_processes([service], 10.0)
        raise
    print(result.front_table.read_text(), end="")
    print(
        f"{len(result.generations)} generation(s), {result.evaluations} evaluations, {result.cache_hits} cache hits, "
        f"{result.seconds:.1f} s{' (stopped early: target reached)' if result.stopped_early else ''}; "
        f"front written to {result.front_json}, log to {result.run_log}",
        flush=True,
    )
    if service is not None:  # the analysis is written into the run directory: still held
        finish_analysis(service, result, args.analysis_laws, service_log)
    return 0


def replay_command(args: argparse.Namespace) -> int:
    from coordinator import RunLogError, format_replay, read_run_log, replay_json
    from coordinator.replay import publish_replay

    from ..terminal import printable

    log = read_run_log(args.run_log)
    if args.publish:
        receipts = publish_replay(log, args.connect, namespace=args.namespace)
        # The run id is read from the file and the receivers name themselves over the bus: labels, shown safely.
        taken = ", ".join(printable(r.receiver, max_chars=200) for r in receipts) or "no receiver answered"
        print(f"final front of run {printable(log.run_id)} published on {args.connect}: {taken}")
        return 0
    if args.json:
        print(json.dumps(replay_json(log), indent=1))
        return 0
    try:
        print(format_replay(log, generation=args.generation), end="")  # its texts from the file shown safely
    except ValueError as error:
        raise RunLogError(str(error)) from None
    return 0
