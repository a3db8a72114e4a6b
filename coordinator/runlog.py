"""The run log ``run.mcap``: the coordinator's records and its writer.

The channels, their JSON Schemas and the generic MCAP writer and reader are shared with
the analysis service and live in :mod:`crystalbox.io.runlog`; this module builds the
coordinator's records (pure functions, shared with :mod:`coordinator.replay`) and
:class:`RunLogWriter`. ``docs/log-format.md`` describes every field::

    /run                 once, first: the configuration, resolved settings, versions, seed, host
    /worker              worker joined, left, lost (tasks re-dispatched), request re-dispatched
    /evaluation          per candidate asked for: the law as sent, the evaluation, cache hit
    /generation          per generation: statistics, population, front, the evolution's state
    /trajectory          per final-front law: x(t), ẋ(t), r(t), subsampled (msgpack)
    /trajectory/preview  the same, downsampled further (JSON, for viewers)
    /front               once, last: the final front, the same records as front.json

The file is chunked (zstd, ~512 KiB) and indexed, and :meth:`RunLogWriter.end_generation`
ends the chunk and flushes the file after each generation, so a killed run loses at most
the generation in progress.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import json
import logging
import platform
import socket
import time
from collections.abc import Iterator, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from crystalbox import ControlLaw, Evaluation, Problem, law_from_wire, law_to_wire, to_infix
from crystalbox.io.dispatch import WorkerEvent
from crystalbox.expression import TreeLimits
from crystalbox.frequency import kuramoto_order_parameter
from crystalbox.simulation import IntegrationStatus
from crystalbox.io.protocol import problem_hash, problem_to_wire
from crystalbox.io.runlog import LOG_FORMAT_VERSION, LogKind, LogWriter, schemas
from crystalbox.records import RecordLimits, codec, json_number, number_from_json

from .evolution import EvolutionSnapshot, Scored
from .settings import SearchConfig

logger = logging.getLogger(__name__)

PACKAGES = ("crystalbox", "deap", "numpy", "scipy", "numba", "sympy", "eclipse-zenoh", "msgpack", "mcap")
# Logged laws are re-read with the limits the search itself used for unsent laws: the log
# holds laws beyond the problem's tree limits too (penalised, never sent).
LOG_LIMITS = TreeLimits(max_nodes=10**9, max_height=10**6, max_bytes=10**12)
# A log is this program's own output, not a peer's: its records are bounded only loosely.
RECORD_LIMITS = RecordLimits(max_items=10**7, max_text=10**7, max_name=10**5)

SCHEMAS = schemas()  # by topic, as stored in run.mcap (crystalbox.io.runlog.RUN_CHANNELS)
EVALUATION = codec(Evaluation)  # the /evaluation fields and a member's evaluation

# ------------------------------------------------------------------------------ codecs


def plain(value: object) -> object:
    """Settings as JSON data: dataclasses as maps (field order), enums by value, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {field.name: plain(getattr(value, field.name)) for field in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [plain(item) for item in value]
    if isinstance(value, float):
        return json_number(value)
    return value


def evaluation_from_record(law: ControlLaw, record: Mapping[str, Any], where: str) -> Evaluation:
    """The :class:`Evaluation` of ``law`` (the tree sent) from a record holding its fields (:data:`EVALUATION`).

    Raises
    ------
    crystalbox.records.RecordError
        A ``ValueError`` naming the path of the first malformed field.
    """
    return EVALUATION.from_record(record, where, limits=RECORD_LIMITS, law=law)


def member_record(scored: Scored) -> dict:
    """A population member: infix, tree (the scored law), the costs NSGA-II used, the evaluation or null."""
    return {"infix": to_infix(scored.law), "tree": law_to_wire(scored.law),
            "costs": [json_number(c) for c in scored.costs],
            "evaluation": None if scored.evaluation is None else EVALUATION.to_record(scored.evaluation)}


def member_from_record(record: Mapping[str, Any], problem: Problem, where: str) -> Scored:
    """The inverse of :func:`member_record`, validated against the problem's primitives."""
    law = law_from_wire(record["tree"], problem.primitives, LOG_LIMITS)
    costs = tuple(number_from_json(c, f"{where}.costs") for c in record["costs"])
    fields = record["evaluation"]
    evaluation = None if fields is None else evaluation_from_record(law, fields, f"{where}.evaluation")
    # The evaluation's law is the scored law itself (Evolution.tell scores evaluation.law).
    return Scored(law=law if evaluation is None else evaluation.law, costs=costs, evaluation=evaluation)


def snapshot_record(snapshot: EvolutionSnapshot) -> dict:
    """The evolution's state; the random state as JSON lists (rebuilt and checked on read).

    ``same_as``: per population slot, the first slot holding the same individual
    (:class:`~coordinator.evolution.EvolutionSnapshot`; a resumed run needs it to select as the original).
    """
    version, internal, gauss_next = snapshot.random_state
    return {"next_generation": snapshot.generation, "done": snapshot.done, "stopped_early": snapshot.stopped_early,
            "random_state": [version, list(internal), gauss_next], "same_as": list(snapshot.same_as)}


def versions() -> dict[str, str | None]:
    """Installed versions of the packages a run's results depend on (None where absent)."""
    found: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def run_record(config: SearchConfig, problem: Problem, *, run_id: str, config_toml: str | None,
               resumed_from: Mapping[str, Any] | None) -> dict:
    """The /run message: configuration as given and resolved, versions, seed, host."""
    return {
        "format_version": LOG_FORMAT_VERSION, "run_id": run_id, "problem_name": problem.name,
        "problem_hash": problem_hash(problem), "config_toml": config_toml,
        "settings": {"problem": plain(config.problem), "gp": plain(config.gp), "description": config.description,
                     "search_problem": problem_to_wire(problem)},
        "versions": versions(), "seed": config.gp.seed,
        "host": {"hostname": socket.gethostname(), "platform": platform.platform(),
                 "python": platform.python_version()},
        "resumed_from": None if resumed_from is None else dict(resumed_from),
    }


def generation_record(*, generation: int, asked: int, cache_hits: int, evaluated: int, penalised_unsent: int,
                      seconds: float, snapshot: EvolutionSnapshot, front: Sequence[Scored],
                      workers: int | None = None) -> dict:
    """The /generation message; ``front`` members are referred to by index into the population.

    ``workers``: the workers live when the generation was told (None in process).
    """
    population = snapshot.population
    index = {id(member): i for i, member in enumerate(population)}
    n_costs = len(population[0].costs) if population else 0
    best = [min(member.costs[j] for member in population) for j in range(n_costs)]
    return {
        "generation": generation, "asked": asked, "cache_hits": cache_hits, "evaluated": evaluated,
        "penalised_unsent": penalised_unsent, "best_first_cost": json_number(best[0]) if best else "nan",
        "best_costs": [json_number(b) for b in best], "front_size": len(front), "seconds": seconds,
        "workers": workers, "population": [member_record(member) for member in population],
        "front": [index[id(member)] for member in front],
        "evolution": snapshot_record(snapshot),
    }


def evaluation_record(*, generation: int, candidate: int, sent: ControlLaw, evaluation: Evaluation,
                      cache_hit: bool) -> dict:
    """The /evaluation message: the law as sent (the cache key) and what came back."""
    return {"generation": generation, "candidate": candidate, "tree": law_to_wire(sent), "infix": to_infix(sent),
            "cache_hit": cache_hit, **EVALUATION.to_record(evaluation)}


def worker_record(event: WorkerEvent, generation: int | None) -> dict:
    """The /worker message of a dispatcher event, with the generation it happened in."""
    return {"generation": generation, "kind": event.kind.value, "worker": event.worker, "time": event.time,
            "task_ids": list(event.task_ids), "request_ids": list(event.request_ids), "live": event.live,
            "reason": event.reason}


class TrajectoryLike(Protocol):
    """What a trajectory function returns (:class:`crystalbox.simulation.Trajectory` is one)."""

    @property
    def t(self) -> np.ndarray: ...  # (n,)
    @property
    def x(self) -> np.ndarray: ...  # (n, N)
    @property
    def xdot(self) -> np.ndarray: ...  # (n, N)
    @property
    def status(self) -> IntegrationStatus: ...


def subsample_indices(samples: int, points: int) -> np.ndarray:
    """``points`` sample indices spread evenly over ``samples`` (first and last included), or all of them."""
    if points < 2:
        raise ValueError(f"need at least 2 points, got {points}")
    if samples <= points:
        return np.arange(samples)
    return np.unique(np.round(np.linspace(0, samples - 1, points)).astype(np.int64))


def trajectory_records(*, run_id: str, index: int, law: ControlLaw, trajectory: TrajectoryLike, points: int,
                       preview_points: int) -> tuple[dict, dict]:
    """The /trajectory record (msgpack: plain floats, NaN as is) and its /trajectory/preview (JSON).

    r(t) is the Kuramoto order parameter of all samples (Hilbert phases need the full
    resolution), subsampled afterwards like x and ẋ. A trajectory that failed has NaN
    samples after the failure; its r is NaN throughout (no phase is defined).
    """
    t = np.asarray(trajectory.t, dtype=np.float64)
    x = np.asarray(trajectory.x, dtype=np.float64)
    xdot = np.asarray(trajectory.xdot, dtype=np.float64)
    if trajectory.status.ok and np.all(np.isfinite(x)):
        r = kuramoto_order_parameter(x)
    else:
        r = np.full(len(t), np.nan)

    def record(keep: np.ndarray, as_json: bool) -> dict:
        convert = json_number if as_json else float
        def column(values: np.ndarray) -> list:
            return [convert(v) for v in values[keep].tolist()]
        return {"run_id": run_id, "index": index, "law": to_infix(law), "tree": law_to_wire(law),
                "status": trajectory.status.code, "message": trajectory.status.message, "samples": len(t),
                "points": len(keep), "t": column(t), "x": [column(x[:, j]) for j in range(x.shape[1])],
                "xdot": [column(xdot[:, j]) for j in range(xdot.shape[1])], "r": column(r)}

    return record(subsample_indices(len(t), points), False), record(subsample_indices(len(t), preview_points), True)


# ------------------------------------------------------------------------------ writer


class RunLogWriter(LogWriter):
    """Writes ``run.mcap``; use as a context manager so the file is finished on every exit.

    Parameters
    ----------
    path
        The file to create (replaced if present).
    run
        The /run record (:func:`run_record`); also stored as MCAP metadata ``crystalbox.run``.
    chunk_size
        As :class:`~crystalbox.io.runlog.LogWriter` (default ``CHUNK_SIZE``, ~512 KiB).
    """

    def __init__(self, path: str | Path, run: Mapping[str, Any], *, chunk_size: int | None = None) -> None:
        started = time.perf_counter()
        self.seconds = 0.0  # spent logging: in this writer and in the blocks timed with timed()
        super().__init__(path, LogKind.RUN, chunk_size=chunk_size, metadata={"crystalbox.run": {
            "run_id": str(run["run_id"]), "seed": str(run["seed"]), "problem_hash": str(run["problem_hash"]),
            "config_toml": run["config_toml"] or "", "settings": json.dumps(run["settings"])}})
        try:
            self.write("/run", run)
            self.flush()
        except BaseException:
            self.close()
            raise
        self.seconds += time.perf_counter() - started

    @contextlib.contextmanager
    def timed(self) -> Iterator[None]:
        """Count the time spent in the block (building and writing records) in :attr:`seconds`."""
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds += time.perf_counter() - started

    def close(self) -> None:
        started = time.perf_counter()
        try:
            super().close()
        finally:
            self.seconds += time.perf_counter() - started

    def end_generation(self) -> None:
        """End the chunk and flush the file: everything written so far survives a kill."""
        self.flush()


__all__ = ["EVALUATION", "LOG_FORMAT_VERSION", "RunLogWriter", "SCHEMAS", "TrajectoryLike",
           "evaluation_from_record", "evaluation_record",
           "generation_record", "run_record", "subsample_indices", "trajectory_records",
           "worker_record"]
