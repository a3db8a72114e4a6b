"""Reading ``run.mcap`` back: a frozen :class:`RunLog`, its text and JSON summaries, and resume state.

::

    log = read_run_log("runs/demo/run.mcap")
    print(format_replay(log))                 # one row per generation, then the front
    print(format_replay(log, generation=2))   # generation 2's front and statistics
    json.dumps(replay_json(log))
    publish_replay(log, "tcp/127.0.0.1:7447")  # the final front on the bus, as if the run had just ended

The file is read front to back (:func:`crystalbox.io.runlog.read_log`), which needs
neither the summary nor the footer: a killed run's log is read up to its last complete
record, and only generations whose ``/generation`` message was written count (the
evaluations of a generation in progress are dropped). Every CRC is checked; a damaged part
(and a record that does not rebuild) is :attr:`RunLog.damage`, shown by the summaries,
with the rest of the log read around it. :func:`resume_state` refuses a log damaged where
the records it needs are (``/run``, ``/worker``, ``/evaluation``, ``/generation``), naming
the last good generation; damage elsewhere (a trajectory, the final front) does not
stop a resume. ``analysis.mcap`` beside the log is read too when present. Nothing read is
unpickled or evaluated; laws are rebuilt with :func:`~crystalbox.expression.law_from_wire`
and the random state is checked.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crystalbox import ControlLaw, Evaluation, Problem, law_from_wire
from crystalbox.errors import CrystalboxError
from crystalbox.front import FrontMember
from crystalbox.io.bus import Bus
from crystalbox.io.protocol import FrontPublication, FrontReceipt, FrontSource, problem_from_wire, problem_hash
from crystalbox.io.runlog import (CorruptLogError, Damage, LoggedMessage, LogKind, RunLogError, analysis_log_path,
                                  read_log)
from crystalbox.records import number_from_json
from crystalbox.terminal import printable

from .evolution import EvolutionSnapshot, check_random_state, check_same_as, distinct_slots
from .publication import publish_front
from .front import FRONT_MEMBER
from .runlog import LOG_LIMITS, RECORD_LIMITS, evaluation_from_record, member_from_record, plain
from .settings import GPSettings

logger = logging.getLogger(__name__)

#: What a resume reads (the last generation, the cache) and carries over into the new log.
RESUME_TOPICS = frozenset({"/run", "/worker", "/evaluation", "/generation"})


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
    workers: int | None  # workers live when the generation was told (from /worker events); None in process
    workers_lost: int  # workers lost with work in flight during the generation


@dataclass(frozen=True, slots=True, kw_only=True)
class RunLog:
    """What a run log holds, up to its last complete generation."""

    path: Path
    run: Mapping[str, Any]  # the /run record as written
    generations: tuple[GenerationRow, ...]
    front: tuple[FrontMember, ...] | None  # /front (front.json's records); None if the run did not finish
    messages: tuple[LoggedMessage, ...]  # the complete messages, in file order
    truncated: bool  # the file ended before its footer (a killed run)
    trajectories: tuple[Mapping[str, Any], ...] = ()  # /trajectory records (msgpack, decoded)
    analysis: tuple[Mapping[str, Any], ...] = ()  # /analysis records of analysis.mcap beside the log, if any
    analysis_path: Path | None = None  # that file, if it was there
    analysis_version: int | None = None  # its format version (1 wrote some non-finite numbers as null)
    damage: tuple[Damage, ...] = ()  # damaged parts of the file, records that do not rebuild; in file order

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

    @property
    def config_toml(self) -> str | None:
        """The configuration's TOML text as the run was given it (None if it was not known)."""
        return self.run["config_toml"]


def _complete(messages: Sequence[LoggedMessage]) -> list[LoggedMessage]:
    """The messages up to the last /generation (or /front): a generation in progress is dropped."""
    last = max((i for i, m in enumerate(messages) if m.topic in ("/generation", "/front")), default=0)
    return list(messages[:last + 1])


