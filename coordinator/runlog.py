"""The run log ``run.mcap``: channels, their JSON schemas, the record codecs and the writer.

Four channels, JSON-encoded with a ``jsonschema`` schema each (Foxglove reads them);
``docs/log-format.md`` describes every field::

    /run         once, first: the configuration, resolved settings, versions, seed, host
    /evaluation  per candidate asked for: the law as sent, the evaluation, cache hit
    /generation  per generation: statistics, population, front, the evolution's state
    /front       once, last: the final front, the same records as front.json

The file is chunked (zstd, ~512 KiB) and indexed, and :meth:`RunLogWriter.end_generation`
ends the chunk and flushes the file after each generation, so a killed run loses at most
the generation in progress. The writer is the I/O edge; the record functions here are
pure and shared with :mod:`coordinator.replay`.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import platform
import socket
import time
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import CompressionType, IndexType, Writer

from crystalbox import ControlLaw, Evaluation, Problem, ProblemConfig, law_from_wire, law_to_wire, to_infix
from crystalbox.expression import TreeLimits
from crystalbox.protocol import problem_hash, problem_to_wire

from .evolution import EvolutionSnapshot, Scored
from .front import front_records

logger = logging.getLogger(__name__)

LOG_FORMAT_VERSION = 1
CHUNK_SIZE = 512 * 1024
PROFILE = "crystalbox"
PACKAGES = ("crystalbox", "deap", "numpy", "scipy", "numba", "sympy", "eclipse-zenoh", "msgpack", "mcap")
# Logged laws are re-read with the limits the search itself used for unsent laws: the log
# holds laws beyond the problem's tree limits too (penalised, never sent).
LOG_LIMITS = TreeLimits(max_nodes=10**9, max_height=10**6, max_bytes=10**12)

# ----------------------------------------------------------------------------- schemas

_NUMBER = {"type": ["number", "string"], "description": "a float; non-finite as \"nan\", \"inf\", \"-inf\""}
_NUMBERS = {"type": "array", "items": _NUMBER}
_TREE = {"type": "object", "required": ["tokens", "constants"],
         "properties": {"tokens": {"type": "array", "items": {"type": ["string", "number"]}},
                        "constants": {"type": "object", "additionalProperties": {"type": "number"}}}}
_EVALUATION_FIELDS = {
    "constants": {"type": "object", "additionalProperties": {"type": "number"}},
    "costs": _NUMBERS, "omega": _NUMBERS, "amplitude": _NUMBERS,
    "flags": {"type": "array", "items": {"type": "string"}},
    "penalty": {"type": ["string", "null"]}, "penalty_message": {"type": ["string", "null"]},
    "steps": {"type": "integer"}, "rhs_calls": {"type": "integer"},
}
_MEMBER = {"type": "object", "required": ["infix", "tree", "costs", "evaluation"],
           "properties": {"infix": {"type": "string"}, "tree": _TREE, "costs": _NUMBERS,
                          "evaluation": {"type": ["object", "null"], "properties": _EVALUATION_FIELDS}}}

SCHEMAS: dict[str, dict] = {
    "/run": {
        "title": "crystalbox.Run", "type": "object",
        "required": ["format_version", "run_id", "problem_name", "problem_hash", "config_toml", "settings",
                     "versions", "seed", "host", "resumed_from"],
        "properties": {
            "format_version": {"type": "integer"}, "run_id": {"type": "string"},
            "problem_name": {"type": "string"}, "problem_hash": {"type": "string"},
            "config_toml": {"type": ["string", "null"], "description": "the TOML text as given, if known"},
            "settings": {"type": "object", "required": ["problem", "gp", "description"]},
            "versions": {"type": "object", "additionalProperties": {"type": ["string", "null"]}},
            "seed": {"type": "integer"},
            "host": {"type": "object", "required": ["hostname", "platform", "python"]},
            "resumed_from": {"type": ["object", "null"], "required": ["path", "run_id", "generation"]},
        },
    },
    "/evaluation": {
        "title": "crystalbox.Evaluation", "type": "object",
        "required": ["generation", "candidate", "tree", "infix", "cache_hit", *_EVALUATION_FIELDS],
        "properties": {"generation": {"type": "integer"}, "candidate": {"type": "integer"},
                       "tree": _TREE, "infix": {"type": "string"}, "cache_hit": {"type": "boolean"},
                       **_EVALUATION_FIELDS},
    },
    "/generation": {
        "title": "crystalbox.Generation", "type": "object",
        "required": ["generation", "asked", "cache_hits", "evaluated", "penalised_unsent", "best_first_cost",
                     "best_costs", "front_size", "seconds", "population", "front", "evolution"],
        "properties": {
            "generation": {"type": "integer"}, "asked": {"type": "integer"}, "cache_hits": {"type": "integer"},
            "evaluated": {"type": "integer"}, "penalised_unsent": {"type": "integer"},
            "best_first_cost": _NUMBER, "best_costs": _NUMBERS, "front_size": {"type": "integer"},
            "seconds": {"type": "number"},
            "population": {"type": "array", "items": _MEMBER},
            "front": {"type": "array", "items": {"type": "integer"},
                      "description": "indices into population"},
            "evolution": {"type": "object", "required": ["next_generation", "done", "stopped_early", "random_state"],
                          "properties": {"next_generation": {"type": "integer"}, "done": {"type": "boolean"},
                                         "stopped_early": {"type": "boolean"},
                                         "random_state": {"type": "array", "minItems": 3, "maxItems": 3}}},
        },
    },
    "/front": {
        "title": "crystalbox.Front", "type": "object", "required": ["front"],
        "properties": {"front": {"type": "array", "items": {
            "type": "object", "required": ["law", "tree", "length", "constants", "costs", "flags"]}}},
    },
}

# ------------------------------------------------------------------------------ codecs


def number(value: float) -> float | str:
    """A float for JSON: finite as is (exact through repr), else ``"nan"``, ``"inf"``, ``"-inf"``."""
    value = float(value)
    return value if math.isfinite(value) else str(value)


def from_number(value: object, where: str) -> float:
    """The inverse of :func:`number`; raises ValueError on anything else."""
    if isinstance(value, bool):
        raise ValueError(f"{where}: expected a number, got a boolean")
    if isinstance(value, (int, float)):
        return float(value)
    if value in ("nan", "inf", "-inf"):
        return float(value)
    raise ValueError(f"{where}: expected a number, got {value!r}")


def plain(value: object) -> object:
    """Settings as JSON data: dataclasses as maps (field order), enums by value, tuples as lists."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {field.name: plain(getattr(value, field.name)) for field in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [plain(item) for item in value]
    if isinstance(value, float):
        return number(value)
    return value


