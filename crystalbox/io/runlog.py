"""The MCAP logs of crystalbox: channel schemas, a small channel writer and the stream reader.

Two kinds of file share this module, so that the coordinator and the analysis service
(which never import each other) write and read the same format::

    run.mcap       the coordinator's log of one run   (/run, /evaluation, /generation,
                   /worker, /trajectory, /trajectory/preview, /front)
    analysis.mcap  beside it, the analysis service's  (/analysis)

An MCAP file cannot be appended to once it is finished, so the analysis of a run goes to
a file of its own, :func:`analysis_log_path` of the run log. Writing one::

    with AnalysisLogWriter(analysis_log_path(run_mcap), run_id=run_id, run_log=run_mcap) as log:
        log.write("/analysis", record)        # one record per analysed law

Every channel has a JSON Schema (:data:`CHANNELS`, stored in the file); messages are JSON
(what people look at, Foxglove reads it) or msgpack (bulky arrays: trajectories, with a
downsampled JSON preview channel beside). Files are chunked (zstd, ~512 KiB) and indexed;
the header names the log kind and the format version (``library = "crystalbox run log 1"``),
which the reader checks. :func:`read_log` reads front to back with MCAP's stream reader,
so a file cut short by a kill is read up to its last complete record. Nothing read is
unpickled or evaluated: JSON through :mod:`json`, msgpack with bounded containers and no
extension types.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import re
import struct
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import IO, Any

import msgpack
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Header, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from ..errors import CrystalboxError

logger = logging.getLogger(__name__)

LOG_FORMAT_VERSION = 1
CHUNK_SIZE = 512 * 1024
PROFILE = "crystalbox"
ANALYSIS_LOG_NAME = "analysis.mcap"
MAX_MSGPACK_BYTES = 256 * 1024 * 1024  # a /trajectory message is a few hundred KiB; bounds a corrupt length


class RunLogError(CrystalboxError):
    """A log cannot be read: not MCAP, not a crystalbox log, another format version, or a malformed record."""


class LogKind(enum.StrEnum):
    """Which service wrote a log; it is in the MCAP header's ``library`` field."""

    RUN = "run"
    ANALYSIS = "analysis"


class Encoding(enum.StrEnum):
    """MCAP message encodings used here (both in MCAP's registry of well-known encodings)."""

    JSON = "json"
    MSGPACK = "msgpack"


# ----------------------------------------------------------------------------- schemas

NUMBER = {"type": ["number", "string"], "description": "a float; in JSON non-finite as \"nan\", \"inf\", \"-inf\""}
NUMBERS = {"type": "array", "items": NUMBER}
TREE = {"type": "object", "required": ["tokens", "constants"],
        "properties": {"tokens": {"type": "array", "items": {"type": ["string", "number"]}},
                       "constants": {"type": "object", "additionalProperties": {"type": "number"}}}}
_LAW = {"type": "object", "required": ["tree", "infix"],
        "properties": {"tree": TREE, "infix": {"type": "string"}}}
_EVALUATION_FIELDS = {
    "constants": {"type": "object", "additionalProperties": {"type": "number"}},
    "costs": NUMBERS, "omega": NUMBERS, "amplitude": NUMBERS,
    "flags": {"type": "array", "items": {"type": "string"}},
    "penalty": {"type": ["string", "null"]}, "penalty_message": {"type": ["string", "null"]},
    "steps": {"type": "integer"}, "rhs_calls": {"type": "integer"},
}
_MEMBER = {"type": "object", "required": ["infix", "tree", "costs", "evaluation"],
           "properties": {"infix": {"type": "string"}, "tree": TREE, "costs": NUMBERS,
                          "evaluation": {"type": ["object", "null"], "properties": _EVALUATION_FIELDS}}}
