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
  reported, not analysed; a problem beyond what a worker would simulate
  (:class:`~crystalbox.io.limits.WorkerLimits`) is refused;
* each law is studied in a child process under a deadline (:mod:`analysis.isolation`),
  and so is the Arnold tongue: sympy cannot be stopped otherwise;
* it answers (a :class:`~crystalbox.io.protocol.FrontReceipt`) only the fronts it takes
  (:class:`FrontIntake`): ``--once`` takes one and refuses the others, ``--run-id`` only
  the front of that run, and a full queue refuses more;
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
from crystalbox.io.limits import LimitExceeded, WorkerLimits
from crystalbox.io.protocol import FrontPublication, FrontReceipt
from crystalbox.io.runlog import RunLogError
from crystalbox.problem import ConstantFit
from crystalbox.records import RecordError, json_data
from crystalbox.terminal import printable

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
        Analyse at most this many laws of a front (in front order); 0 for all.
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
    max_laws: int = 0
    tree_limits: TreeLimits = SERVICE_TREE_LIMITS
    isolation: Isolation | None = Isolation()

    def __post_init__(self) -> None:
        if self.tongue_detunings < 0 or self.tongue_couplings < 0 or self.max_laws < 0:
            raise ValueError("tongue grid sizes and max_laws must be >= 0")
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
    """The front's laws (the first ``max_laws``), each checked against the service's tree limits.

    The check (token count, height, the tree against the problem's primitives) is linear
    in the tree and comes before anything else is done with a law.
    """
    members = publication.laws[: settings.max_laws] if settings.max_laws else publication.laws
    limits = settings.tree_limits
    admitted = []
    for index, member in enumerate(members):
        try:
            law = member.control_law(publication.problem.primitives, limits)
        except (CrystalboxError, ValueError, RecursionError) as error:
            reason = (f"law {index} refused by this service's tree limits (at most {limits.max_nodes} nodes, "
                      f"height {limits.max_height}; --max-nodes, --max-height): {printable(error, max_chars=300)}")
            admitted.append(AdmittedLaw(index=index, law=None, tree=member.tree, refusal=reason))
        else:
            admitted.append(AdmittedLaw(index=index, law=law, tree=member.tree))
    return tuple(admitted)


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


def _run(task, settings: ServiceSettings, say: Progress) -> Outcome:
    isolation = settings.isolation
    if isolation is None:
        return run_here(task, progress=say)
    return run_isolated(task, deadline=isolation.law_deadline, stage_deadlines=isolation.stage_deadlines,
                        progress=say)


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
            section, record = _law_outcome(_run(task, settings, say), problem, item, staging, run_id=run_id,
                                           source=source, report=report_path, say=say)
            sections.append(section)
            records.append(record)
        front = _tongue(problem, settings, evaluator, staging, say)
        title = f"Analysis of the final front of run {printable(run_id, max_chars=128)}"
        label = ("" if publication.run_log is None else
                 f" Its publisher named its run log `{printable(publication.run_log, max_chars=300)}` "
                 "(a label: nothing is read or written there).")
        laws = len(publication.laws)
        about = ReportSection(lines=(f"Published by a {source} ({laws} law{'s' if laws != 1 else ''} on the front, "
                                     f"the first {len(admitted)} considered).{label}", ""))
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
            say: Progress) -> tuple[ReportSection, ...]:
    """The Arnold tongue's section (two-oscillator problems, when asked for and simulations are available)."""
    if evaluator is None or problem.network.size != 2 or not (settings.tongue_detunings and settings.tongue_couplings):
        return ()
    say("Arnold tongue of the uncontrolled system")
    task = TongueTask(problem=problem, evaluator=evaluator, detunings=settings.tongue_detunings,
                      couplings=settings.tongue_couplings, directory=str(staging))
    try:
        outcome = _run(task, settings, say)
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
    oscillators, samples, window, steps, memory, as a worker bounds them); it has no law
    within the service's tree limits; ``once`` is set and a front was taken already; or
    ``capacity`` fronts are waiting. A front not taken is refused with
    :class:`FrontRefused`, and gets no receipt.
    """

    def __init__(self, settings: ServiceSettings, *, once: bool = False, run_id: str | None = None,
                 capacity: int = MAX_QUEUED_FRONTS, problem_limits: WorkerLimits = WorkerLimits()) -> None:
        self._settings = settings
        self._problem_limits = problem_limits
        self._once = once
        self._run_id = run_id
        self._queue: queue.Queue[FrontPublication] = queue.Queue(maxsize=capacity)
        self._lock = threading.Lock()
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
        admitted = admit_laws(publication, self._settings)
        taken = sum(1 for item in admitted if item.law is not None)
        if not taken:
            reasons = "; ".join(item.refusal for item in admitted[:3]) or "the front has no law"
            raise FrontRefused(f"no law within this service's limits: {reasons}")
        with self._lock:
            if self._once and self._taken:
                raise FrontRefused("this service (--once) has taken its front already")
            try:
                self._queue.put_nowait(publication)
            except queue.Full:
                raise FrontRefused(f"{self._queue.maxsize} fronts are waiting for analysis already") from None
            self._taken += 1
        return taken

    def next(self, timeout: float) -> FrontPublication | None:
        """The next front taken, or None after ``timeout`` seconds."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None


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
    stop: threading.Event | None = None,
) -> int:
    """Receive fronts on the bus and ``handle`` each, one at a time, on this thread.

    The bus callback only checks and queues the publication (:class:`FrontIntake`; it runs
    on Zenoh's thread); the analysis runs here. With ``once`` the first front taken is
    the only one: the service refuses the others and returns after handling it; with
    ``run_id`` only that run's front is taken. Returns the number of fronts handled when
    ``stop`` is set, or after the first one with ``once``.
    """
    intake = FrontIntake(settings, once=once, run_id=run_id)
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
