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
run log 2"``), which the reader checks (versions 1 and 2 are read). Chunks, the data
section and the summary each carry a CRC. :func:`read_log` reads front to back and checks
every one of them: a file cut short by a kill is read up to its last complete record
(``truncated``); anything else that does not read or check is :class:`Damage`, reported
with its byte offset and what it cost, never taken for the end of the file, and reading
goes on at the next intact record. A channel the reader was not given a spec for is
checked against the schema the file itself stores. Nothing read is unpickled or
evaluated: JSON through :mod:`json`, msgpack with bounded containers and no extension
types.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import json
import logging
import re
import struct
import time
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, TracebackType
from typing import IO, Any

import msgpack
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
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
                                         "random_state": {"type": "array", "minItems": 3, "maxItems": 3},
                                         "same_as": {"type": "array", "items": {"type": "integer"},
                                                     "description": "per population slot, the first slot holding "
                                                     "the same individual (optional: absent, all distinct)"}}},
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
            "live": {"type": "integer", "description": "usable workers the dispatcher holds after the event"},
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
    chunk_size
        Bytes of records after which a chunk is ended (default :data:`CHUNK_SIZE`); a
        chunk also ends at each :meth:`flush`.

    Every chunk carries the CRC of its records, the data section its CRC (in the data
    end record) and the summary its own (in the footer): :func:`read_log` checks all three.
    Not thread-safe: write from one thread.
    """

    def __init__(self, path: str | Path, kind: LogKind, *, channels: Mapping[str, ChannelSpec] | None = None,
                 metadata: Mapping[str, Mapping[str, str]] | None = None, chunk_size: int | None = None) -> None:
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
            self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE if chunk_size is None else chunk_size,
                                  compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                                  enable_crcs=True, enable_data_crcs=True)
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

MAGIC = b"\x89MCAP0\r\n"
MAX_RECORD_BYTES = 4 * 2**30  # no record of ours comes near; bounds what a corrupt length field makes us read
MAX_CHUNK_BYTES = 2**30  # a chunk's uncompressed size, likewise (chunks are ~CHUNK_SIZE, one message over at most)
_HEAD = struct.Struct("<BQ")  # every record: opcode, length of what follows
_CHUNK_HEAD = struct.Struct("<QQQII")  # message start and end time, uncompressed size and CRC, compression's length
_FOOTER_BYTES = _HEAD.size + 20  # summary start, summary offset start, summary CRC
_COMPRESSIONS = frozenset({"zstd", "lz4", ""})
_OPCODES = frozenset(int(opcode) for opcode in Opcode)
_BROKEN = (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError, zstandard.ZstdError)


class CorruptLogError(RunLogError):
    """A log damaged where its records are (a CRC mismatch, a broken record): not merely cut short."""


@dataclass(frozen=True, slots=True, kw_only=True)
class LoggedMessage:
    """One message as stored: channel, decoded record, the bytes, log and publish time (ns), where it is."""

    topic: str
    record: Mapping[str, Any]
    data: bytes
    log_time: int
    publish_time: int
    offset: int = 0  # byte offset of the record holding it in the file (its chunk)
    chunk: int | None = None  # that chunk's position (0 = the first), if known


@dataclass(frozen=True, slots=True, kw_only=True)
class Damage:
    """A damaged part of a log: where it is, what is wrong, which messages it cost.

    Every byte before ``offset`` was read intact: a copy of the file cut there (``head
    -c OFFSET``) is a log cut short, which reads and resumes as a killed run's.
    """

    offset: int  # where the damaged record begins (the chunk, for a message inside one)
    resumed_at: int | None  # where reading went on (the next intact record); None: nothing intact after it
    chunk: int | None  # the chunk's position in the file (0 = the first), when the damage is a chunk or in one
    reason: str
    topics: frozenset[str] | None  # channels of the messages lost: empty if none was (an index); None if unknown
    lost: int | None  # messages lost, if known
    before: int  # messages read before it (of records before ``offset``): between messages[before - 1] and [before]

    def loses(self, topics: Iterable[str] | None = None) -> bool:
        """Whether messages of ``topics`` (None: of any channel) may have been lost here."""
        if self.topics is None:
            return True
        return bool(self.topics) if topics is None else not self.topics.isdisjoint(topics)

    @property
    def where(self) -> str:
        return f"byte {self.offset}" + ("" if self.chunk is None else f" (chunk {self.chunk})")

    def describe(self) -> str:
        """``byte 1234 (chunk 3): CRC mismatch ...; lost: 31 messages of /evaluation, /generation``."""
        if self.topics is None:
            lost = "messages of any channel may be lost"
        elif not self.topics:
            lost = "no message lost"
        else:
            lost = f"lost: {'' if self.lost is None else f'{self.lost} '}messages of {', '.join(sorted(self.topics))}"
        after = "nothing readable after it" if self.resumed_at is None else f"read on from byte {self.resumed_at}"
        return f"{self.where}: {self.reason}; {lost}; {after}"


@dataclass(frozen=True, slots=True, kw_only=True)
class LogContents:
    """What :func:`read_log` found: the kind, the messages in file order, whether the file was cut short or damaged."""

    path: Path
    kind: LogKind
    version: int
    messages: tuple[LoggedMessage, ...]
    metadata: Mapping[str, Mapping[str, str]]
    truncated: bool  # the file ends before its footer (a killed writer): what precedes the cut is all there
    damage: tuple[Damage, ...] = ()  # damaged parts, in file order (their messages are not in ``messages``)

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


class _Broken(Exception):
    """A record that does not parse or does not check; ``framed``: its length field is still to be trusted."""

    def __init__(self, reason: str, *, framed: bool = True) -> None:
        super().__init__(reason)
        self.reason = reason
        self.framed = framed


class _Fields(ReadDataStream):
    """A record's fields, bounded by its body: a corrupt inner length ends in EndOfFile, not in the next record.

    (MCAP's own stream returns a short read as if it were whole, which would let a length
    field that points past the record's end go unnoticed.)
    """

    def __init__(self, body: bytes) -> None:
        super().__init__(io.BytesIO(body))

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _parse(opcode: int, body: bytes) -> Any:
    """The record of ``opcode`` in ``body``, which it must fill exactly (MCAP allows no slack in ours)."""
    stream = _Fields(body)
    if opcode == Opcode.MESSAGE:
        if len(body) < 22:
            raise _Broken(f"a Message record of {len(body)} bytes (at least 22)")
        record = Message.read(stream, len(body))
    else:
        record = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk,
                  Opcode.MESSAGE_INDEX: MessageIndex, Opcode.METADATA: Metadata, Opcode.DATA_END: DataEnd,
                  Opcode.FOOTER: Footer, Opcode.CHUNK_INDEX: ChunkIndex}[Opcode(opcode)].read(stream)
    if stream.count != len(body):
        raise _Broken(f"a {Opcode(opcode).name.title().replace('_', '')} record of {len(body)} bytes "
                      f"whose fields take {stream.count}")
    return record


class _LogReader:
    """One front-to-back read of a log held in memory, checking every CRC it carries.

    The MCAP records of a crystalbox log, in file order: the header, a metadata record,
    chunks (each followed by its message indexes), the data end (with the data-section
    CRC), the summary (schemas, channels, statistics, chunk and metadata indexes, summary
    offsets) and the footer (with the summary CRC). A killed writer leaves a prefix of
    that: the file ends at a record boundary or inside its last record, which is then a
    torn write (what is there is consistent, or zeros). Anything else that does not read
    or check is damage: its record is skipped and reading goes on at the next record that
    is intact (for a chunk: framed consistently, and its data decompress to its CRC).
    """

    def __init__(self, path: Path, data: Any, kind: LogKind | None, wanted: set[str] | None,
                 known: Mapping[str, ChannelSpec]) -> None:
        self.path, self.data, self.size = path, data, len(data)
        self.zeros = len(data.rstrip(b"\0"))  # where the zero bytes that end the file begin (its size if none)
        self.kind, self.wanted, self.known = kind, wanted, known
        self.messages: list[LoggedMessage] = []
        self.metadata: dict[str, Mapping[str, str]] = {}
        self.damage: list[Damage] = []
        self.stored: dict[int, Schema] = {}
        self.specs: dict[int, ChannelSpec | None] = {}
        self.topics: dict[int, str] = {}
        self.found: tuple[LogKind, int] | None = None
        self.truncated = False
        self.torn = ""  # how the file ends, when it was cut short
        self.chunks = 0  # chunks met so far
        self.numbered: dict[int, int | None] = {}  # chunk offset -> the position given it as it was met
        self.counting = True  # chunk numbers are known (no chunk went by unseen)
        self.unverified = False  # a chunk without a CRC was read
        self.footer: Footer | None = None  # found at the end of the file
        self.data_end = self.size  # where the data section ends (the summary's start, for a finished file)
        self.in_summary = False
        self.indexed: dict[int, ChunkIndex] = {}  # the summary's chunk indexes by chunk offset (if it checks)
        self.numbers: dict[int, int] = {}  # chunk offset -> position, from those
        self.index_of: tuple[int | None, dict[int, list[tuple[int, int]]]] | None = None  # the chunk just read
        self.lost_chunk: int | None = None  # position in self.damage of a damaged chunk awaiting its indexes
        self.lost_topics: set[str] | None = None  # what its message indexes say it held (None: one is unknown)
        self.lost_count = 0
        self.lost_indexes = 0

    # ---------------------------------------------------------------- the file's framing

    def read(self) -> None:
        if self.size < len(MAGIC) or self.data[:len(MAGIC)] != MAGIC:
            raise RunLogError(f"{self.path} is not an MCAP file (" + ("empty)" if not self.size else "no MCAP magic)"))
        self._find_footer()
        self._records()
        if self.footer is None and not self.truncated:  # it ends in damage: cut short all the same
            self.truncated = True
            self.torn = "ends in damage, before its footer (the writer was killed?)"

    def _records(self) -> None:
        data = self.data
        offset = len(MAGIC)
        while True:
            if offset >= self.size:
                self._end_of_indexes()
                self._cut_short(offset, "at a record boundary")
                return
            opcode = data[offset]
            if self.found is None and opcode != Opcode.HEADER:
                raise RunLogError(f"{self.path} is corrupt or not a log: its first MCAP record is not a header")
            if opcode not in _OPCODES:
                if self.footer is None and self.zeros <= offset:
                    self._end_of_indexes()
                    self._tail(offset)
                    return
                offset = self._damaged(offset, f"no MCAP record begins here (opcode 0x{opcode:02x})", framed=False)
                if offset is None:
                    return
                continue
            if self.size - offset < _HEAD.size:
                self._end_of_indexes()
                self._tail(offset)
                return
            length = _HEAD.unpack_from(data, offset)[1]
            end = offset + _HEAD.size + length
            if length > MAX_RECORD_BYTES or end > self.size or (not self.in_summary and end > self.data_end):
                if self.footer is None and end > self.size and self._next_chunk(offset + 1) is None:
                    self._end_of_indexes()
                    self._tail(offset)
                    return
                offset = self._damaged(offset, f"a {_name(opcode)} record of {length} bytes runs past the "
                                               + ("data section" if end <= self.size else "end of the file"),
                                       framed=False)
                if offset is None:
                    return
                continue
            try:
                self._record(opcode, offset, end)
            except _Broken as broken:
                after = self._damaged(offset, broken.reason, framed=broken.framed and self._plausible(end),
                                      end=end)
                if after is None:
                    return
                offset = after
                continue
            if opcode == Opcode.FOOTER:
                self._end_of_indexes()
                closing = bytes(data[end:end + len(MAGIC)])
                if len(closing) < len(MAGIC) and MAGIC.startswith(closing):
                    self._cut_short(end, "inside the closing magic")
                elif self.footer is None or offset != self.size - len(MAGIC) - _FOOTER_BYTES:
                    self._add(offset=offset, reason="the footer does not check (its summary start is off, or it "
                              "is not at the end of the file)", topics=frozenset(), resumed_at=end)
                elif closing != MAGIC:
                    self._add(offset=end, reason="the footer is not followed by the MCAP magic", topics=frozenset())
                elif end + len(MAGIC) != self.size:
                    self._add(offset=end + len(MAGIC), reason=f"{self.size - end - len(MAGIC)} bytes follow the "
                              f"end of the file's records", topics=frozenset())
                return
            offset = end

    def _find_footer(self) -> None:
        """The footer of a finished file, its summary checked against the summary CRC."""
        data, size = self.data, self.size
        at = size - len(MAGIC) - _FOOTER_BYTES
        if at < len(MAGIC) or data[size - len(MAGIC):] != MAGIC or _HEAD.unpack_from(data, at) != (Opcode.FOOTER, 20):
            return
        footer = _parse(Opcode.FOOTER, data[at + _HEAD.size:at + _FOOTER_BYTES])
        start = footer.summary_start
        if start and not len(MAGIC) <= start <= at:
            return  # not a footer after all: the framing of the records will say what the end of the file is
        self.footer = footer
        self.data_end = start or at
        if not start:
            return
        # The summary CRC covers the summary and the footer's fields up to the CRC itself.
        crc = zlib.crc32(data[at:at + _HEAD.size + 16], zlib.crc32(data[start:at]))
        if footer.summary_crc and crc != footer.summary_crc:
            self._add(offset=start, reason=f"the summary (indexes, statistics) fails its CRC "
                      f"(0x{footer.summary_crc:08x} stored, 0x{crc:08x} computed)", topics=frozenset())
            return
        offset = start
        try:
            while offset < at:
                opcode, length = _HEAD.unpack_from(data, offset)
                end = offset + _HEAD.size + length
                if opcode == Opcode.CHUNK_INDEX:
                    index = _parse(opcode, data[offset + _HEAD.size:end])
                    self.indexed[index.chunk_start_offset] = index
                offset = end
        except (_Broken, *_BROKEN):
            self.indexed = {}  # a summary that checks but does not parse: not ours; do without it
        self.numbers = {start: number for number, start in enumerate(sorted(self.indexed))}

    def _plausible(self, offset: int) -> bool:
        """Whether a record plausibly begins at ``offset`` (so that the damage before it was one record)."""
        if offset == self.size:
            return True
        if offset + _HEAD.size > self.size or self.data[offset] not in _OPCODES:
            return False
        opcode, length = _HEAD.unpack_from(self.data, offset)
        if offset + _HEAD.size + length > self.size:
            return False
        return opcode != Opcode.CHUNK or self._chunk_framed(offset)

    def _chunk_framed(self, offset: int) -> bool:
        """Whether a chunk record at ``offset`` is framed consistently (its fields add up to its length)."""
        data = self.data
        if offset + _HEAD.size + _CHUNK_HEAD.size > self.size or data[offset] != Opcode.CHUNK:
            return False
        length = _HEAD.unpack_from(data, offset)[1]
        start, stop, size, _crc, named = _CHUNK_HEAD.unpack_from(data, offset + _HEAD.size)
        at = offset + _HEAD.size + _CHUNK_HEAD.size
        if named > 8 or at + named + 8 > self.size or start > stop or size > MAX_CHUNK_BYTES:
            return False
        if bytes(data[at:at + named]) not in {name.encode() for name in _COMPRESSIONS}:
            return False
        return length == _CHUNK_HEAD.size + named + 8 + struct.unpack_from("<Q", data, at + named)[0]

    def _next_chunk(self, offset: int) -> int | None:
        """The first intact chunk at or after ``offset``: framed consistently, decompressing to its CRC."""
        starts = sorted(start for start in self.indexed if start >= offset)
        for start in starts:
            if self._intact_chunk(start):
                return start
        at = offset
        while True:
            at = self.data.find(bytes([Opcode.CHUNK]), at, self.data_end)
            if at < 0:
                return None
            if self._intact_chunk(at):
                return at
            at += 1

    def _intact_chunk(self, offset: int) -> bool:
        if not self._chunk_framed(offset):
            return False
        end = offset + _HEAD.size + _HEAD.unpack_from(self.data, offset)[1]
        if end > self.data_end:
            return False
        try:
            chunk = _parse(Opcode.CHUNK, self.data[offset + _HEAD.size:end])
            if not chunk.uncompressed_crc:
                return False  # without a CRC, a chunk-like run of bytes proves nothing
            get_chunk_data_stream(chunk, validate_crc=True)
        except (_Broken, CRCValidationError, *_BROKEN):
            return False
        return True

    def _damaged(self, offset: int, reason: str, *, framed: bool, end: int | None = None) -> int | None:
        """Record the damage of the record at ``offset``; where to read on (None: nowhere).

        ``framed``: the record's length is right, reading goes on after it; otherwise at
        the next intact chunk (chunks in between are lost, and so is the count of them).
        """
        opcode = self.data[offset]
        if opcode != Opcode.MESSAGE_INDEX:  # the chunk's other indexes may follow
            self._end_of_indexes()
        if self.footer is None and offset <= self.zeros < min(self.size, end or self.size):
            # The record runs into zeros that go on to the end of the file: a write the disk
            # never got (a crash), as a killed run's file ends, not damage.
            self._cut_short(offset, f"in a record torn by {self.size - self.zeros} zero bytes (a write that "
                                    f"never reached the disk)")
            return None
        chunk = self.numbered.get(offset, self._chunk_number(offset)) if opcode == Opcode.CHUNK else None
        after: int | None
        if framed and end is not None:
            after = end
            if opcode in (Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA):
                topics, lost = self._lost_between(offset, end)
            else:
                topics, lost = frozenset(), None  # an index, metadata, the data end: no message in it
        else:
            after = self._next_chunk(offset + 1)
            if after is None and self.footer is not None and self.data_end > offset:
                after = self._data_end_record(offset)
            if not self.indexed:
                self.counting = False  # chunks may have gone by unseen
            topics, lost = self._lost_between(offset, after)
        self._add(offset=offset, reason=reason, chunk=chunk, topics=topics, lost=lost, resumed_at=after)
        if opcode == Opcode.CHUNK and framed:
            # Its message indexes follow: they tell what it held.
            self.lost_chunk, self.lost_topics, self.lost_count, self.lost_indexes = len(self.damage) - 1, set(), 0, 0
        return after

    def _data_end_record(self, offset: int) -> int | None:
        """The data end record of a finished file (just before its summary), if it is after ``offset``."""
        at = self.data_end - _HEAD.size - 4
        if at > offset and _HEAD.unpack_from(self.data, at) == (Opcode.DATA_END, 4):
            return at
        return None

    def _lost_between(self, offset: int, after: int | None) -> tuple[frozenset[str] | None, int | None]:
        """The channels of the chunks the summary indexes in ``[offset, after)``; None if it cannot say."""
        if not self.indexed:
            return None, None
        stop = self.data_end if after is None else after
        inside = [index for start, index in self.indexed.items() if offset <= start < stop]
        if not all(channel in self.topics for index in inside for channel in index.message_index_offsets):
            return None, None
        return frozenset(self.topics[c] for index in inside for c in index.message_index_offsets), None

    def _chunk_number(self, offset: int) -> int | None:
        if self.numbers:
            return self.numbers.get(offset)
        return self.chunks if self.counting else None

    def _tail(self, offset: int) -> None:
        """The file ends inside the record at ``offset``: a torn write (cut short), or damage."""
        rest = self.data[offset:self.size]
        if self.zeros <= offset:
            self._cut_short(offset, f"in {len(rest)} zero bytes (a write that never reached the disk)")
            return
        opcode = rest[0]
        reason = None
        if opcode not in _OPCODES:
            reason = f"no MCAP record begins here (opcode 0x{opcode:02x})"
        elif len(rest) >= _HEAD.size:
            length = _HEAD.unpack_from(rest, 0)[1]
            fixed = {Opcode.DATA_END: 4, Opcode.FOOTER: 20}.get(Opcode(opcode))
            if fixed is not None and length != fixed:
                reason = f"a {_name(opcode)} record of {length} bytes (it has {fixed})"
            elif opcode == Opcode.CHUNK and len(rest) >= _HEAD.size + _CHUNK_HEAD.size:
                named = _CHUNK_HEAD.unpack_from(rest, _HEAD.size)[4]
                at = _HEAD.size + _CHUNK_HEAD.size
                if named > 8 or (len(rest) >= at + named and bytes(rest[at:at + named]).decode("latin-1")
                                 not in _COMPRESSIONS):
                    reason = "a Chunk record with no known compression"
                elif len(rest) >= at + named + 8 and length != (
                        _CHUNK_HEAD.size + named + 8 + struct.unpack_from("<Q", rest, at + named)[0]):
                    reason = f"a Chunk record of {length} bytes whose fields say otherwise"
            elif length > MAX_RECORD_BYTES:
                reason = f"a {_name(opcode)} record of {length} bytes"
        if reason is None:
            self._cut_short(offset, f"inside a {_name(opcode)} record")
        else:
            self._damaged(offset, reason + ", at the end of the file", framed=False)

    def _cut_short(self, offset: int, how: str) -> None:
        self.truncated = True
        self.torn = f"ends at byte {offset} {how}, before its footer (the writer was killed?)"

    def _add(self, *, offset: int, reason: str, topics: frozenset[str] | None, chunk: int | None = None,
             lost: int | None = None, resumed_at: int | None = None, before: int | None = None) -> None:
        self.damage.append(Damage(offset=offset, resumed_at=resumed_at, chunk=chunk, reason=reason, topics=topics,
                                  lost=lost, before=len(self.messages) if before is None else before))

    # ----------------------------------------------------------------------- the records

    def _record(self, opcode: int, offset: int, end: int) -> None:
        """The record at ``offset`` (its body up to ``end``); :class:`_Broken` if it does not read or check."""
        if self.in_summary and opcode != Opcode.FOOTER:
            return  # the summary repeats what the data section holds; it was checked against its CRC
        if opcode != Opcode.MESSAGE_INDEX:
            self._end_of_indexes()
        body = self.data[offset + _HEAD.size:end]
        if opcode == Opcode.HEADER:
            if self.found is not None:
                raise _Broken("a second header")
            try:
                header = _parse(opcode, body)
            except (_Broken, *_BROKEN):
                raise RunLogError(f"{self.path} is corrupt: its MCAP header does not read") from None
            self.found = _check_header(header, self.path, self.kind)
        elif opcode == Opcode.CHUNK:
            self._chunk(offset, end, body)
        elif opcode == Opcode.MESSAGE_INDEX:
            self._message_index(offset, end, self._parsed(opcode, body))
        elif opcode == Opcode.METADATA:
            metadata = self._parsed(opcode, body)
            self.metadata[str(metadata.name)] = dict(metadata.metadata)
        elif opcode == Opcode.DATA_END:
            self._data_end(offset, self._parsed(opcode, body))
        elif opcode == Opcode.FOOTER:
            self._parsed(opcode, body)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):  # outside chunks (an unchunked writer)
            self._inner(self._parsed(opcode, body), offset, end, len(self.messages), None, None)
        # Attachments and their indexes, and summary records in the data section, carry nothing of ours.

    @staticmethod
    def _parsed(opcode: int, body: bytes) -> Any:
        try:
            return _parse(opcode, body)
        except _BROKEN as error:
            raise _Broken(f"a {_name(opcode)} record that does not read ({type(error).__name__})") from None

    def _chunk(self, offset: int, end: int, body: bytes) -> None:
        """A chunk: decompressed, checked against its CRC, its records read; damage if any of it fails."""
        number = self.numbered[offset] = self._chunk_number(offset)
        self.chunks += 1
        try:
            chunk = _parse(Opcode.CHUNK, body)
        except _BROKEN as error:
            # Its length may still be right: reading goes on after it if a record plausibly begins there.
            raise _Broken(f"a Chunk record that does not read ({type(error).__name__})") from None
        if chunk.compression not in _COMPRESSIONS or chunk.uncompressed_size > MAX_CHUNK_BYTES:
            raise _Broken(f"a chunk of compression {chunk.compression!r:.20} and {chunk.uncompressed_size} bytes")
        try:
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        except CRCValidationError as error:
            raise _Broken(f"the chunk fails its CRC (0x{error.expected:08x} stored, "
                          f"0x{error.actual:08x} computed)") from None
        except _BROKEN as error:
            raise _Broken(f"the chunk does not decompress ({type(error).__name__}: {error})"[:200]) from None
        if size != chunk.uncompressed_size:
            raise _Broken(f"the chunk decompresses to {size} bytes, not the {chunk.uncompressed_size} it states")
        self.unverified |= not chunk.uncompressed_crc
        records = []
        try:
            while stream.count < size:
                at = stream.count
                opcode, length = stream.read1(), stream.read8()
                if at + _HEAD.size + length > size:
                    raise _Broken(f"a record at byte {at} of the chunk runs past its end")
                records.append((at, opcode, _parse(opcode, stream.read(length)) if opcode in (
                    Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE) else None))
        except _BROKEN as error:
            raise _Broken(f"the chunk's records do not read ({type(error).__name__})") from None
        before = len(self.messages)
        index: dict[int, list[tuple[int, int]]] = {}
        for at, opcode, record in records:
            if isinstance(record, Message):
                index.setdefault(record.channel_id, []).append((record.log_time, at))
            if record is not None:
                self._inner(record, offset, end, before, number, at)
        times = [time for entries in index.values() for time, _ in entries]
        if times and (chunk.message_start_time, chunk.message_end_time) != (min(times), max(times)):
            # Outside the CRC, and of no use here: damage all the same, which says the disk is failing.
            self._add(offset=offset, chunk=number, topics=frozenset(), before=before, resumed_at=end,
                      reason="the chunk's message time range does not match its messages")
        self.index_of = (number, index)

    def _inner(self, record: Any, offset: int, end: int, before: int, chunk: int | None, at: int | None) -> None:
        """A schema, channel or message: of the record at ``offset`` (a chunk, ``at`` inside it), up to ``end``.

        ``before``: the messages read before that record.
        """
        where = "" if at is None else f", its record at byte {at}"
        if isinstance(record, Schema):
            self.stored[record.id] = record
        elif isinstance(record, Channel):
            spec = self.known.get(record.topic)
            if spec is not None and record.message_encoding != spec.encoding.value:
                raise RunLogError(f"{self.path}: {record.topic} has encoding {record.message_encoding!r:.20}, "
                                  f"expected {spec.encoding.value}")
            self.specs[record.id] = spec or _stored_spec(self.path, record, self.stored.get(record.schema_id))
            self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            if record.channel_id not in self.specs:
                self._add(offset=offset, chunk=chunk, before=before, topics=None, lost=1,
                          reason=f"a message on channel {record.channel_id}, which the file never defined{where}",
                          resumed_at=end)
                return
            spec = self.specs[record.channel_id]
            if spec is None or (self.wanted is not None and spec.topic not in self.wanted):
                return
            try:
                decoded = spec.check(decode(record.data, spec.encoding, spec.topic))
            except RunLogError as error:
                self._add(offset=offset, chunk=chunk, before=before, topics=frozenset({spec.topic}), lost=1,
                          reason=f"{error}{where}", resumed_at=end)
                return
            self.messages.append(LoggedMessage(topic=spec.topic, record=decoded, data=bytes(record.data),
                                               log_time=record.log_time, publish_time=record.publish_time,
                                               offset=offset, chunk=chunk))

    def _message_index(self, offset: int, end: int, index: MessageIndex) -> None:
        """A chunk's message index: of an intact chunk, checked against it; of a damaged one, what it lost."""
        if self.lost_chunk is not None:
            topic = self.topics.get(index.channel_id)
            if topic is None or self.lost_topics is None:
                self.lost_topics = None
            else:
                self.lost_topics.add(topic)
            self.lost_count += len(index.records)
            self.lost_indexes += 1
            return
        if self.index_of is None:
            raise _Broken("a message index that follows no chunk")
        number, expected = self.index_of
        if list(expected.get(index.channel_id, ())) != list(index.records):
            self._add(offset=offset, chunk=number, topics=frozenset(), resumed_at=end,
                      reason=f"the message index of channel {index.channel_id} does not match its chunk")

    def _end_of_indexes(self) -> None:
        """After a chunk's message indexes: what a damaged chunk held, as far as they tell."""
        if self.lost_chunk is not None and self.lost_indexes:
            damage = self.damage[self.lost_chunk]
            topics = None if self.lost_topics is None else frozenset(self.lost_topics) | (damage.topics or frozenset())
            self.damage[self.lost_chunk] = dataclasses.replace(damage, topics=topics, lost=self.lost_count)
        self.lost_chunk = None
        self.index_of = None

    def _data_end(self, offset: int, record: DataEnd) -> None:
        self.in_summary = True
        if not record.data_section_crc or self.damage:
            return  # no CRC written (older logs), or the damage is known already
        crc = 0
        for begin in range(0, offset, 2**24):
            crc = zlib.crc32(self.data[begin:min(begin + 2**24, offset)], crc)
        if crc != record.data_section_crc:
            # Every chunk checked against its own CRC and every index against its chunk: what
            # is left is the header, the metadata and the padding, which hold no message.
            self._add(offset=offset, reason=f"the data section fails its CRC (0x{record.data_section_crc:08x} "
                      f"stored, 0x{crc:08x} computed) outside its chunks and indexes",
                      topics=None if self.unverified else frozenset(), resumed_at=offset)


def _name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.title().replace("_", "")
    except ValueError:
        return f"opcode 0x{opcode:02x}"


def read_log(path: str | Path, kind: LogKind | None = None, *, topics: Iterable[str] | None = None,
             channels: Mapping[str, ChannelSpec] | None = None, damaged_ok: bool = False) -> LogContents:
    """Read a crystalbox log front to back, complete, cut short by a kill, or damaged.

    Every check the file carries is made: each chunk's CRC (of its uncompressed records),
    the data-section CRC and the summary CRC (logs written since they carry them), each
    chunk's message indexes against the chunk, and every record's framing. A file that
    merely ends early (a killed writer: it ends at a record boundary or in a torn last
    record) is ``truncated``; anything else that fails is :class:`Damage`, reported as
    such with its byte offset, never taken for the end of the file: reading goes on at
    the next intact record (for a chunk: framed consistently and matching its CRC).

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
    damaged_ok
        Return damaged files too (the caller looks at ``damage``). By default damage that
        may have cost messages of ``topics`` raises; damage that cost none of them (an
        index, the summary, another channel's chunk) is only logged.

    Returns
    -------
    LogContents
        ``truncated`` is True when the file ended before its footer; the messages before
        that are all there. ``damage`` lists the damaged parts (their messages are missing).
        ``version`` is the file's format version.

    Raises
    ------
    CorruptLogError
        Without ``damaged_ok``, if damage may have cost messages of ``topics``: naming the
        file, the byte offset (and chunk), what is wrong and what was lost.
    RunLogError
        If the file is not MCAP, not a crystalbox log, of a format version not in
        :data:`READ_VERSIONS` or of another kind.
    OSError
        If the file cannot be opened.
    """
    path = Path(path)
    known = {**RUN_CHANNELS, **(channels or {})}
    wanted = None if topics is None else set(topics)
    # Read whole (a log is megabytes), not mapped: a file that shrinks under a map would kill the reader.
    reader = _LogReader(path, path.read_bytes(), kind, wanted, known)
    reader.read()
    if reader.found is None:
        raise RunLogError(f"{path} is not a crystalbox log: it {reader.torn or 'has no header'}")
    for damage in reader.damage:
        if not damaged_ok and damage.loses(wanted):
            raise CorruptLogError(f"{path} is corrupt at {damage.describe()}"[:600])
        logger.warning("%s is corrupt at %s", path, damage.describe())
    if reader.truncated:
        logger.warning("%s %s: read %d complete message(s)", path, reader.torn, len(reader.messages))
    return LogContents(path=path, kind=reader.found[0], version=reader.found[1], messages=tuple(reader.messages),
                       metadata=MappingProxyType(reader.metadata), truncated=reader.truncated,
                       damage=tuple(reader.damage))


__all__ = [
    "ANALYSIS_LOG_NAME", "CHUNK_SIZE", "ChannelSpec", "CorruptLogError", "Damage", "Encoding", "LOG_FORMAT_VERSION",
    "LogContents", "LogKind",
    "LogWriter", "LoggedMessage", "NUMBERS", "PROFILE", "READ_VERSIONS", "RUN_CHANNELS", "RunLogError", "TREE",
    "analysis_log_path", "check_record", "decode", "encode", "read_log", "schemas",
]