_COMPLEX = {"type": "array", "items": NUMBER, "minItems": 2, "maxItems": 2, "description": "[real, imaginary]"}
_TRAJECTORY_FIELDS = {
    "run_id": {"type": "string"}, "index": {"type": "integer", "description": "position in the final front"},
    "law": {"type": "string", "description": "infix"}, "tree": TREE,
    "status": {"type": "string", "description": "crystalbox.IntegrationStatus code"},
    "message": {"type": "string"}, "samples": {"type": "integer", "description": "samples of the simulation"},
    "points": {"type": "integer", "description": "samples kept here"},
    "t": NUMBERS,
    "x": {"type": "array", "items": NUMBERS, "description": "one array per oscillator"},
    "xdot": {"type": "array", "items": NUMBERS, "description": "one array per oscillator"},
    "r": {**NUMBERS, "description": "Kuramoto order parameter, computed on all samples, then subsampled"},
}
_TRAJECTORY_REQUIRED = ["run_id", "index", "law", "tree", "status", "samples", "points", "t", "x", "xdot", "r"]
# analysis.branches.ContinuationResult.to_json(): the keys the continuation engine fixes as a contract.
# It writes non-finite numbers as null.
_NUM = {"type": ["number", "string", "null"], "description": "a float; non-finite as null (or as in NUMBER)"}
_NUMS = {"type": "array", "items": _NUM}
_CONTINUATION = {
    "type": "object", "required": ["parameter", "branches", "special_points"],
    "properties": {
        "parameter": {"type": "string"}, "bounds": _NUMS,
        "state_names": {"type": "array", "items": {"type": "string"}},
        "fixed": {"type": "object", "additionalProperties": _NUM}, "engine": {"type": "string"},
        "branches": {"type": "array", "items": {
            "type": "object", "required": ["param", "states", "stable"],
            "properties": {"param": _NUMS, "states": {"type": "array", "items": _NUMS},
                           "stable": {"type": "array", "items": {"type": "boolean"}},
                           "unstable_count": {"type": "array", "items": {"type": "integer"}},
                           "ends": {"type": "array", "items": {"type": "string"}}}}},
        "special_points": {"type": "array", "items": {
            "type": "object", "required": ["kind", "param", "state", "located"],
            "properties": {"kind": {"enum": ["fold", "hopf", "branch", "endpoint"]}, "param": _NUM,
                           "state": _NUMS, "located": {"type": "boolean"}, "bracket": _NUMS,
                           "residual": _NUM, "branch": {"type": "integer"}, "meaning": {"type": "string"},
                           "end_reason": {"type": ["string", "null"]}, "engine": {"type": "string"}}}},
    },
}