def evaluation_fields(evaluation: Evaluation) -> dict:
    """The evaluation's fields (the law's returned constants included) as JSON data."""
    return {
        "constants": dict(evaluation.law.constants),
        "costs": [number(c) for c in evaluation.costs],
        "omega": [number(w) for w in evaluation.omega],
        "amplitude": [number(a) for a in evaluation.amplitude],
        "flags": list(evaluation.flags), "penalty": evaluation.penalty,
        "penalty_message": evaluation.penalty_message, "steps": evaluation.steps, "rhs_calls": evaluation.rhs_calls,
    }


def evaluation_from_fields(law: ControlLaw, fields: Mapping[str, Any], where: str) -> Evaluation:
    """The :class:`Evaluation` of ``law`` (the tree sent) from :func:`evaluation_fields` data.

    Raises
    ------
    ValueError, TypeError, KeyError
        On malformed data.
    """
    def floats(name: str) -> tuple[float, ...]:
        return tuple(from_number(v, f"{where}.{name}") for v in fields[name])

    def text(value: object, name: str) -> str | None:
        if value is not None and not isinstance(value, str):
            raise ValueError(f"{where}.{name}: expected a string or null")
        return value

    flags = fields["flags"]
    if not isinstance(flags, list) or not all(isinstance(f, str) for f in flags):
        raise ValueError(f"{where}.flags: expected a list of strings")
    steps, rhs_calls = fields["steps"], fields["rhs_calls"]
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (steps, rhs_calls)):
        raise ValueError(f"{where}: steps and rhs_calls must be integers")
    constants = fields["constants"]
    if not isinstance(constants, dict):
        raise ValueError(f"{where}.constants: expected a map")
    return Evaluation(law=law.with_constants({str(k): from_number(v, f"{where}.constants") for k, v in
                                              constants.items()}),
                      omega=floats("omega"), amplitude=floats("amplitude"), costs=floats("costs"),
                      flags=tuple(flags), penalty=text(fields["penalty"], "penalty"),
                      penalty_message=text(fields["penalty_message"], "penalty_message"), steps=steps,
                      rhs_calls=rhs_calls)


def member_record(scored: Scored) -> dict:
    """A population member: infix, tree (the scored law), the costs NSGA-II used, the evaluation or null."""
    return {"infix": to_infix(scored.law), "tree": law_to_wire(scored.law),
            "costs": [number(c) for c in scored.costs],
            "evaluation": None if scored.evaluation is None else evaluation_fields(scored.evaluation)}


def member_from_record(record: Mapping[str, Any], problem: Problem, where: str) -> Scored:
    """The inverse of :func:`member_record`, validated against the problem's primitives."""
    law = law_from_wire(record["tree"], problem.primitives, LOG_LIMITS)
    costs = tuple(from_number(c, f"{where}.costs") for c in record["costs"])
    fields = record["evaluation"]
    evaluation = None if fields is None else evaluation_from_fields(law, fields, f"{where}.evaluation")
    # The evaluation's law is the scored law itself (Evolution.tell scores evaluation.law).
    return Scored(law=law if evaluation is None else evaluation.law, costs=costs, evaluation=evaluation)