def _row(record: Mapping[str, Any], evaluations: int, workers: int | None, lost: int) -> GenerationRow:
    where = f"/generation {record.get('generation')}"
    population = record["population"]
    front = tuple((str(population[i]["infix"]), tuple(number_from_json(c, where) for c in population[i]["costs"]))
                  for i in record["front"])
    return GenerationRow(
        generation=int(record["generation"]), evaluations=evaluations, asked=int(record["asked"]),
        cache_hits=int(record["cache_hits"]), evaluated=int(record["evaluated"]),
        penalised_unsent=int(record["penalised_unsent"]),
        best_first_cost=number_from_json(record["best_first_cost"], where),
        best_costs=tuple(number_from_json(c, where) for c in record["best_costs"]),
        front_size=int(record["front_size"]),
        seconds=float(record["seconds"]), front=front, workers=workers, workers_lost=lost)


def read_run_log(path: str | Path, *, analysis: bool = True) -> RunLog:
    """Read a run log, complete, cut short by a kill or damaged, and ``analysis.mcap`` beside it if present.

    A damaged part of the file (a chunk that fails its CRC, a broken record) and a record
    that does not rebuild (a malformed /generation or /front, say) are listed in
    :attr:`RunLog.damage`, and the rest is read: it is for :func:`resume_state` to refuse
    a log damaged where it reads, and for the summaries to show it.

    Raises
    ------
    CorruptLogError
        If the /run record is lost to damage (nothing identifies the run).
    RunLogError
        If the file is not MCAP, not a crystalbox run log, of another format version, or
        has no /run message first; for ``analysis.mcap`` also if a message is malformed.
    OSError
        If the file cannot be opened.
    """
    path = Path(path)
    contents = read_log(path, LogKind.RUN, damaged_ok=True)
    messages = list(contents.messages)
    if not messages or messages[0].topic != "/run":
        first = contents.damage[0] if contents.damage else None
        if first is not None and (not messages or first.offset < messages[0].offset):
            raise CorruptLogError(f"{path} is corrupt at {first.describe()}: its /run record, which says what "
                                  f"the run was, is lost"[:600])
        raise RunLogError(f"{path}: the first message must be /run")
    messages = _complete(messages)
    counts: dict[int, int] = {}
    rows = []
    front = None
    live: set[str] = set()
    seen_workers = False
    lost = 0
    unreadable: list[tuple[LoggedMessage, str]] = []
    for message in messages:
        record = message.record
        try:
            if message.topic == "/evaluation":
                counts[int(record["generation"])] = counts.get(int(record["generation"]), 0) + 1
            elif message.topic == "/worker":
                seen_workers = True
                if record["kind"] == "join":
                    live.add(str(record["worker"]))
                elif record["kind"] in ("leave", "lost"):
                    live.discard(str(record["worker"]))
                    lost += record["kind"] == "lost"
            elif message.topic == "/generation":
                workers = record.get("workers")
                if workers is None and seen_workers:
                    workers = len(live)
                rows.append(_row(record, counts.get(int(record["generation"]), 0),
                                 None if workers is None else int(workers), lost))
                lost = 0
            elif message.topic == "/front":
                if not isinstance(record["front"], list):
                    raise TypeError("front must be an array")
                front = tuple(FRONT_MEMBER.from_record(member, f"/front[{i}]", limits=RECORD_LIMITS)
                              for i, member in enumerate(record["front"]))
        except (KeyError, IndexError, TypeError, ValueError) as error:
            unreadable.append((message, f"a {message.topic} record that does not rebuild: {error!r}"[:300]))
    damage = list(contents.damage)
    if unreadable:
        dropped = {id(message) for message, _ in unreadable}
        messages = [message for message in messages if id(message) not in dropped]
        damage += [Damage(offset=message.offset, chunk=message.chunk, reason=reason, topics=frozenset({message.topic}),
                          lost=1, before=0, resumed_at=next((m.offset for m in messages if m.offset > message.offset),
                                                            None)) for message, reason in unreadable]
        for message, reason in unreadable:
            logger.warning("%s is corrupt at byte %d: %s", path, message.offset, reason)
    # ``before`` counts the messages kept, of records before the damage.
    offsets = [message.offset for message in messages]
    damage = sorted((dataclasses.replace(d, before=bisect.bisect_left(offsets, d.offset)) for d in damage),
                    key=lambda d: d.offset)
    found = analysis_log_path(path)
    records: tuple[Mapping[str, Any], ...] = ()
    version = None
    if analysis and found.exists() and found.resolve() != path.resolve():
        # The analysis service's schema is its own (analysis/log.py): the reader checks the
        # records against the one stored in the file.
        beside = read_log(found, LogKind.ANALYSIS, topics=("/analysis",))
        records, version = tuple(beside.records("/analysis")), beside.version
    return RunLog(path=path, run=messages[0].record, generations=tuple(rows), front=front,
                  messages=tuple(messages), truncated=contents.truncated,
                  trajectories=tuple(m.record for m in messages if m.topic == "/trajectory"),
                  analysis=records, analysis_path=found if analysis and found.exists() else None,
                  analysis_version=version, damage=tuple(damage))