_SCHEMAS: dict[str, dict] = {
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
                       "tree": TREE, "infix": {"type": "string"}, "cache_hit": {"type": "boolean"},
                       **_EVALUATION_FIELDS},
    },
    "/generation": {
        "title": "crystalbox.Generation", "type": "object",
        "required": ["generation", "asked", "cache_hits", "evaluated", "penalised_unsent", "best_first_cost",
                     "best_costs", "front_size", "seconds", "population", "front", "evolution"],
        "properties": {
            "generation": {"type": "integer"}, "asked": {"type": "integer"}, "cache_hits": {"type": "integer"},
            "evaluated": {"type": "integer"}, "penalised_unsent": {"type": "integer"},
            "best_first_cost": NUMBER, "best_costs": NUMBERS, "front_size": {"type": "integer"},
            "seconds": {"type": "number"},
            "workers": {"type": ["integer", "null"],
                        "description": "workers live when the generation was told; null in process (optional)"},
            "population": {"type": "array", "items": _MEMBER},
            "front": {"type": "array", "items": {"type": "integer"},
                      "description": "indices into population"},
            "evolution": {"type": "object", "required": ["next_generation", "done", "stopped_early", "random_state"],
                          "properties": {"next_generation": {"type": "integer"}, "done": {"type": "boolean"},
                                         "stopped_early": {"type": "boolean"},
                                         "random_state": {"type": "array", "minItems": 3, "maxItems": 3}}},
        },
    },
    "/worker": {
        "title": "crystalbox.WorkerEvent", "type": "object",
        "required": ["generation", "kind", "worker", "time", "task_ids", "request_ids", "live"],
        "properties": {
            "generation": {"type": ["integer", "null"], "description": "the generation being evaluated"},
            "kind": {"enum": ["join", "leave", "lost", "redispatch"]},
            "worker": {"type": "string"},
            "time": {"type": "integer", "description": "ns since the epoch, when the dispatcher learnt of it"},
            "task_ids": {"type": "array", "items": {"type": "integer"}, "description": "tasks handed back"},
            "request_ids": {"type": "array", "items": {"type": "integer"}},
            "live": {"type": "integer", "description": "workers the dispatcher holds after the event"},
            "reason": {"type": ["string", "null"]},
        },
    },
    "/trajectory": {
        "title": "crystalbox.Trajectory", "type": "object", "required": _TRAJECTORY_REQUIRED,
        "description": "msgpack: floats as float64 (NaN as is), arrays as msgpack arrays",
        "properties": _TRAJECTORY_FIELDS,
    },
    "/trajectory/preview": {
        "title": "crystalbox.TrajectoryPreview", "type": "object", "required": _TRAJECTORY_REQUIRED,
        "description": "the /trajectory message downsampled, as JSON (for viewers)",
        "properties": _TRAJECTORY_FIELDS,
    },
    "/front": {
        "title": "crystalbox.Front", "type": "object", "required": ["front"],
        "properties": {"front": {"type": "array", "items": {
            "type": "object", "required": ["law", "tree", "length", "constants", "costs", "flags"]}}},
    },
    "/analysis": {
        "title": "crystalbox.Analysis", "type": "object",
        "description": "one analysed law; every key beyond the required ones may be absent or null",
        "required": ["run_id", "law", "status"],
        "properties": {
            "run_id": {"type": "string"}, "front_index": {"type": ["integer", "null"]},
            "source": {"enum": ["run", "replay", "cli"]},
            "status": {"type": "string", "description": "ok, or a failure code of the analysis"},
            "message": {"type": ["string", "null"]},
            "law": _LAW,
            "simplified": {"type": ["object", "null"],
                           "properties": {"infix": {"type": "string"}, "latex": {"type": "string"},
                                          "tree": {**TREE, "type": ["object", "null"]}}},
            "averaged_equations": {
                "type": ["object", "null"],
                "properties": {"variables": {"type": "array", "items": {"type": "string"}},
                               "equations": {"type": "array", "items": {
                                   "type": "object", "required": ["lhs", "rhs"],
                                   "properties": {"lhs": {"type": "string"}, "rhs": {"type": "string"}},
                                   "description": "LaTeX, e.g. lhs \\dot R_0"}},
                               "parameters": {"type": "object", "additionalProperties": NUMBER}}},
            "equilibria": {"type": "array", "items": {
                "type": "object", "required": ["state", "stable"],
                "properties": {"state": NUMBERS, "state_names": {"type": "array", "items": {"type": "string"}},
                               "stable": {"type": ["boolean", "null"]},
                               "eigenvalues": {"type": "array", "items": _COMPLEX},
                               "kind": {"type": "string"}, "meaning": {"type": "string"}}}},
            "continuation": {"type": "array", "items": _CONTINUATION},
            "curves": {"type": "array", "items": {"type": "object",
                                                  "description": "analysis.branches.Curve.to_json()"}},
            "critical_values": {"type": "array", "items": {
                "type": "object", "required": ["parameter", "value", "meaning"],
                "properties": {"parameter": {"type": "string"}, "value": NUMBER, "meaning": {"type": "string"},
                               "kind": {"type": "string"}, "located": {"type": "boolean"}}}},
            "floquet": {"type": ["object", "null"], "required": ["verdict"],
                        "properties": {"verdict": {"type": "string"},
                                       "multipliers": {"type": "array", "items": _COMPLEX},
                                       "message": {"type": ["string", "null"]}}},
            "report": {"type": ["string", "null"], "description": "path of the report written"},
            "seconds": {"type": "number"},
        },
    },
}


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelSpec:
    """One channel: its topic, message encoding and JSON Schema (``schema["title"]`` names it)."""

    topic: str
    encoding: Encoding
    schema: Mapping[str, Any]

    @property
    def required(self) -> tuple[str, ...]:
        return tuple(self.schema["required"])


CHANNELS: Mapping[str, ChannelSpec] = MappingProxyType({
    topic: ChannelSpec(topic=topic, encoding=Encoding.MSGPACK if topic == "/trajectory" else Encoding.JSON,
                       schema=schema)
    for topic, schema in _SCHEMAS.items()
})
RUN_TOPICS = ("/run", "/evaluation", "/generation", "/worker", "/trajectory", "/trajectory/preview", "/front")
ANALYSIS_TOPICS = ("/analysis",)
TOPICS_OF: Mapping[LogKind, tuple[str, ...]] = MappingProxyType(
    {LogKind.RUN: RUN_TOPICS, LogKind.ANALYSIS: ANALYSIS_TOPICS})


def schemas(kind: LogKind = LogKind.RUN) -> dict[str, dict]:
    """The JSON Schemas of a log kind's channels, by topic (as stored in its files)."""
    return {topic: dict(CHANNELS[topic].schema) for topic in TOPICS_OF[kind]}


