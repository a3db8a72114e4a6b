"""The MCAP logs of crystalbox: the generic channel writer and stream reader, and the run log's channels.

Two kinds of file are written with this module, so that the coordinator and the analysis
service (which never import each other) write and read one format::

    run.mcap       the coordinator's log of one run   (/run, /evaluation, /generation,
                   /worker, /trajectory, /trajectory/preview, /front: RUN_CHANNELS here)
    analysis.mcap  beside it, the analysis service's  (/analysis: its schema is the
                   service's own, in analysis/log.py, handed to the writer)

An MCAP file cannot be appended to once it is finished, so the analysis of a run goes to
a file of its own, :func:`analysis_log_path` of the run log.

Every channel has a JSON Schema (a :class:`ChannelSpec`, stored in the file); messages
are JSON (what people look at, Foxglove reads it) or msgpack (bulky arrays:
trajectories, with a downsampled JSON preview channel beside). Non-finite floats in JSON
follow :mod:`crystalbox.records` (``"nan"``, ``"inf"``, ``"-inf"``), and the
/evaluation fields and their schema come from that module's codec of
:class:`~crystalbox.evaluation.Evaluation`, the /front records' from that of
:class:`~crystalbox.front.FrontMember`. Files are chunked (zstd, ~512 KiB) and
indexed; the header names the log kind and the format version (``library = "crystalbox
run log 2"``), which the reader checks (versions 1 and 2 are read). :func:`read_log`
reads front to back with MCAP's stream reader, so a file cut short by a kill is read up
to its last complete record; a channel the reader was not given a spec for is checked
against the schema the file itself stores. Nothing read is unpickled or evaluated: JSON
through :mod:`json`, msgpack with bounded containers and no extension types.
"""

from __future__ import annotations

import enum
import json
import logging
import re
import struct
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import IO, Any

import msgpack
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from ..errors import CrystalboxError
from ..evaluation import Evaluation
from ..front import FrontMember, WireTree
from ..records import NUMBER_SCHEMA, codec

logger = logging.getLogger(__name__)

LOG_FORMAT_VERSION = 2
#: Format versions this reader reads. Version 1 differs only in the analysis records,
#: which wrote some non-finite numbers as null (read them with
#: ``number_from_json(value, where, legacy_null=True)``); see docs/log-format.md.
READ_VERSIONS = (1, 2)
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

NUMBERS = {"type": "array", "items": NUMBER_SCHEMA}
TREE = WireTree().schema()
_EVALUATION_FIELDS = codec(Evaluation).properties()
_MEMBER = {"type": "object", "required": ["infix", "tree", "costs", "evaluation"],
           "properties": {"infix": {"type": "string"}, "tree": TREE, "costs": NUMBERS,
                          "evaluation": {"type": ["object", "null"], "properties": _EVALUATION_FIELDS}}}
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
            "best_first_cost": NUMBER_SCHEMA, "best_costs": NUMBERS, "front_size": {"type": "integer"},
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
        "properties": {"front": {"type": "array", "items": codec(FrontMember).schema()}},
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
        return tuple(self.schema.get("required", ()))

    def check(self, record: object) -> Mapping[str, Any]:
        """A decoded record of this channel: a map holding the channel's required keys.

        Raises
        ------
        RunLogError
            Naming the topic and the missing keys.
        """
        if not isinstance(record, dict):
            raise RunLogError(f"{self.topic}: a message must be a map")
        missing = [key for key in self.required if key not in record]
        if missing:
            raise RunLogError(f"{self.topic}: message lacks {', '.join(missing)}")
        return record


RUN_CHANNELS: Mapping[str, ChannelSpec] = MappingProxyType({
    topic: ChannelSpec(topic=topic, encoding=Encoding.MSGPACK if topic == "/trajectory" else Encoding.JSON,
                       schema=schema)
    for topic, schema in _SCHEMAS.items()
})


def schemas() -> dict[str, dict]:
    """The JSON Schemas of the run log's channels, by topic (as stored in ``run.mcap``)."""
    return {topic: dict(spec.schema) for topic, spec in RUN_CHANNELS.items()}


def analysis_log_path(run_log: str | Path) -> Path:
    """Where the analysis of the run logged at ``run_log`` is written: ``analysis.mcap`` beside it."""
    return Path(run_log).with_name(ANALYSIS_LOG_NAME)


# ------------------------------------------------------------------------------ codecs


