"""Reading ``run.mcap`` back: a frozen :class:`RunLog`, its text and JSON summaries, and resume state.

::

    log = read_run_log("runs/demo/run.mcap")
    print(format_replay(log))                 # one row per generation, then the front
    print(format_replay(log, generation=2))   # generation 2's front and statistics
    json.dumps(replay_json(log))

The file is read front to back with MCAP's non-seeking reader, which needs neither the
summary nor the footer: a killed run's log is read up to its last complete record, and
only generations whose ``/generation`` message was written count (the evaluations of a
generation in progress are dropped). Nothing read is unpickled or evaluated; laws are
rebuilt with :func:`~crystalbox.expression.law_from_wire` and the random state is checked.
"""

from __future__ import annotations

import json
import logging
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from crystalbox import ControlLaw, Evaluation, GPSettings, Problem, law_from_wire
from crystalbox.errors import CrystalboxError
from crystalbox.protocol import problem_hash

from .evolution import EvolutionSnapshot, check_random_state
from .runlog import LOG_LIMITS, SCHEMAS, evaluation_from_fields, from_number, member_from_record, plain

logger = logging.getLogger(__name__)


class RunLogError(CrystalboxError):
    """A run log cannot be read: not MCAP, no /run message, or a record that breaks its schema."""


@dataclass(frozen=True, slots=True, kw_only=True)
class LoggedMessage:
    """One message as stored: channel, decoded JSON, the bytes, log and publish time (ns)."""

    topic: str
    record: Mapping[str, Any]
    data: bytes
    log_time: int
    publish_time: int


@dataclass(frozen=True, slots=True, kw_only=True)
class GenerationRow:
    """One complete generation of the log."""

    generation: int
    evaluations: int  # /evaluation messages (candidates asked for, cache hits included)
    asked: int
    cache_hits: int
    evaluated: int  # fresh evaluations
    penalised_unsent: int
    best_first_cost: float
    best_costs: tuple[float, ...]
    front_size: int
    seconds: float
    front: tuple[tuple[str, tuple[float, ...]], ...]  # (infix, costs) of the generation's front


@dataclass(frozen=True, slots=True, kw_only=True)
class RunLog:
    """What a run log holds, up to its last complete generation."""

    path: Path
    run: Mapping[str, Any]  # the /run record as written
    generations: tuple[GenerationRow, ...]
    front: tuple[Mapping[str, Any], ...] | None  # /front (front.json's records); None if the run did not finish
    messages: tuple[LoggedMessage, ...]  # the complete messages, in file order
    truncated: bool  # the file ended before its footer (a killed run)

    @property
    def run_id(self) -> str:
        return str(self.run["run_id"])

    @property
    def seed(self) -> int:
        return int(self.run["seed"])

    @property
    def settings(self) -> Mapping[str, Any]:
        return self.run["settings"]

    @property
    def evaluations(self) -> int:
        return sum(row.evaluated for row in self.generations)

    @property
    def cache_hits(self) -> int:
        return sum(row.cache_hits for row in self.generations)


def _check(record: object, topic: str) -> Mapping[str, Any]:
    if not isinstance(record, dict):
        raise RunLogError(f"{topic}: a message must be a JSON object")
    missing = [key for key in SCHEMAS[topic]["required"] if key not in record]
    if missing:
        raise RunLogError(f"{topic}: message lacks {', '.join(missing)}")
    return record


def _messages(path: Path) -> tuple[list[LoggedMessage], bool]:
    """Every readable message of the file in order, and whether the file was cut short."""
    messages: list[LoggedMessage] = []
    truncated = False
    with open(path, "rb") as stream:
        reader = NonSeekingReader(stream)
        try:
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                if channel.topic not in SCHEMAS:
                    continue  # a channel of a later format version: not ours to judge
                try:
                    record = json.loads(message.data)
                except (UnicodeDecodeError, json.JSONDecodeError) as error:
                    raise RunLogError(f"{path}: {channel.topic} message is not JSON: {error}") from None
                messages.append(LoggedMessage(topic=channel.topic, record=_check(record, channel.topic),
                                              data=bytes(message.data), log_time=message.log_time,
                                              publish_time=message.publish_time))
        except McapError as error:  # end of file mid-record, or no footer: a killed run
            if not messages:
                raise RunLogError(f"{path} is not a readable run log: {error}") from None
            truncated = True
        except (struct.error, zstandard.ZstdError, ValueError) as error:
            if not messages:
                raise RunLogError(f"{path} is not a readable run log: {error}") from None
            logger.warning("%s: unreadable tail (%s); reading what precedes it", path, error)
            truncated = True
    return messages, truncated