def analysis_log_path(run_log: str | Path) -> Path:
    """Where the analysis of the run logged at ``run_log`` is written: ``analysis.mcap`` beside it."""
    return Path(run_log).with_name(ANALYSIS_LOG_NAME)


# ------------------------------------------------------------------------------ codecs


def number(value: float) -> float | str:
    """A float for JSON: finite as is (exact through repr), else ``"nan"``, ``"inf"``, ``"-inf"``."""
    value = float(value)
    return value if math.isfinite(value) else str(value)


def from_number(value: object, where: str) -> float:
    """The inverse of :func:`number` (msgpack's native non-finite floats pass too).

    Raises
    ------
    ValueError
        On anything but a number or one of the three strings.
    """
    if isinstance(value, bool):
        raise ValueError(f"{where}: expected a number, got a boolean")
    if isinstance(value, (int, float)):
        return float(value)
    if value in ("nan", "inf", "-inf"):
        return float(value)
    raise ValueError(f"{where}: expected a number, got {value!r:.60}")


def encode(record: Mapping[str, Any], encoding: Encoding = Encoding.JSON) -> bytes:
    """A record's bytes: compact UTF-8 JSON (no NaN allowed: use :func:`number`), or msgpack."""
    if encoding is Encoding.MSGPACK:
        return msgpack.packb(record, use_bin_type=True)
    return json.dumps(record, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode("utf-8")


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by :func:`number`'s string and tuples as lists."""
    if isinstance(value, float):
        return number(value)
    if isinstance(value, Mapping):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    return value


def decode(data: bytes, encoding: Encoding, where: str) -> Any:
    """The inverse of :func:`encode`; containers bounded by the payload size, no msgpack extensions.

    Raises
    ------
    RunLogError
        If the bytes are not valid in that encoding.
    """
    if encoding is Encoding.MSGPACK:
        if len(data) > MAX_MSGPACK_BYTES:
            raise RunLogError(f"{where}: a msgpack message of {len(data)} bytes is over the limit")
        limit = max(len(data), 1)
        try:
            return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, max_str_len=limit,
                                   max_bin_len=limit, max_array_len=limit, max_map_len=limit, max_ext_len=0)
        except (ValueError, TypeError, RecursionError, msgpack.ExtraData, msgpack.FormatError,
                msgpack.StackError) as error:
            raise RunLogError(f"{where}: message is not msgpack: {type(error).__name__}") from None
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise RunLogError(f"{where}: message is not JSON: {error}"[:300]) from None


def check_record(topic: str, record: object) -> Mapping[str, Any]:
    """A decoded record of ``topic``: a map holding the channel's required keys.

    Raises
    ------
    RunLogError
        Naming the topic and the missing keys.
    """
    if not isinstance(record, dict):
        raise RunLogError(f"{topic}: a message must be a map")
    missing = [key for key in CHANNELS[topic].required if key not in record]
    if missing:
        raise RunLogError(f"{topic}: message lacks {', '.join(missing)}")
    return record


# ------------------------------------------------------------------------------ writer


def _library(kind: LogKind) -> str:
    return f"crystalbox {kind.value} log {LOG_FORMAT_VERSION}"


_LIBRARY = re.compile(r"^crystalbox (\w+) log (\d+)$")


