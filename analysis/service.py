"""The analysis service: from a published final front to a report and an ``analysis.mcap``.

Two ways in, one function doing the work (:func:`analyze_publication`):

* online — :func:`serve` answers the fronts that ``crystalbox run`` (or
  ``crystalbox replay --publish``) pushes on ``crystalbox/front`` and analyses each;
* offline — ``crystalbox analyze RUN.mcap`` rebuilds the run's publication from its log
  and calls :func:`analyze_publication` directly.

The service trusts no publisher:

* it writes only under its own output directory: each front taken gets a directory of
  its own, named after the run id when that is a plain name (else a hash of it) and never
  an existing one (:func:`front_directory`); a publication's ``run_log`` is a label,
  shown in the report and recorded, never used as a path;
* every law is checked against the service's own tree limits
  (:attr:`ServiceSettings.tree_limits`) before anything else, and a law beyond them is
  reported, not analysed; so are the laws beyond the first :attr:`ServiceSettings.max_laws`
  and beyond :attr:`ServiceSettings.max_front_nodes` nodes in all, and a law whose
  constant is named like a parameter of the analysis (``c``, ``c1``, ``delta_omega``);
* a problem beyond what a worker would simulate (:class:`~crystalbox.io.limits.WorkerLimits`)
  or whose analysis would need more memory than a law's process may allocate
  (:func:`analysis_bytes`) is refused;
* each law is studied in a child process under a deadline and a memory limit
  (:mod:`analysis.isolation`), and so is the Arnold tongue: sympy cannot be stopped
  otherwise; the whole front has a deadline too (``--front-deadline``): the laws it does
  not reach are reported as not analysed;
* it answers (a :class:`~crystalbox.io.protocol.FrontReceipt`) only the fronts it takes
  (:class:`FrontIntake`): ``--once`` takes one and refuses the others, ``--run-id`` only
  the front of that run; fronts wait in publication order, at most one per run id and
  :data:`MAX_QUEUED_FRONTS` in all, and no more than ``--max-fronts`` are kept under
  ``--out``;
* text from the publication reaches a terminal or the report only through
  :func:`crystalbox.terminal.printable`.

The service talks to the rest of the system only through the bus and the log; the
simulations it needs (critical-value checks, the Arnold tongue, the Kuramoto traces) go
through callables the command injects: a factory of the evaluator (the worker pool through
the dispatcher, else the compiled kernel) opened where the law is studied, and the
trajectory function.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import queue
import re
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from crystalbox import ControlLaw, CrystalboxError, Problem, ProtocolError, to_infix
from crystalbox.evaluator import Evaluator
from crystalbox.expression import TreeLimits
from crystalbox.io.bus import Bus, Declaration
from crystalbox.io.keys import check_worker_id, front_key
from crystalbox.io.limits import LimitExceeded, WorkerLimits, evaluation_bytes
from crystalbox.io.protocol import FrontPublication, FrontReceipt
from crystalbox.io.runlog import RunLogError
from crystalbox.problem import ConstantFit
from crystalbox.records import RecordError, json_data
from crystalbox.terminal import printable

from .averaging import reserved_constant_names
from .isolation import Channel, Isolation, Outcome, run_here, run_isolated
from .log import CHANNELS, TOPIC, AnalysisLogWriter
from .report import (
    FrontReport,
    ReportSection,
    analysis_record,
    assemble_report,
    law_section,
    refused_record,
    refused_section,
    tongue_section,
)
from .study import Progress, Stage, StudySettings, TrajectoryFunction, stopped_study, study_law
from .tongue import arnold_tongue

logger = logging.getLogger(__name__)

#: Name of the report directory in a front's directory (beside ``analysis.mcap``).
REPORT_DIRECTORY = "analysis"

#: The service's own tree limits: the paper's GP keeps trees at height 20 (DEAP's static
#: limit) and its fronts' laws at a few dozen nodes; sympy needs minutes at 500 nodes.
SERVICE_TREE_LIMITS = TreeLimits(max_nodes=256, max_height=24)

#: Fronts the service holds for analysis at once; more are refused (no receipt).
MAX_QUEUED_FRONTS = 8

#: Laws of a front the service analyses by default (in front order); the others are
#: reported as not analysed. A run's front has a few dozen laws at most (the paper's: 7).
DEFAULT_MAX_LAWS = 32

#: Nodes of all the analysed laws of a front together, by default: 32 laws of 64 nodes
#: (the paper's laws have under 20). A law that would go beyond is reported, not analysed.
DEFAULT_MAX_FRONT_NODES = 2048

#: Front directories the service keeps under its --out by default; beyond, fronts are refused.
DEFAULT_MAX_FRONTS = 100

#: Bytes a law's analysis process holds before any simulation: Python, sympy, numba's
#: kernel, matplotlib (measured: ~300 MiB of data), with a margin.
_ANALYSIS_BASE_BYTES = 512 * 2**20
#: Bytes per sample and oscillator of the analysis' largest simulations (the Kuramoto
#: traces: the whole state, its Hilbert transform and the phases, and their copies):
#: measured 72 for N = 512, 200 000 samples (7.4 GB); with a margin.
_ANALYSIS_BYTES_PER_SAMPLE = 96

#: Opens the evaluator of a law's simulations where the law is studied (in the child).
EvaluatorFactory = Callable[[], AbstractContextManager[Evaluator]]


@dataclass(frozen=True, slots=True, kw_only=True)
class ServiceSettings:
    """What the service computes for each front, and the limits it holds the publisher to.

    Parameters
    ----------
    study
        Per-law settings (:class:`~analysis.study.StudySettings`).
    tongue_detunings, tongue_couplings
        Points of the uncontrolled Arnold tongue grid (two-oscillator problems); 0 skips it.
    max_laws
        Analyse at most this many laws of a front (in front order); 0 for all (the
        operator's own log). The others are reported as not analysed.
    max_front_nodes
        The nodes of all the analysed laws of a front together; a law that would go
        beyond is reported, not analysed; 0 for no bound.
    tree_limits
        The service's own bounds on a received law's tree (nodes, height); a law beyond
        them is reported and not analysed, whatever limits its publisher's problem declares.
    isolation
        Deadlines and the child processes of each law's analysis
        (:class:`~analysis.isolation.Isolation`); None studies the laws in this process
        without deadlines (``crystalbox analyze`` of an operator's own log).
    """

    study: StudySettings = StudySettings()
    tongue_detunings: int = 17
    tongue_couplings: int = 9
    max_laws: int = DEFAULT_MAX_LAWS
    max_front_nodes: int = DEFAULT_MAX_FRONT_NODES
    tree_limits: TreeLimits = SERVICE_TREE_LIMITS
    isolation: Isolation | None = Isolation()

    def __post_init__(self) -> None:
        if min(self.tongue_detunings, self.tongue_couplings, self.max_laws, self.max_front_nodes) < 0:
            raise ValueError("tongue grid sizes, max_laws and max_front_nodes must be >= 0")
        if self.tree_limits.max_nodes < 1 or self.tree_limits.max_height < 0:
            raise ValueError("tree_limits: max_nodes must be >= 1 and max_height >= 0")


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontAnalysis:
    """What one front's analysis produced: the ``/analysis`` records (one per law), the report, the log."""

    run_id: str
    records: tuple[Mapping[str, Any], ...]
    report: FrontReport
    log: Path
    seconds: float


class FrontRefused(CrystalboxError):
    """A front the service does not take (no receipt is sent); the message says why."""


# ---------------------------------------------------------------------- admission


@dataclass(frozen=True, slots=True, kw_only=True)
class AdmittedLaw:
    """A law of a front as the service's limits judge it: the law, or why it is refused."""

    index: int
    law: ControlLaw | None
    tree: Mapping[str, Any]
    refusal: str = ""


def admit_laws(publication: FrontPublication, settings: ServiceSettings) -> tuple[AdmittedLaw, ...]:
    """The front's first ``max_laws`` laws, each checked against the service's limits.

    A law is refused (reported, not analysed) when it is beyond the tree limits (token
    count, height, the tree against the problem's primitives: a check linear in the
    tree, before anything else is done with it), has a
    constant named like a parameter of the analysis, or would take the front's analysed
    laws beyond ``max_front_nodes`` nodes in all.
    """
    limits = settings.tree_limits
    reserved = reserved_constant_names(publication.problem.network.size)
    members = publication.laws[: settings.max_laws] if settings.max_laws else publication.laws
    nodes = 0
    admitted = []
    for index, member in enumerate(members):
        try:
            law = member.control_law(publication.problem.primitives, limits)
        except (CrystalboxError, ValueError, RecursionError) as error:
            reason = (f"law {index} refused by this service's tree limits (at most {limits.max_nodes} nodes, "
                      f"height {limits.max_height}; --max-nodes, --max-height): {printable(error, max_chars=300)}")
            admitted.append(AdmittedLaw(index=index, law=None, tree=member.tree, refusal=reason))
            continue
        clash = sorted(name for name, _ in law.constants if name in reserved)
        if clash:
            reason = (f"law {index} not analysed: its constant(s) {', '.join(clash)} are named like parameters of "
                      "the analysis (c, c1, c2, delta_omega and the model's)")
        elif settings.max_front_nodes and nodes + law.length > settings.max_front_nodes:
            reason = (f"law {index} not analysed: its {law.length} nodes would take the front's analysed laws beyond "
                      f"{settings.max_front_nodes} nodes in all (--max-front-nodes)")
        else:
            nodes += law.length
            admitted.append(AdmittedLaw(index=index, law=law, tree=member.tree))
            continue
        admitted.append(AdmittedLaw(index=index, law=None, tree=member.tree, refusal=reason))
    return tuple(admitted)


def analysis_bytes(problem: Problem) -> int:
    """An estimate of the bytes a law's analysis process allocates at its peak for ``problem``.

    The process itself (:data:`_ANALYSIS_BASE_BYTES`), one evaluation's arrays
    (:func:`~crystalbox.io.limits.evaluation_bytes`: the critical-value checks, the
    tongue) and the Kuramoto traces' simulations (:data:`_ANALYSIS_BYTES_PER_SAMPLE` per
    sample and oscillator). A problem estimated beyond the service's memory limit is
    refused before any of it is allocated.
    """
    samples = problem.simulation.n_samples * problem.network.size
    return _ANALYSIS_BASE_BYTES + evaluation_bytes(problem) + samples * _ANALYSIS_BYTES_PER_SAMPLE


# --------------------------------------------------------------------- directories

_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_MAX_FRONT_DIRECTORIES = 1000


def front_name(run_id: str) -> str:
    """A directory name for a run's front: the run id if it is a plain name, else ``run-<hash>``.

    A plain name is 1–64 letters, digits, ``_`` and ``-``, not starting with ``-`` or
    ``_`` (a run's id is 32 hex digits): no ``/``, no ``..``, nothing hidden.
    """
    if _PLAIN_NAME.fullmatch(run_id):
        return run_id
    return "run-" + hashlib.sha256(run_id.encode("utf-8", "surrogatepass")).hexdigest()[:16]


def front_directory(out: str | Path, run_id: str) -> Path:
    """A new directory in ``out`` for one front: ``out/<front_name>``, or ``-2``, ``-3``, … if taken.

    Created here with ``mkdir``, which fails on any existing entry (a symlink too), so
    that a front never writes into something that was there before it.

    Raises
    ------
    CrystalboxError
        If ``out`` already holds 1000 directories of this name.
    """
    out = Path(out)
    name = front_name(run_id)
    for number in range(1, _MAX_FRONT_DIRECTORIES + 1):
        candidate = out / (name if number == 1 else f"{name}-{number}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise CrystalboxError(f"{out} holds {_MAX_FRONT_DIRECTORIES} analyses of run {printable(run_id, max_chars=80)}")


def _report_directory(directory: Path) -> Path:
    """``directory`` as a real directory: created if missing; a symlink there is replaced, never followed.

    Raises
    ------
    CrystalboxError
        If ``directory`` is a file.
    """
    if directory.is_symlink():
        logger.warning("replacing the symlink %s by a directory (a report is never written through a link)",
                       directory)
        directory.unlink()
    elif directory.exists() and not directory.is_dir():
        raise CrystalboxError(f"{directory} is a file, not a report directory")
    directory.mkdir(parents=True, exist_ok=True)
    return directory


def _move_into(staging: Path, directory: Path, names: Sequence[str]) -> None:
    """Move each finished file from ``staging`` into ``directory``: ``os.replace``, so never a half file there."""
    for name in names:
        os.replace(staging / name, directory / name)


def _write_log(path: Path, publication: FrontPublication, records: Sequence[Mapping[str, Any]]) -> None:
    """``analysis.mcap`` written under a temporary name and renamed into place once complete."""
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        with AnalysisLogWriter(temporary, run_id=publication.run_id, run_log=publication.run_log) as log:
            for record in records:
                log.write(TOPIC, record)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise


# ----------------------------------------------------------------------- the tasks


@dataclass(frozen=True, slots=True, kw_only=True)
class LawTask:
    """The study of one law, its figures, report section and record: what a child process runs.

    It returns ``{"section": ReportSection.to_json(), "record": /analysis record}``; figures
    go into ``directory`` (the report's staging directory).
    """

    problem: Problem
    law: ControlLaw
    index: int
    settings: StudySettings
    evaluator: EvaluatorFactory | None
    trajectory: TrajectoryFunction | None
    directory: str
    run_id: str
    source: str
    report: str

    def __call__(self, channel: Channel) -> dict:
        opened = self.evaluator() if self.evaluator is not None else contextlib.nullcontext(None)
        with opened as evaluator:
            study = study_law(self.problem, self.law, self.settings, index=self.index, evaluator=evaluator,
                              trajectory=self.trajectory, progress=channel.progress,
                              stage_started=channel.started, stage_finished=channel.finished)
        channel.started(Stage.REPORT, "figures and the law's report section")
        section = law_section(study, self.directory)
        record = analysis_record(study, run_id=self.run_id, source=self.source, report=Path(self.report))
        return {"section": section.to_json(), "record": json_data(record)}


@dataclass(frozen=True, slots=True, kw_only=True)
class TongueTask:
    """The Arnold tongue of the uncontrolled pair and its figure; returns ``{"section": ...}``."""

    problem: Problem
    evaluator: EvaluatorFactory
    detunings: int
    couplings: int
    directory: str

    def __call__(self, channel: Channel) -> dict:
        problem = self.problem
        detuning = abs(problem.network.omega[1] - problem.network.omega[0])
        reach = max(3.0 * detuning, 2.0 * problem.network.c2, 0.02)
        with self.evaluator() as evaluator:
            tongue = arnold_tongue(problem, evaluator, np.linspace(-reach, reach, self.detunings),
                                   np.linspace(0.0, max(2.0 * problem.network.c2, reach), self.couplings))
        return {"section": tongue_section(tongue, self.directory).to_json()}


def _run(task, settings: ServiceSettings, say: Progress, left: float) -> Outcome:
    """Run ``task`` as the settings isolate it; ``left``: seconds of the front's deadline still left."""
    isolation = settings.isolation
    if isolation is None:
        return run_here(task, progress=say)
    return run_isolated(task, deadline=min(isolation.law_deadline, left), stage_deadlines=isolation.stage_deadlines,
                        max_memory_mb=isolation.max_memory_mb, progress=say)


@dataclass(frozen=True, slots=True)
class _FrontClock:
    """What is left of a front's deadline (``--front-deadline``); none without isolation."""

    ends: float

    @classmethod
    def start(cls, isolation: Isolation | None) -> _FrontClock:
        return cls(math.inf if isolation is None else time.monotonic() + isolation.front_deadline)

    def left(self) -> float:
        return self.ends - time.monotonic()


def _checked_section(value: object, staging: Path) -> ReportSection:
    """A section a task returned, its figures present in ``staging`` as plain files."""
    section = ReportSection.from_json(value)
    for name in section.figures:
        path = staging / name
        if path.is_symlink() or not path.is_file():
            raise ValueError(f"figure {name} is not a file the analysis wrote")
    return section


def _checked_record(value: object, *, index: int, run_id: str) -> Mapping[str, Any]:
    record = CHANNELS[TOPIC].check(value)
    if record.get("front_index") != index or record.get("run_id") != run_id:
        raise ValueError("the record is not this law's")
    return record


# --------------------------------------------------------------------- the analysis


def analyze_publication(
    publication: FrontPublication,
    directory: str | Path,
    *,
    log_path: str | Path,
    settings: ServiceSettings = ServiceSettings(),
    evaluator: EvaluatorFactory | None = None,
    trajectory: TrajectoryFunction | None = None,
    progress: Progress | None = None,
) -> FrontAnalysis:
    """Study every law of a front, write the report and the ``/analysis`` records.

    Parameters
    ----------
    publication
        The front (its laws are checked against ``settings.tree_limits`` here).
    directory
        Report directory (``report.md`` and figures), chosen by the caller, never by
        the publication. The report is built in a staging directory inside it and each
        finished file moved into place; a symlink at ``directory`` is replaced.
    log_path
        Where to write the analysis log (under a temporary name, renamed when complete).
    settings
        What to compute, the tree limits and the isolation (deadlines).
    evaluator
        Opens the simulations' evaluator (a context manager factory: see
        :data:`EvaluatorFactory`); None skips what needs it.
    trajectory
        The trajectory callable (see :mod:`analysis.study`); None skips the Kuramoto traces.
        With isolation both must be picklable (module-level functions, partials of them).
    progress
        Receives a message per stage (peer text already through
        :func:`~crystalbox.terminal.printable`).

    Returns
    -------
    FrontAnalysis

    Raises
    ------
    OSError
        If the report or the log cannot be written.
    """
    started = time.perf_counter()
    clock = _FrontClock.start(settings.isolation)
    directory = _report_directory(Path(directory))
    log_path = Path(log_path)
    # The laws carry their fitted constants: simulate them as given, never refit.
    problem = replace(publication.problem, constant_fit=ConstantFit())
    admitted = admit_laws(publication, settings)
    say = progress or (lambda message: None)
    run_id = publication.run_id
    source = str(publication.source)
    report_path = directory / "report.md"
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=directory))
    try:
        sections: list[ReportSection] = []
        records: list[Mapping[str, Any]] = []
        for item in admitted:
            if item.law is not None and clock.left() <= 0:
                item = replace(item, law=None, refusal=(
                    f"law {item.index} not analysed: the front's deadline of {settings.isolation.front_deadline:g} s "
                    "(--front-deadline) was reached before it"))
            if item.law is None:
                say(f"[{item.index + 1}/{len(admitted)}] {item.refusal}")
                logger.warning("%s", item.refusal)
                sections.append(refused_section(item.index, item.refusal))
                records.append(refused_record(item.index, item.tree, item.refusal, run_id=run_id, source=source,
                                              report=report_path))
                continue
            say(f"[{item.index + 1}/{len(admitted)}] analysing {printable(to_infix(item.law))}")
            task = LawTask(problem=problem, law=item.law, index=item.index, settings=settings.study,
                           evaluator=evaluator, trajectory=trajectory, directory=str(staging), run_id=run_id,
                           source=source, report=str(report_path))
            outcome = _run(task, settings, say, clock.left())
            section, record = _law_outcome(outcome, problem, item, staging, run_id=run_id, source=source,
                                           report=report_path, say=say)
            sections.append(section)
            records.append(record)
        front = _tongue(problem, settings, evaluator, staging, say, clock)
        title = f"Analysis of the final front of run {printable(run_id, max_chars=128)}"
        label = ("" if publication.run_log is None else
                 f" Its publisher named its run log `{printable(publication.run_log, max_chars=300)}` "
                 "(a label: nothing is read or written there).")
        laws = len(publication.laws)
        considered = "all considered" if len(admitted) == laws else f"the first {len(admitted)} considered"
        about = ReportSection(lines=(f"Published by a {source} ({laws} law{'s' if laws != 1 else ''} on the front, "
                                     f"{considered}).{label}", ""))
        staged = assemble_report(staging, problem, sections, title=title, front=(about, *front))
        _move_into(staging, directory, [path.name for path in staged.figures] + [staged.path.name])
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    _write_log(log_path, publication, records)
    report = FrontReport(path=report_path, figures=tuple(directory / path.name for path in staged.figures))
    say(f"report written to {report.path}")
    return FrontAnalysis(run_id=run_id, records=tuple(records), report=report, log=log_path,
                         seconds=time.perf_counter() - started)


def _law_outcome(outcome: Outcome, problem: Problem, item: AdmittedLaw, staging: Path, *, run_id: str, source: str,
                 report: Path, say: Progress) -> tuple[ReportSection, Mapping[str, Any]]:
    """A law's section and record: the task's, checked, or those of the stages it reported before it stopped."""
    failure = outcome.failure
    if outcome.ok:
        try:
            return (_checked_section(outcome.value.get("section"), staging),
                    _checked_record(outcome.value.get("record"), index=item.index, run_id=run_id))
        except (ValueError, RunLogError, RecordError) as error:
            failure = f"the analysis process returned an invalid result: {printable(error, max_chars=300)}"
    failed = replace(outcome, failure=failure).failed_stage((Stage.START, "start of the analysis process"))
    say(f"law {item.index}: {failed.title}: failed: {printable(failed.message)}")
    logger.warning("law %d of run %s: %s: failed: %s", item.index, printable(run_id, max_chars=128), failed.title,
                   printable(failed.message))
    study = stopped_study(problem, item.law, index=item.index, stages=(*outcome.finished, failed),
                          seconds=outcome.seconds)
    return law_section(study, staging), json_data(analysis_record(study, run_id=run_id, source=source, report=report))


def _tongue(problem: Problem, settings: ServiceSettings, evaluator: EvaluatorFactory | None, staging: Path,
            say: Progress, clock: _FrontClock) -> tuple[ReportSection, ...]:
    """The Arnold tongue's section (two-oscillator problems, when asked for and simulations are available)."""
    if evaluator is None or problem.network.size != 2 or not (settings.tongue_detunings and settings.tongue_couplings):
        return ()
    if clock.left() <= 0:
        say("Arnold tongue skipped: the front's deadline (--front-deadline) was reached")
        logger.warning("Arnold tongue skipped: the front's deadline was reached")
        return ()
    say("Arnold tongue of the uncontrolled system")
    task = TongueTask(problem=problem, evaluator=evaluator, detunings=settings.tongue_detunings,
                      couplings=settings.tongue_couplings, directory=str(staging))
    try:
        outcome = _run(task, settings, say, clock.left())
        if outcome.ok:
            return (_checked_section(outcome.value.get("section"), staging),)
        reason = outcome.failure
    except (CrystalboxError, ValueError) as error:  # the laws' studies are written without it
        reason = str(error)
    say(f"Arnold tongue skipped: {printable(reason)}")
    logger.warning("Arnold tongue skipped: %s", printable(reason))
    return ()


# ---------------------------------------------------------------------------- intake


class FrontIntake:
    """Which published fronts this service takes; thread-safe (offers come on Zenoh's threads).

    A front is taken (queued, and answered with a receipt) unless: ``run_id`` is set and it
    is another run's; its problem is beyond ``problem_limits`` (the analysis simulates it:
    oscillators, samples, window, steps, memory, as a worker bounds them); its analysis
    would need more than the law processes' memory limit (:func:`analysis_bytes` against
    :attr:`~analysis.isolation.Isolation.max_memory_mb`); it has no law within the
    service's limits; ``once`` is set and a front was taken already; a front of the same
    run id is waiting already (one waiting front per run, so that a publisher repeating
    itself does not fill the queue); ``capacity`` fronts are waiting; or ``max_fronts``
    front directories are kept under ``out`` already. Fronts are analysed in the order
    taken. A front not taken is refused with :class:`FrontRefused`, and gets no receipt.
    """

    def __init__(self, settings: ServiceSettings, *, once: bool = False, run_id: str | None = None,
                 capacity: int = MAX_QUEUED_FRONTS, problem_limits: WorkerLimits = WorkerLimits(),
                 out: Path | None = None, max_fronts: int = DEFAULT_MAX_FRONTS) -> None:
        if max_fronts < 1:
            raise ValueError(f"max_fronts must be >= 1, got {max_fronts!r}")
        self._settings = settings
        self._problem_limits = problem_limits
        self._once = once
        self._run_id = run_id
        self._out = out
        self._max_fronts = max_fronts
        self._queue: queue.Queue[FrontPublication] = queue.Queue(maxsize=capacity)
        self._lock = threading.Lock()
        self._waiting: set[str] = set()
        self._taken = 0

    def offer(self, publication: FrontPublication) -> int:
        """Take ``publication`` (returns the number of laws to be analysed) or raise :class:`FrontRefused`."""
        if self._run_id is not None and publication.run_id != self._run_id:
            raise FrontRefused(f"this service takes only the front of run {self._run_id}")
        try:
            self._problem_limits.check(publication.problem)
        except LimitExceeded as error:
            raise FrontRefused(f"its problem is beyond what this service simulates: {error.field} = "
                               f"{error.value} > {error.limit}") from None
        isolation = self._settings.isolation
        if isolation is not None:
            needed = math.ceil(analysis_bytes(publication.problem) / 2**20)
            if needed > isolation.max_memory_mb:
                raise FrontRefused(f"its analysis needs about {needed} MiB, more than the {isolation.max_memory_mb} "
                                   "MiB a law's process may allocate here (--max-memory)")
        admitted = admit_laws(publication, self._settings)
        taken = sum(1 for item in admitted if item.law is not None)
        if not taken:
            reasons = "; ".join(item.refusal for item in admitted[:3]) or "the front has no law"
            raise FrontRefused(f"no law within this service's limits: {reasons}")
        with self._lock:
            if self._once and self._taken:
                raise FrontRefused("this service (--once) has taken its front already")
            if publication.run_id in self._waiting:
                raise FrontRefused("a front of this run is waiting for analysis already")
            kept = self._kept()
            if kept + self._queue.qsize() >= self._max_fronts:
                raise FrontRefused(f"{self._out} keeps {kept} analysed fronts and {self._queue.qsize()} are waiting: "
                                   f"at most {self._max_fronts} (--max-fronts; remove old ones to make room)")
            try:
                self._queue.put_nowait(publication)
            except queue.Full:
                raise FrontRefused(f"{self._queue.maxsize} fronts are waiting for analysis already") from None
            self._waiting.add(publication.run_id)
            self._taken += 1
        return taken

    def _kept(self) -> int:
        """Front directories under ``out`` (0 without one)."""
        if self._out is None:
            return 0
        try:
            with os.scandir(self._out) as entries:
                return sum(1 for entry in entries if entry.is_dir(follow_symlinks=False))
        except OSError:
            return 0

    def next(self, timeout: float) -> FrontPublication | None:
        """The next front taken, or None after ``timeout`` seconds."""
        try:
            publication = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        with self._lock:
            self._waiting.discard(publication.run_id)
        return publication


def serve_fronts(bus: Bus, on_front: Callable[[FrontPublication], int | None], *, receiver: str,
                 namespace: str = "") -> Declaration:
    """Answer the fronts published on ``crystalbox/front``: ``on_front(publication)``, then a receipt.

    ``on_front`` takes the publication (it runs on Zenoh's thread, so it must hand it over,
    e.g. to a queue, and return) and returns the number of its laws that will be analysed
    (None: all), or refuses it by raising :class:`FrontRefused`: then no receipt is sent,
    and the refusal is logged. The publisher (``crystalbox run``, ``replay --publish``)
    waits for the receipts with a deadline (:func:`coordinator.publication.publish_front`),
    so a receipt means the front was taken. A payload that is not a valid
    :class:`FrontPublication` is logged and not answered.

    Parameters
    ----------
    bus
        The bus session.
    on_front
        Receives each valid publication.
    receiver
        This service's id (one key segment), named in the receipts.
    namespace
        Key namespace of the run.

    Returns
    -------
    Declaration
        Close it to stop answering.

    Raises
    ------
    crystalbox.ProtocolError
        On a receiver id that is not one key segment.
    """
    check_worker_id(receiver)

    def respond(payload: bytes | None) -> bytes | None:
        if payload is None:
            return None
        try:
            publication = FrontPublication.from_bytes(payload)
        except ProtocolError as error:
            logger.warning("ignoring an invalid front publication: %s", printable(error, max_chars=400))
            return None
        try:
            laws = on_front(publication)
        except FrontRefused as error:
            logger.warning("refused the front of run %s: %s", printable(publication.run_id, max_chars=128),
                           printable(error, max_chars=600))
            return None
        return FrontReceipt(run_id=publication.run_id, receiver=receiver,
                            laws=len(publication.laws) if laws is None else laws).to_bytes()

    return bus.serve(front_key(namespace), respond)


def serve(
    bus: Bus,
    handle: Callable[[FrontPublication], None],
    *,
    receiver: str,
    namespace: str = "",
    settings: ServiceSettings = ServiceSettings(),
    once: bool = False,
    run_id: str | None = None,
    out: Path | None = None,
    max_fronts: int = DEFAULT_MAX_FRONTS,
    stop: threading.Event | None = None,
) -> int:
    """Receive fronts on the bus and ``handle`` each, one at a time, on this thread.

    The bus callback only checks and queues the publication (:class:`FrontIntake`; it runs
    on Zenoh's thread); the analysis runs here. With ``once`` the first front taken is
    the only one: the service refuses the others and returns after handling it; with
    ``run_id`` only that run's front is taken; with ``out`` no more than ``max_fronts``
    front directories are kept there (:class:`FrontIntake`). Returns the number of fronts
    handled when ``stop`` is set, or after the first one with ``once``.
    """
    intake = FrontIntake(settings, once=once, run_id=run_id, out=out, max_fronts=max_fronts)
    stop = stop or threading.Event()
    handled = 0
    declaration = serve_fronts(bus, intake.offer, receiver=receiver, namespace=namespace)
    wanted = "" if run_id is None else f" (only the front of run {run_id})"
    logger.info("analysis service %s waiting for fronts%s", receiver, wanted)
    try:
        while not stop.is_set():
            publication = intake.next(timeout=0.2)
            if publication is None:
                continue
            logger.info("front of run %s received (problem %s, %d laws)", printable(publication.run_id, max_chars=128),
                        printable(publication.problem.name, max_chars=200), len(publication.laws))
            handle(publication)
            handled += 1
            if once:
                break
    finally:
        declaration.close()
    return handled
