"""The analysis service: from a published final front to a report and an ``analysis.mcap``.

Two ways in, one function doing the work (:func:`analyze_publication`):

* online — :func:`serve` answers the fronts that ``crystalbox run`` (or
  ``crystalbox replay --publish``) pushes on ``crystalbox/front`` and analyses each;
* offline — ``crystalbox analyze RUN.mcap`` rebuilds the run's publication from its log
  and calls :func:`analyze_publication` directly.

The service talks to the rest of the system only through the bus and the log; the
simulations it needs (critical-value checks, the Arnold tongue, the Kuramoto traces) go
through callables the command injects: the worker pool through the dispatcher when
workers are connected, else the compiled kernel in this process.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from crystalbox import CrystalboxError, ProtocolError
from crystalbox.evaluator import Evaluator
from crystalbox.io.bus import Bus, Declaration
from crystalbox.problem import ConstantFit
from crystalbox.io.keys import check_worker_id, front_key
from crystalbox.io.protocol import FrontPublication, FrontReceipt
from crystalbox.io.runlog import ANALYSIS_LOG_NAME

from .log import AnalysisLogWriter
from .report import FrontReport, analysis_record, write_report
from .study import LawStudy, Progress, StudySettings, TrajectoryFunction, study_law
from .tongue import arnold_tongue

logger = logging.getLogger(__name__)

#: Name of the report directory beside a run's ``run.mcap``.
REPORT_DIRECTORY = "analysis"


@dataclass(frozen=True, slots=True, kw_only=True)
class ServiceSettings:
    """What the service computes for each front.

    Parameters
    ----------
    study
        Per-law settings (:class:`~analysis.study.StudySettings`).
    tongue_detunings, tongue_couplings
        Points of the uncontrolled Arnold tongue grid (two-oscillator problems); 0 skips it.
    max_laws
        Analyse at most this many laws of a front (in front order); 0 for all.
    """

    study: StudySettings = StudySettings()
    tongue_detunings: int = 17
    tongue_couplings: int = 9
    max_laws: int = 0

    def __post_init__(self) -> None:
        if self.tongue_detunings < 0 or self.tongue_couplings < 0 or self.max_laws < 0:
            raise ValueError("tongue grid sizes and max_laws must be >= 0")


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontAnalysis:
    """What one front's analysis produced."""

    run_id: str
    studies: tuple[LawStudy, ...]
    report: FrontReport
    log: Path
    seconds: float


def report_directory(publication: FrontPublication, fallback: Path) -> Path:
    """``<run dir>/analysis`` when the publication names its run log, else ``fallback``."""
    if publication.run_log:
        return Path(publication.run_log).parent / REPORT_DIRECTORY
    return fallback