class LogWriter:
    """Writes one crystalbox MCAP log; use as a context manager so the file is finished on every exit.

    Parameters
    ----------
    path
        The file to create (replaced if present).
    kind
        Which log this is (recorded in the header, checked by :func:`read_log`).
    topics
        Channels to register, from :data:`CHANNELS` (default: all of ``kind``'s).
    metadata
        MCAP metadata records, name → string map.

    Not thread-safe: write from one thread.
    """

    def __init__(self, path: str | Path, kind: LogKind, *, topics: Sequence[str] | None = None,
                 metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        self.path = Path(path)
        self.kind = LogKind(kind)
        topics = TOPICS_OF[self.kind] if topics is None else tuple(topics)
        unknown = [topic for topic in topics if topic not in CHANNELS]
        if unknown:
            raise ValueError(f"no channel {', '.join(unknown)}; known: {', '.join(CHANNELS)}")
        self._stream: IO[bytes] = open(self.path, "wb")
        self._closed = False
        try:
            self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                                  index_types=IndexType.ALL)
            self._writer.start(profile=PROFILE, library=_library(self.kind))
            self._channels: dict[str, tuple[int, Encoding]] = {}
            for topic in topics:
                spec = CHANNELS[topic]
                schema_id = self._writer.register_schema(name=spec.schema["title"], encoding="jsonschema",
                                                         data=json.dumps(spec.schema).encode("utf-8"))
                channel_id = self._writer.register_channel(topic=topic, message_encoding=spec.encoding.value,
                                                           schema_id=schema_id)
                self._channels[topic] = (channel_id, spec.encoding)
            for name, values in (metadata or {}).items():
                self._writer.add_metadata(name, {str(k): str(v) for k, v in values.items()})
        except BaseException:
            self._stream.close()
            raise

    def write(self, topic: str, record: Mapping[str, Any], *, log_time: int | None = None,
              publish_time: int | None = None) -> None:
        """One message in its channel's encoding; times in ns since the epoch (now by default)."""
        self.write_bytes(topic, encode(record, self._channels[topic][1]), log_time=log_time,
                         publish_time=publish_time)

    def write_bytes(self, topic: str, data: bytes, *, log_time: int | None = None,
                    publish_time: int | None = None) -> None:
        """One message already encoded (to carry messages over from another log unchanged)."""
        log_time = time.time_ns() if log_time is None else log_time
        self._writer.add_message(channel_id=self._channels[topic][0], log_time=log_time, data=data,
                                 publish_time=log_time if publish_time is None else publish_time)

    def flush(self) -> None:
        """End the chunk and flush the file: everything written so far survives a kill."""
        self._writer.flush()
        self._stream.flush()

    def close(self) -> None:
        """Write the summary (index, statistics) and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()


def open_log(path: str | Path, kind: LogKind, topics: Sequence[str] | None = None, *,
             metadata: Mapping[str, Mapping[str, str]] | None = None) -> LogWriter:
    """A :class:`LogWriter` (the generic entry point)."""
    return LogWriter(path, kind, topics=topics, metadata=metadata)


class AnalysisLogWriter(LogWriter):
    """Writes ``analysis.mcap``: the /analysis channel, flushed after every record.

    Parameters
    ----------
    path
        Usually :func:`analysis_log_path` of the run log.
    run_id
        The analysed run's id (from its /run message or the front publication).
    run_log
        The run log analysed, if known (recorded in the metadata ``crystalbox.analysis``).
    """

    def __init__(self, path: str | Path, *, run_id: str, run_log: str | Path | None = None) -> None:
        super().__init__(path, LogKind.ANALYSIS, metadata={
            "crystalbox.analysis": {"run_id": run_id, "run_log": "" if run_log is None else str(run_log)}})
        self.run_id = run_id

    def write(self, topic: str, record: Mapping[str, Any], *, log_time: int | None = None,
              publish_time: int | None = None) -> None:
        """One /analysis record (checked for the required keys), then a flush.

        Non-finite floats anywhere in the record are written as ``"nan"``, ``"inf"``,
        ``"-inf"`` (:func:`number`; JSON has none), tuples as arrays.

        Raises
        ------
        RunLogError
            If the record lacks a required key.
        """
        check_record(topic, dict(record))
        super().write(topic, json_safe(record), log_time=log_time, publish_time=publish_time)
        self.flush()


# ------------------------------------------------------------------------------ reader


@dataclass(frozen=True, slots=True, kw_only=True)
class LoggedMessage:
    """One message as stored: channel, decoded record, the bytes, log and publish time (ns)."""

    topic: str
    record: Mapping[str, Any]
    data: bytes
    log_time: int
    publish_time: int


@dataclass(frozen=True, slots=True, kw_only=True)
class LogContents:
    """What :func:`read_log` found: the kind, the messages in file order, whether the file was cut short."""

    path: Path
    kind: LogKind
    version: int
    messages: tuple[LoggedMessage, ...]
    metadata: Mapping[str, Mapping[str, str]]
    truncated: bool

    def records(self, topic: str) -> list[Mapping[str, Any]]:
        return [m.record for m in self.messages if m.topic == topic]

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        found: dict[str, int] = {}
        for message in self.messages:
            found[message.topic] = found.get(message.topic, 0) + 1
        return found


def _check_header(header: Header, path: Path, kind: LogKind | None) -> tuple[LogKind, int]:
    match = _LIBRARY.fullmatch(header.library)
    if header.profile != PROFILE or match is None:
        raise RunLogError(f"{path} is an MCAP file but not a crystalbox log "
                          f"(profile {header.profile!r:.40}, library {header.library!r:.60})")
    try:
        found = LogKind(match.group(1))
    except ValueError:
        raise RunLogError(f"{path} is a crystalbox log of an unknown kind {match.group(1)!r:.40}") from None
    version = int(match.group(2))
    if version != LOG_FORMAT_VERSION:
        raise RunLogError(f"{path} is a crystalbox {found.value} log of format version {version}; "
                          f"this crystalbox reads version {LOG_FORMAT_VERSION}")
    if kind is not None and found is not kind:
        raise RunLogError(f"{path} is a crystalbox {found.value} log, not a {kind.value} log")
    return found, version


def read_log(path: str | Path, kind: LogKind | None = None, *, topics: Iterable[str] | None = None) -> LogContents:
    """Read a crystalbox log front to back, complete or cut short by a kill.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    kind
        The kind expected (None: either).
    topics
        Only these topics (default all); channels this version does not know are skipped.

    Returns
    -------
    LogContents
        ``truncated`` is True when the file ended before its footer or in a torn record;
        the messages before that are all there.

    Raises
    ------
    RunLogError
        If the file is not MCAP, not a crystalbox log, of another format version or
        kind, or holds a message that is not valid in its encoding.
    OSError
        If the file cannot be opened.
    """
    path = Path(path)
    wanted = None if topics is None else set(topics)
    messages: list[LoggedMessage] = []
    metadata: dict[str, Mapping[str, str]] = {}
    channels: dict[int, Channel] = {}
    found: tuple[LogKind, int] | None = None
    truncated = False
    with open(path, "rb") as stream:
        reader = StreamReader(stream, skip_magic=False, record_size_limit=4 * 2**30)
        try:
            for record in reader.records:
                if found is None:
                    if not isinstance(record, Header):
                        raise RunLogError(f"{path}: an MCAP file must begin with a header")
                    found = _check_header(record, path, kind)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        raise RunLogError(f"{path}: message on unknown channel {record.channel_id}")
                    topic = channel.topic
                    if topic not in CHANNELS or (wanted is not None and topic not in wanted):
                        continue  # a channel of a later version: not ours to judge
                    spec = CHANNELS[topic]
                    if channel.message_encoding != spec.encoding.value:
                        raise RunLogError(f"{path}: {topic} has encoding {channel.message_encoding!r:.20}, "
                                          f"expected {spec.encoding.value}")
                    decoded = check_record(topic, decode(record.data, spec.encoding, f"{path}: {topic}"))
                    messages.append(LoggedMessage(topic=topic, record=decoded, data=bytes(record.data),
                                                  log_time=record.log_time, publish_time=record.publish_time))
                elif isinstance(record, Metadata):
                    metadata[str(record.name)] = dict(record.metadata)
        except McapError as error:  # bad magic, end of file mid-record, or no footer
            if found is None:
                raise RunLogError(f"{path} is not an MCAP file ({type(error).__name__}: {error})"[:300]) from None
            truncated = True
        except (struct.error, zstandard.ZstdError, ValueError, EOFError) as error:
            if found is None:
                raise RunLogError(f"{path} is not an MCAP file ({type(error).__name__})") from None
            logger.warning("%s: unreadable tail (%s); reading what precedes it", path, error)
            truncated = True
    if found is None:
        raise RunLogError(f"{path} is not an MCAP file (empty)")
    if truncated:
        logger.warning("%s ends before its footer (the writer was killed?): read %d complete message(s)",
                       path, len(messages))
    return LogContents(path=path, kind=found[0], version=found[1], messages=tuple(messages),
                       metadata=MappingProxyType(metadata), truncated=truncated)


def read_analysis_log(path: str | Path) -> tuple[Mapping[str, Any], ...]:
    """The /analysis records of an ``analysis.mcap`` (up to the last complete one).

    Raises
    ------
    RunLogError
        As :func:`read_log`.
    """
    return tuple(read_log(path, LogKind.ANALYSIS).records("/analysis"))


__all__ = [
    "ANALYSIS_LOG_NAME", "ANALYSIS_TOPICS", "AnalysisLogWriter", "CHANNELS", "CHUNK_SIZE", "ChannelSpec", "Encoding",
    "LOG_FORMAT_VERSION", "LogContents", "LogKind", "LogWriter", "LoggedMessage", "NUMBER", "NUMBERS", "PROFILE",
    "RUN_TOPICS", "RunLogError", "TREE", "analysis_log_path", "check_record", "decode", "encode", "from_number",
    "json_safe", "number", "open_log", "read_analysis_log", "read_log", "schemas",
]