# ----------------------------------------------------------------------------- summaries


def _cost(value: float) -> str:
    return f"{value:.6g}"


def _front_lost(log: RunLog) -> bool:
    return log.front is None and any(d.loses({"/front"}) for d in log.damage)


def _generations_around(log: RunLog, damage: Damage) -> tuple[list[int], list[int]]:
    """The complete generations of the log before ``damage`` and after it."""
    numbers = [(i, int(m.record["generation"])) for i, m in enumerate(log.messages) if m.topic == "/generation"]
    return [g for i, g in numbers if i < damage.before], [g for i, g in numbers if i >= damage.before]


def _damage_line(log: RunLog, damage: Damage) -> str:
    """What is damaged and what it sits between, in the log's terms."""
    before, after = _generations_around(log, damage)
    between = (f"after generation {before[-1]}" if before else "before generation 0") + (
        f", before generation {after[0]}" if after else "")
    return f"{damage.describe()} ({between})"


def _critical(record: Mapping[str, Any], version: int | None) -> str:
    """``k = 0.25 (full system 0.26): fold, phase_locked → drifting`` of a critical value.

    Written by the analysis service: read leniently (``predicted`` and ``full_system`` since
    the analysis locates thresholds on the full system; ``value`` and ``meaning`` before).
    """
    def number(key: str, *fallbacks: str) -> str:
        raw = record.get(key)
        for other in fallbacks:
            raw = record.get(other) if raw is None else raw
        try:
            return _cost(number_from_json(raw, "critical value", legacy_null=version == 1))
        except ValueError:
            return "?"

    parameter = printable(record.get("parameter", record.get("kind", "?")))
    if "predicted" not in record:
        return f"{parameter} = {number('value', 'param')}: {printable(record.get('meaning', ''))}"
    what = f"{printable(record.get('kind', ''))}, {printable(record.get('below', ''))} → " \
           f"{printable(record.get('above', ''))}"
    return f"{parameter} = {number('predicted')} (full system {number('full_system')}): {what}"


#: A law's text is shown whole up to this many characters (the codec's byte limit is 64 KiB).
_LAW_CHARS = 100_000


def _law(value: object) -> str:
    """A law's text read from the file, safe to print."""
    return printable(value, max_chars=_LAW_CHARS)