def snapshot_record(snapshot: EvolutionSnapshot) -> dict:
    """The evolution's state; the random state as JSON lists (rebuilt and checked on read)."""
    version, internal, gauss_next = snapshot.random_state
    return {"next_generation": snapshot.generation, "done": snapshot.done, "stopped_early": snapshot.stopped_early,
            "random_state": [version, list(internal), gauss_next]}


def versions() -> dict[str, str | None]:
    """Installed versions of the packages a run's results depend on (None where absent)."""
    found: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = None
    return found


def run_record(config: ProblemConfig, problem: Problem, *, run_id: str, config_toml: str | None,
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
                      seconds: float, snapshot: EvolutionSnapshot, front: Sequence[Scored]) -> dict:
    """The /generation message; ``front`` members are referred to by index into the population."""
    population = snapshot.population
    index = {id(member): i for i, member in enumerate(population)}
    n_costs = len(population[0].costs) if population else 0
    best = [min(member.costs[j] for member in population) for j in range(n_costs)]
    return {
        "generation": generation, "asked": asked, "cache_hits": cache_hits, "evaluated": evaluated,
        "penalised_unsent": penalised_unsent, "best_first_cost": number(best[0]) if best else "nan",
        "best_costs": [number(b) for b in best], "front_size": len(front), "seconds": seconds,
        "population": [member_record(member) for member in population],
        "front": [index[id(member)] for member in front],
        "evolution": snapshot_record(snapshot),
    }


def evaluation_record(*, generation: int, candidate: int, sent: ControlLaw, evaluation: Evaluation,
                      cache_hit: bool) -> dict:
    """The /evaluation message: the law as sent (the cache key) and what came back."""
    return {"generation": generation, "candidate": candidate, "tree": law_to_wire(sent), "infix": to_infix(sent),
            "cache_hit": cache_hit, **evaluation_fields(evaluation)}


def encode(record: Mapping[str, Any]) -> bytes:
    """JSON bytes of a record (no NaN: non-finite floats are strings already)."""
    return json.dumps(record, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode("utf-8")


# ------------------------------------------------------------------------------ writer


class RunLogWriter:
    """Writes ``run.mcap``; use as a context manager so the file is finished on every exit.

    Parameters
    ----------
    path
        The file to create (replaced if present).
    run
        The /run record (:func:`run_record`); also stored as MCAP metadata ``crystalbox.run``.
    """

    def __init__(self, path: str | Path, run: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self._stream: IO[bytes] = open(self.path, "wb")
        try:
            self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                                  index_types=IndexType.ALL)
            self._writer.start(profile=PROFILE, library=f"crystalbox run log {LOG_FORMAT_VERSION}")
            self._channels = {}
            for topic, schema in SCHEMAS.items():
                schema_id = self._writer.register_schema(name=schema["title"], encoding="jsonschema",
                                                         data=json.dumps(schema).encode("utf-8"))
                self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                      schema_id=schema_id)
            self._writer.add_metadata("crystalbox.run", {
                "run_id": str(run["run_id"]), "seed": str(run["seed"]), "problem_hash": str(run["problem_hash"]),
                "config_toml": run["config_toml"] or "", "settings": json.dumps(run["settings"])})
            self.write("/run", run)
            self._writer.flush()
        except BaseException:
            self._stream.close()
            raise
        self._closed = False

    def write(self, topic: str, record: Mapping[str, Any], *, log_time: int | None = None,
              publish_time: int | None = None) -> None:
        """One message; ``log_time`` / ``publish_time`` in ns since the epoch (now by default)."""
        self.write_bytes(topic, encode(record), log_time=log_time, publish_time=publish_time)

    def write_bytes(self, topic: str, data: bytes, *, log_time: int | None = None,
                    publish_time: int | None = None) -> None:
        """One message already encoded (used to carry a resumed run's history over unchanged)."""
        now = time.time_ns()
        log_time = now if log_time is None else log_time
        self._writer.add_message(channel_id=self._channels[topic], log_time=log_time, data=data,
                                 publish_time=log_time if publish_time is None else publish_time)

    def end_generation(self) -> None:
        """End the chunk and flush the file: everything written so far survives a kill."""
        self._writer.flush()

    def close(self) -> None:
        """Write the summary (index, statistics) and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()


__all__ = ["CHUNK_SIZE", "LOG_FORMAT_VERSION", "RunLogWriter", "SCHEMAS", "evaluation_record", "front_records",
           "generation_record", "run_record"]