def _complete(messages: Sequence[LoggedMessage]) -> list[LoggedMessage]:
    """The messages up to the last /generation (or /front): a generation in progress is dropped."""
    last = max((i for i, m in enumerate(messages) if m.topic in ("/generation", "/front")), default=0)
    return list(messages[:last + 1])


def _row(record: Mapping[str, Any], evaluations: int) -> GenerationRow:
    where = f"/generation {record.get('generation')}"
    population = record["population"]
    front = tuple((str(population[i]["infix"]), tuple(from_number(c, where) for c in population[i]["costs"]))
                  for i in record["front"])
    return GenerationRow(
        generation=int(record["generation"]), evaluations=evaluations, asked=int(record["asked"]),
        cache_hits=int(record["cache_hits"]), evaluated=int(record["evaluated"]),
        penalised_unsent=int(record["penalised_unsent"]),
        best_first_cost=from_number(record["best_first_cost"], where),
        best_costs=tuple(from_number(c, where) for c in record["best_costs"]), front_size=int(record["front_size"]),
        seconds=float(record["seconds"]), front=front)


def read_run_log(path: str | Path) -> RunLog:
    """Read a run log, complete or cut short by a kill.

    Raises
    ------
    RunLogError
        If the file is not an MCAP run log, has no /run message first, or a message lacks a required key.
    OSError
        If the file cannot be opened.
    """
    path = Path(path)
    messages, truncated = _messages(path)
    if not messages or messages[0].topic != "/run":
        raise RunLogError(f"{path}: the first message must be /run")
    messages = _complete(messages)
    counts: dict[int, int] = {}
    rows = []
    front = None
    try:
        for message in messages:
            if message.topic == "/evaluation":
                counts[int(message.record["generation"])] = counts.get(int(message.record["generation"]), 0) + 1
            elif message.topic == "/generation":
                rows.append(_row(message.record, counts.get(int(message.record["generation"]), 0)))
            elif message.topic == "/front":
                front = tuple(message.record["front"])
    except (KeyError, IndexError, TypeError, ValueError) as error:
        raise RunLogError(f"{path}: malformed message: {error!r}"[:300]) from None
    return RunLog(path=path, run=messages[0].record, generations=tuple(rows), front=front,
                  messages=tuple(messages), truncated=truncated)


# ----------------------------------------------------------------------------- summaries


def _cost(value: float) -> str:
    return f"{value:.6g}"


def format_replay(log: RunLog, generation: int | None = None) -> str:
    """A plain-text summary: one row per generation and the final front, or one generation's front.

    Raises
    ------
    ValueError
        If ``generation`` is not in the log.
    """
    header = (f"run {log.run_id}: {log.run['problem_name']}, seed {log.seed}, "
              f"{len(log.generations)} complete generation(s)"
              + (", cut short" if log.truncated else "") + ("" if log.front is not None else ", not finished"))
    if log.run.get("resumed_from"):
        header += f"\nresumed from {log.run['resumed_from']['path']} after generation " \
                  f"{log.run['resumed_from']['generation']}"
    if generation is not None:
        rows = [row for row in log.generations if row.generation == generation]
        if not rows:
            raise ValueError(f"generation {generation} is not in the log "
                             f"(it has {[row.generation for row in log.generations]})")
        row = rows[0]
        lines = [header, f"generation {row.generation}: {row.asked} asked, {row.evaluated} evaluated, "
                         f"{row.cache_hits} cache hits, best costs {', '.join(map(_cost, row.best_costs))}, "
                         f"front {row.front_size}", "costs  law"]
        lines += [f"{', '.join(map(_cost, costs))}  {infix}" for infix, costs in row.front]
        return "\n".join(lines) + "\n"
    table = [("generation", "evaluations", "evaluated", "cache hits", "best Γ1", "front", "seconds")]
    table += [(str(r.generation), str(r.evaluations), str(r.evaluated), str(r.cache_hits), _cost(r.best_first_cost),
               str(r.front_size), f"{r.seconds:.2f}") for r in log.generations]
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    lines = [header] + ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in table]
    if log.front is not None:
        lines.append("final front:")
        lines += [f"  {', '.join(map(_cost, (from_number(c, 'front') for c in m['costs'])))}  {m['law']}"
                  for m in log.front]
    return "\n".join(lines) + "\n"