def analyze_publication(
    publication: FrontPublication,
    directory: str | Path,
    *,
    settings: ServiceSettings = ServiceSettings(),
    evaluator: Evaluator | None = None,
    trajectory: TrajectoryFunction | None = None,
    progress: Progress | None = None,
    log_path: str | Path | None = None,
) -> FrontAnalysis:
    """Study every law of a front, write the report and the ``/analysis`` records.

    Parameters
    ----------
    publication
        The front (its laws are validated against its problem here).
    directory
        Report directory (``report.md`` and figures).
    settings
        What to compute.
    evaluator, trajectory
        The simulations' evaluator and the trajectory callable (see :mod:`analysis.study`); None skips
        what needs them.
    progress
        Receives a message per stage.
    log_path
        Where to write the analysis log; default ``analysis.mcap`` in ``directory``'s parent
        when the publication names its run log, else in ``directory``.

    Raises
    ------
    crystalbox.ProtocolError
        If a law of the publication does not validate against its problem.
    """
    started = time.perf_counter()
    directory = Path(directory)
    # The laws carry their fitted constants: simulate them as given, never refit.
    problem = replace(publication.problem, constant_fit=ConstantFit())
    laws = publication.control_laws()
    if settings.max_laws:
        laws = laws[: settings.max_laws]
    say = progress or (lambda message: None)
    studies = []
    for index, law in enumerate(laws):
        say(f"[{index + 1}/{len(laws)}] analysing {publication.laws[index].infix}")
        studies.append(study_law(problem, law, settings.study, index=index, evaluator=evaluator,
                                 trajectory=trajectory, progress=progress))
    tongue = None
    if evaluator is not None and problem.network.size == 2 and settings.tongue_detunings and settings.tongue_couplings:
        say("Arnold tongue of the uncontrolled system")
        detuning = abs(problem.network.omega[1] - problem.network.omega[0])
        reach = max(3.0 * detuning, 2.0 * problem.network.c2, 0.02)
        try:
            tongue = arnold_tongue(problem, evaluator, np.linspace(-reach, reach, settings.tongue_detunings),
                                   np.linspace(0.0, max(2.0 * problem.network.c2, reach), settings.tongue_couplings))
        except (CrystalboxError, ValueError) as error:  # the laws' studies are written without it
            say(f"Arnold tongue skipped: {error}")
            logger.warning("Arnold tongue skipped: %s", error)
    report = write_report(directory, problem, studies, title=f"Analysis of the final front of run {publication.run_id}",
                          tongue=tongue)
    if log_path is None:
        log_path = (Path(publication.run_log).parent if publication.run_log else directory) / ANALYSIS_LOG_NAME
    log_path = Path(log_path)
    with AnalysisLogWriter(log_path, run_id=publication.run_id, run_log=publication.run_log) as log:
        for study in studies:
            log.write("/analysis", analysis_record(study, run_id=publication.run_id, source=str(publication.source),
                                                   report=report.path))
    say(f"report written to {report.path}")
    return FrontAnalysis(run_id=publication.run_id, studies=tuple(studies), report=report, log=log_path,
                         seconds=time.perf_counter() - started)


def serve_fronts(bus: Bus, on_front: Callable[[FrontPublication], None], *, receiver: str,
                 namespace: str = "") -> Declaration:
    """Answer the fronts published on ``crystalbox/front``: ``on_front(publication)``, then a receipt.

    The publisher (``crystalbox run``, ``replay --publish``) waits for the receipts with a
    deadline (:func:`coordinator.publication.publish_front`), so a front is answered only
    after ``on_front`` has taken it; ``on_front`` runs on Zenoh's thread, so it must hand
    the publication over (a queue) and return. A payload that is not a valid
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
            logger.warning("ignoring an invalid front publication: %s", error)
            return None
        on_front(publication)
        return FrontReceipt(run_id=publication.run_id, receiver=receiver, laws=len(publication.laws)).to_bytes()

    return bus.serve(front_key(namespace), respond)


def serve(
    bus: Bus,
    handle: Callable[[FrontPublication], None],
    *,
    receiver: str,
    namespace: str = "",
    once: bool = False,
    stop: threading.Event | None = None,
) -> int:
    """Receive fronts on the bus and ``handle`` each, one at a time, on this thread.

    The bus callback only queues the publication (it runs on Zenoh's thread); the
    analysis runs here. Returns the number of fronts handled when ``stop`` is set, or
    after the first one with ``once``.
    """
    fronts: queue.Queue[FrontPublication] = queue.Queue()
    stop = stop or threading.Event()
    handled = 0
    declaration = serve_fronts(bus, fronts.put, receiver=receiver, namespace=namespace)
    logger.info("analysis service %s waiting for fronts", receiver)
    try:
        while not stop.is_set():
            try:
                publication = fronts.get(timeout=0.2)
            except queue.Empty:
                continue
            logger.info("front of run %s received (%d laws)", publication.run_id, len(publication.laws))
            handle(publication)
            handled += 1
            if once:
                break
    finally:
        declaration.close()
    return handled