def format_replay(log: RunLog, generation: int | None = None) -> str:
    """A plain-text summary: one row per generation and the final front, or one generation's front.

    A log file is untrusted input, like a peer's message: every text read from it (the run
    id, the problem's name, laws, paths, the analysis records) goes through
    :func:`crystalbox.terminal.printable`, so no escape sequence or line break from the
    file reaches the terminal.

    Raises
    ------
    ValueError
        If ``generation`` is not in the log.
    """
    header = (f"run {printable(log.run_id)}: {printable(log.run['problem_name'])}, seed {log.seed}, "
              f"{len(log.generations)} complete generation(s)"
              + (", cut short" if log.truncated else "") + (", corrupt" if log.damage else "")
              + ("" if log.front is not None else ", not finished" if not _front_lost(log) else ", final front lost"))
    for damage in log.damage:
        header += f"\ndamaged: {printable(_damage_line(log, damage))}"
    if log.run.get("resumed_from"):
        header += f"\nresumed from {printable(log.run['resumed_from']['path'])} after generation " \
                  f"{printable(log.run['resumed_from']['generation'])}"
    if generation is not None:
        rows = [row for row in log.generations if row.generation == generation]
        if not rows:
            raise ValueError(f"generation {generation} is not in the log "
                             f"(it has {[row.generation for row in log.generations]})")
        row = rows[0]
        lines = [header, f"generation {row.generation}: {row.asked} asked, {row.evaluated} evaluated, "
                         f"{row.cache_hits} cache hits, best costs {', '.join(map(_cost, row.best_costs))}, "
                         f"front {row.front_size}", "costs  law"]
        lines += [f"{', '.join(map(_cost, costs))}  {_law(infix)}" for infix, costs in row.front]
        return "\n".join(lines) + "\n"
    table = [("generation", "evaluations", "evaluated", "cache hits", "best Γ1", "front", "workers", "seconds")]
    table += [(str(r.generation), str(r.evaluations), str(r.evaluated), str(r.cache_hits), _cost(r.best_first_cost),
               str(r.front_size), "-" if r.workers is None else str(r.workers) + (
                   f" ({r.workers_lost} lost)" if r.workers_lost else ""), f"{r.seconds:.2f}")
              for r in log.generations]
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    lines = [header] + ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in table]
    if log.front is not None:
        lines.append("final front:")
        lines += [f"  {', '.join(map(_cost, m.costs))}  {_law(m.infix)}" for m in log.front]
    if log.trajectories:
        first = log.trajectories[0]
        lines.append(f"trajectories of {len(log.trajectories)} front law(s), {printable(first['points'])} of "
                     f"{printable(first['samples'])} samples each (/trajectory)")
    if log.analysis_path is not None:
        lines.append(f"analysis ({printable(log.analysis_path)}): {len(log.analysis)} law(s)")
        for record in log.analysis:
            simplified = (record.get("simplified") or {}).get("infix")
            critical = "; ".join(_critical(c, log.analysis_version) for c in record.get("critical_values") or ())
            lines.append(f"  [{printable(record['status'])}] {_law(record['law']['infix'])}"
                         + (f" = {_law(simplified)}" if simplified else "") + (f"; {critical}" if critical else "")
                         + (f"; report {printable(record['report'])}" if record.get("report") else ""))
    return "\n".join(lines) + "\n"


def replay_json(log: RunLog) -> dict:
    """The summary as JSON data: run identity, per-generation table, totals and the final front."""
    return {
        "path": str(log.path), "run_id": log.run_id, "problem_name": log.run["problem_name"],
        "problem_hash": log.run["problem_hash"], "seed": log.seed, "resumed_from": log.run["resumed_from"],
        "truncated": log.truncated, "finished": log.front is not None, "corrupt": bool(log.damage),
        "damage": [{"offset": d.offset, "chunk": d.chunk, "reason": d.reason,
                    "topics": None if d.topics is None else sorted(d.topics), "lost": d.lost,
                    "resumed_at": d.resumed_at} for d in log.damage],
        "generations": [{"generation": r.generation, "evaluations": r.evaluations, "asked": r.asked,
                         "evaluated": r.evaluated, "cache_hits": r.cache_hits,
                         "penalised_unsent": r.penalised_unsent,
                         "best_first_cost": r.best_first_cost, "best_costs": list(r.best_costs),
                         "front_size": r.front_size, "workers": r.workers, "workers_lost": r.workers_lost,
                         "seconds": r.seconds} for r in log.generations],
        "evaluations": log.evaluations, "cache_hits": log.cache_hits,
        "front": None if log.front is None else [FRONT_MEMBER.to_record(m) for m in log.front],
        "trajectories": [{"index": t["index"], "law": t["law"], "status": t["status"], "points": t["points"],
                          "samples": t["samples"]} for t in log.trajectories],
        "analysis_path": None if log.analysis_path is None else str(log.analysis_path),
        "analysis": [dict(record) for record in log.analysis],
    }


# ------------------------------------------------------------------------------ publish