def replay_json(log: RunLog) -> dict:
    """The summary as JSON data: run identity, per-generation table, totals and the final front."""
    return {
        "path": str(log.path), "run_id": log.run_id, "problem_name": log.run["problem_name"],
        "problem_hash": log.run["problem_hash"], "seed": log.seed, "resumed_from": log.run["resumed_from"],
        "truncated": log.truncated, "finished": log.front is not None,
        "generations": [{"generation": r.generation, "evaluations": r.evaluations, "asked": r.asked,
                         "evaluated": r.evaluated, "cache_hits": r.cache_hits,
                         "penalised_unsent": r.penalised_unsent,
                         "best_first_cost": r.best_first_cost, "best_costs": list(r.best_costs),
                         "front_size": r.front_size, "seconds": r.seconds} for r in log.generations],
        "evaluations": log.evaluations, "cache_hits": log.cache_hits,
        "front": None if log.front is None else list(log.front),
    }


# ------------------------------------------------------------------------------ resume


@dataclass(frozen=True, slots=True, kw_only=True)
class ResumeState:
    """What a resumed run needs: the evolution's snapshot, the fresh evaluations, the history to carry over."""

    run_id: str
    generation: int  # the last complete generation
    snapshot: EvolutionSnapshot
    evaluations: tuple[tuple[ControlLaw, Evaluation], ...]  # (law as sent, evaluation), cache misses in order
    history: tuple[LoggedMessage, ...]  # /evaluation and /generation messages up to ``generation``


def resume_state(log: RunLog, problem: Problem, gp_settings: GPSettings) -> ResumeState:
    """The state after the log's last complete generation, checked against ``problem`` and ``gp_settings``.

    Raises
    ------
    RunLogError
        If the log has no complete generation, was written for another problem, or holds invalid data.
    """
    if log.run["problem_hash"] != problem_hash(problem):
        raise RunLogError(f"{log.path} was written for problem {log.run['problem_hash'][:12]}, "
                          f"not this one ({problem_hash(problem)[:12]}): resume with the same configuration")
    logged_gp, gp = log.settings.get("gp"), plain(gp_settings)
    if logged_gp != gp:
        changed = sorted(k for k in gp if not isinstance(logged_gp, dict) or logged_gp.get(k) != gp[k])
        raise RunLogError(f"{log.path} was written with other [gp] settings ({', '.join(changed)}): "
                          f"resume with the same configuration and overrides")
    generations = [m for m in log.messages if m.topic == "/generation"]
    if not generations:
        raise RunLogError(f"{log.path} holds no complete generation: start the run afresh")
    last = generations[-1].record
    try:
        population = tuple(member_from_record(member, problem, f"/generation {last['generation']}.population[{i}]")
                           for i, member in enumerate(last["population"]))
        state = last["evolution"]
        snapshot = EvolutionSnapshot(generation=int(state["next_generation"]), done=bool(state["done"]),
                                     stopped_early=bool(state["stopped_early"]),
                                     random_state=check_random_state(state["random_state"]), population=population)
        evaluations = []
        for message in log.messages:
            if message.topic == "/evaluation" and not message.record["cache_hit"]:
                sent = law_from_wire(message.record["tree"], problem.primitives, LOG_LIMITS)
                evaluations.append((sent, evaluation_from_fields(sent, message.record, "/evaluation")))
    except (CrystalboxError, KeyError, IndexError, TypeError, ValueError) as error:
        if isinstance(error, RunLogError):
            raise
        raise RunLogError(f"{log.path}: cannot resume from it: {error!r}"[:300]) from None
    history = tuple(m for m in log.messages if m.topic in ("/evaluation", "/generation"))
    return ResumeState(run_id=log.run_id, generation=int(last["generation"]), snapshot=snapshot,
                       evaluations=tuple(evaluations), history=history)


__all__ = ["GenerationRow", "LoggedMessage", "ResumeState", "RunLog", "RunLogError", "format_replay",
           "read_run_log", "replay_json", "resume_state"]