def encode(record: Mapping[str, Any], encoding: Encoding = Encoding.JSON) -> bytes:
    """A record's bytes: compact UTF-8 JSON (no NaN allowed: :func:`crystalbox.records.json_number`), or msgpack."""
    if encoding is Encoding.MSGPACK:
        return msgpack.packb(record, use_bin_type=True)
    return json.dumps(record, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode("utf-8")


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



def check_record(topic: str, record: object, channels: Mapping[str, ChannelSpec] = RUN_CHANNELS) -> Mapping[str, Any]:
    """A decoded record of ``topic`` (one of ``channels``): a map holding the channel's required keys.

    Raises
    ------
    RunLogError
        Naming the topic and the missing keys.
    """
    return channels[topic].check(record)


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
    channels
        The channels to register, by topic (default: :data:`RUN_CHANNELS` for a run log;
        another kind must name its own, e.g. the analysis service's ``/analysis``).
    metadata
        MCAP metadata records, name → string map.

    Not thread-safe: write from one thread.
    """

    def __init__(self, path: str | Path, kind: LogKind, *, channels: Mapping[str, ChannelSpec] | None = None,
                 metadata: Mapping[str, Mapping[str, str]] | None = None) -> None:
        self.path = Path(path)
        self.kind = LogKind(kind)
        if channels is None:
            if self.kind is not LogKind.RUN:
                raise ValueError(f"a {self.kind.value} log needs its channels")
            channels = RUN_CHANNELS
        self.channels: Mapping[str, ChannelSpec] = MappingProxyType(dict(channels))
        self._stream: IO[bytes] = open(self.path, "wb")
        self._closed = False
        try:
            self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD,
                                  index_types=IndexType.ALL)
            self._writer.start(profile=PROFILE, library=_library(self.kind))
            self._channels: dict[str, tuple[int, Encoding]] = {}
            for topic, spec in self.channels.items():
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
    if version not in READ_VERSIONS:
        raise RunLogError(f"{path} is a crystalbox {found.value} log of format version {version}; "
                          f"this crystalbox reads versions {', '.join(map(str, READ_VERSIONS))}")
    if kind is not None and found is not kind:
        raise RunLogError(f"{path} is a crystalbox {found.value} log, not a {kind.value} log")
    return found, version


def _stored_spec(path: Path, channel: Channel, schema: Schema | None) -> ChannelSpec | None:
    """The spec of a channel the reader was not given, from the file: None if not ours to read."""
    if schema is None or schema.encoding != "jsonschema" or channel.message_encoding not in set(Encoding):
        return None
    try:
        stored = json.loads(schema.data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise RunLogError(f"{path}: the schema of {channel.topic!r:.60} is not JSON") from None
    required = stored.get("required", []) if isinstance(stored, dict) else None
    if not isinstance(required, list) or not all(isinstance(key, str) for key in required):
        raise RunLogError(f"{path}: the schema of {channel.topic!r:.60} has no valid list of required keys")
    return ChannelSpec(topic=channel.topic, encoding=Encoding(channel.message_encoding),
                       schema={"title": schema.name, "required": required})


def read_log(path: str | Path, kind: LogKind | None = None, *, topics: Iterable[str] | None = None,
             channels: Mapping[str, ChannelSpec] | None = None) -> LogContents:
    """Read a crystalbox log front to back, complete or cut short by a kill.

    Parameters
    ----------
    path
        The ``.mcap`` file.
    kind
        The kind expected (None: either).
    topics
        Only these topics (default all).
    channels
        Specs of channels beyond :data:`RUN_CHANNELS` (e.g. the analysis service's). A
        channel without a spec is read by the schema stored in the file (its required
        keys); one in an encoding other than JSON or msgpack is skipped.

    Returns
    -------
    LogContents
        ``truncated`` is True when the file ended before its footer or in a torn record;
        the messages before that are all there. ``version`` is the file's format version.

    Raises
    ------
    RunLogError
        If the file is not MCAP, not a crystalbox log, of a format version not in
        :data:`READ_VERSIONS` or of another kind, or holds a message that is not valid in
        its encoding or lacks a required key.
    OSError
        If the file cannot be opened.
    """
    path = Path(path)
    known = {**RUN_CHANNELS, **(channels or {})}
    wanted = None if topics is None else set(topics)
    messages: list[LoggedMessage] = []
    metadata: dict[str, Mapping[str, str]] = {}
    stored: dict[int, Schema] = {}
    specs: dict[int, ChannelSpec | None] = {}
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
                elif isinstance(record, Schema):
                    stored[record.id] = record
                elif isinstance(record, Channel):
                    spec = known.get(record.topic)
                    if spec is not None and record.message_encoding != spec.encoding.value:
                        raise RunLogError(f"{path}: {record.topic} has encoding {record.message_encoding!r:.20}, "
                                          f"expected {spec.encoding.value}")
                    specs[record.id] = spec or _stored_spec(path, record, stored.get(record.schema_id))
                elif isinstance(record, Message):
                    if record.channel_id not in specs:
                        raise RunLogError(f"{path}: message on unknown channel {record.channel_id}")
                    spec = specs[record.channel_id]
                    if spec is None or (wanted is not None and spec.topic not in wanted):
                        continue
                    decoded = spec.check(decode(record.data, spec.encoding, f"{path}: {spec.topic}"))
                    messages.append(LoggedMessage(topic=spec.topic, record=decoded, data=bytes(record.data),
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


__all__ = [
    "ANALYSIS_LOG_NAME", "CHUNK_SIZE", "ChannelSpec", "Encoding", "LOG_FORMAT_VERSION", "LogContents", "LogKind",
    "LogWriter", "LoggedMessage", "NUMBERS", "PROFILE", "READ_VERSIONS", "RUN_CHANNELS", "RunLogError", "TREE",
    "analysis_log_path", "check_record", "decode", "encode", "read_log", "schemas",
]