def front_publication(log: RunLog, source: FrontSource = FrontSource.REPLAY) -> FrontPublication:
    """The final front of a finished log as a :class:`FrontPublication` (its laws validated).

    Raises
    ------
    RunLogError
        If the run did not finish (no /front) or its records do not rebuild.
    """
    if log.front is None:
        if _front_lost(log):
            damage = next(d for d in log.damage if d.loses({"/front"}))
            raise CorruptLogError(f"{log.path} is corrupt at {damage.describe()}: its final front is lost "
                                  f"(`crystalbox run --resume {log.path}` computes it again)"[:600])
        raise RunLogError(f"{log.path}: the run did not finish, there is no final front to publish "
                          f"(resume it with `crystalbox run --resume {log.path}`)")
    try:
        problem = problem_from_wire(log.settings["search_problem"])
        laws = [(m.control_law(problem.primitives, LOG_LIMITS), m.costs, m.flags) for m in log.front]
    except (CrystalboxError, KeyError, TypeError, ValueError) as error:
        raise RunLogError(f"{log.path}: cannot rebuild the front: {error}"[:300]) from None
    if problem_hash(problem) != log.run["problem_hash"]:
        raise RunLogError(f"{log.path}: the logged problem does not hash to the logged problem_hash")
    generation = log.generations[-1].generation if log.generations else -1
    return FrontPublication.of(run_id=log.run_id, problem=problem, generation=generation, source=source,
                               laws=laws, run_log=str(Path(log.path).resolve()))


def publish_replay(log: RunLog, connect: str, *, namespace: str = "", timeout: float = 5.0,
                   connect_timeout: float = 30.0) -> tuple[FrontReceipt, ...]:
    """Re-publish a log's final front on the bus (``crystalbox replay --publish --connect``).

    Opens a client session of the router at ``connect`` (waiting up to ``connect_timeout``
    seconds for it), pushes the front as if the run had just ended (``source = replay``)
    and returns the receipts of the receivers (the analysis service) that took it, waiting
    up to ``timeout`` seconds for them.

    Raises
    ------
    RunLogError
        As :func:`front_publication`.
    crystalbox.io.bus.BusConnectError
        If no session of the router opens within ``connect_timeout``.
    """
    publication = front_publication(log)
    give_up = threading.Event()
    timer = threading.Timer(connect_timeout, give_up.set)
    timer.daemon = True
    timer.start()
    try:
        bus = Bus.client(connect, give_up=give_up)
    finally:
        timer.cancel()
    with bus:
        return publish_front(bus, publication, namespace=namespace, timeout=timeout)


# ------------------------------------------------------------------------------ resume


@dataclass(frozen=True, slots=True, kw_only=True)
class ResumeState:
    """What a resumed run needs: the evolution's snapshot, the fresh evaluations, the history to carry over."""

    run_id: str
    generation: int  # the last complete generation
    snapshot: EvolutionSnapshot
    evaluations: tuple[tuple[ControlLaw, Evaluation], ...]  # (law as sent, evaluation), cache misses in order
    history: tuple[LoggedMessage, ...]  # /worker, /evaluation and /generation messages up to ``generation``


def resume_state(log: RunLog, problem: Problem, gp_settings: GPSettings) -> ResumeState:
    """The state after the log's last complete generation, checked against ``problem`` and ``gp_settings``.

    Damage where no record a resume reads was (:data:`RESUME_TOPICS`: a trajectory, the
    final front, an index) does not matter; damage where one was, or may have been, does.

    Raises
    ------
    CorruptLogError
        If the log is damaged where a resume reads: naming the file, the byte offset and
        chunk, the last good generation before it and the generations after it, and how
        to resume from the last good one all the same (a copy of the file cut before it).
    RunLogError
        If the log has no complete generation, was written for another problem, or holds invalid data.
    """
    check_resumable(log)
    check_same_run(log, problem, gp_settings)
    generations = [m for m in log.messages if m.topic == "/generation"]
    if not generations:
        raise RunLogError(f"{log.path} holds no complete generation: start the run afresh")
    last = generations[-1].record
    try:
        population = tuple(member_from_record(member, problem, f"/generation {last['generation']}.population[{i}]")
                           for i, member in enumerate(last["population"]))
        state = last["evolution"]
        # Logs written before same_as knew only separate individuals.
        same_as = check_same_as(state.get("same_as", distinct_slots(len(population))), population)
        if "same_as" not in state and not state["done"] and int(state["next_generation"]) >= 2:
            logger.warning("%s was written before logs kept which population slots hold one individual: the "
                           "resumed run may order individuals of equal costs otherwise than the uninterrupted one "
                           "would have, and end with another front", log.path)
        snapshot = EvolutionSnapshot(generation=int(state["next_generation"]), done=bool(state["done"]),
                                     stopped_early=bool(state["stopped_early"]),
                                     random_state=check_random_state(state["random_state"]), population=population,
                                     same_as=same_as)
        evaluations = []
        for message in log.messages:
            if message.topic == "/evaluation" and not message.record["cache_hit"]:
                sent = law_from_wire(message.record["tree"], problem.primitives, LOG_LIMITS)
                evaluations.append((sent, evaluation_from_record(sent, message.record, "/evaluation")))
    except (CrystalboxError, KeyError, IndexError, TypeError, ValueError) as error:
        if isinstance(error, RunLogError):
            raise
        raise RunLogError(f"{log.path}: cannot resume from it: {error!r}"[:300]) from None
    history = tuple(m for m in log.messages if m.topic in RESUME_TOPICS - {"/run"})
    return ResumeState(run_id=log.run_id, generation=int(last["generation"]), snapshot=snapshot,
                       evaluations=tuple(evaluations), history=history)


def check_same_run(log: RunLog, problem: Problem, gp_settings: GPSettings) -> None:
    """Refuse to continue ``log`` with another problem or other ``[gp]`` settings (overrides included).

    Both a resume (:func:`resume_state`) and a restart of a log with no complete
    generation need it: either way the run must be the logged one.

    Raises
    ------
    RunLogError
        Naming the problem hashes, or the ``[gp]`` settings that differ.
    """
    logged_hash = str(log.run["problem_hash"])
    if logged_hash != problem_hash(problem):
        raise RunLogError(f"{log.path} was written for problem {printable(logged_hash[:12])}, "
                          f"not this one ({problem_hash(problem)[:12]}): resume with the same configuration")
    logged_gp, gp = log.settings.get("gp"), plain(gp_settings)
    if logged_gp != gp:
        changed = sorted(k for k in gp if not isinstance(logged_gp, dict) or logged_gp.get(k) != gp[k])
        raise RunLogError(f"{log.path} was written with other [gp] settings ({', '.join(changed)}): "
                          f"resume with the same configuration and overrides")


def check_resumable(log: RunLog) -> None:
    """Refuse a log damaged where a resume reads (:data:`RESUME_TOPICS`), as :func:`resume_state` does.

    Also for a log with no complete generation, before a run starts again from its
    configuration: the damage may have held generations.

    Raises
    ------
    CorruptLogError
        As :func:`resume_state`.
    """
    for damage in log.damage:
        if damage.loses(RESUME_TOPICS):
            raise CorruptLogError(_refusal(log, damage))


def _refusal(log: RunLog, damage: Damage) -> str:
    """Why a damaged log is not resumed, and what can be done."""
    before, after = _generations_around(log, damage)
    held = ("records of unknown channels, which may be what a resume reads" if damage.topics is None else
            f"{'' if damage.lost is None else f'{damage.lost} '}records of {', '.join(sorted(damage.topics))}, "
            f"which a resume reads")
    good = f"the last good generation is {before[-1]}" if before else "no generation before it is complete"
    later = f", and generation(s) {after[0]}..{after[-1]} follow the damage" if after else ""
    cut = Path(log.path).with_name(Path(log.path).stem + f"-cut-{damage.offset}.mcap")
    instead = f"resume from generation {before[-1]}" if before else "start afresh from its configuration"
    return (f"{log.path} is corrupt at {damage.where}: {damage.reason}; it held {held}, so the log is not "
            f"resumed: {good}{later}. To {instead} all the same, resume from a copy cut before the damage: "
            f"head -c {damage.offset} {log.path} > {cut}")


__all__ = ["CorruptLogError", "GenerationRow", "LoggedMessage", "RESUME_TOPICS", "ResumeState", "RunLog", "RunLogError",
           "check_resumable", "check_same_run", "format_replay",
           "front_publication", "publish_replay", "read_run_log", "replay_json", "resume_state"]
