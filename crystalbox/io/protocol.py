"""Messages of the evaluation bus and their one msgpack codec.

Every message is a frozen dataclass with a schema name and a version; on the wire it is
one msgpack map::

    {"schema": "crystalbox.EvaluationRequest", "version": 1, "body": {...}}

Decoding enforces the payload size limit *before* unpacking, bounds msgpack's
container sizes and nesting, never uses pickle or eval, validates every field's type
and raises :class:`~crystalbox.errors.ProtocolError`. A problem is rebuilt through its
dataclasses, which check that its parts fit (lengths against N, sensors against the
network, finite numbers), so a decoded problem never makes an array shorter than it
says; how large a problem a receiver takes is the receiver's business
(:class:`crystalbox.io.limits.WorkerLimits`). Laws travel in their wire form
(:func:`~crystalbox.expression.law_to_wire`) and are validated against the problem's
primitives and the stricter of its tree limits and the receiver's by
:meth:`EvaluationRequest.laws` once the problem is known.

Problems are identified by :func:`problem_hash`, the sha256 of :func:`problem_to_wire`
(a canonical msgpack encoding: dataclasses as maps with sorted field names, enums by
value, floats as IEEE binary64, so the hash is exact and stable).

Messages
--------
``ProblemAnnouncement``   problem hash + canonical problem; the reply at ``problem/<hash>``.
``EvaluationRequest``     request id, problem hash, candidates (task id + wire law).
``EvaluationResult``      request id, problem hash, worker, duration, one ``CandidateResult`` each.
``ErrorReply``            request id, worker, :class:`ErrorCode`, message.
``FrontPublication``      a run's final front: run id, problem, generation, source, laws with costs.
``FrontReceipt``          a receiver's answer to a publication: run id, receiver, laws taken.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import math
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack

from ..errors import CrystalboxError, ProtocolError
from ..evaluation import Evaluation
from ..expression import ControlLaw, TreeLimits, law_from_wire, law_to_wire
from ..frequency import MeasureSettings
from ..front import FrontMember
from .keys import check_problem_hash, check_worker_id
from .limits import MAX_CANDIDATES
from ..model import OscillatorNetwork
from ..primitives import Primitives
from ..records import Form, Integer, RecordError, RecordLimits, codec
from ..problem import ConstantFit, Objectives, Problem
from ..simulation import KernelSettings, SimulationSettings

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4 * 1024 * 1024
MAX_TEXT = 4096
MAX_NESTING = 16
_SCHEMA_PREFIX = "crystalbox."


# ------------------------------------------------------------------------------ codec


def _unpack(data: object, max_bytes: int) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds the limit of {max_bytes}")
    limit = max(len(data), 1)  # no container can hold more entries than there are bytes
    try:
        return msgpack.unpackb(
            bytes(data), raw=False, strict_map_key=True, use_list=True,
            max_str_len=limit, max_bin_len=limit, max_array_len=limit, max_map_len=limit, max_ext_len=0,
        )
    except RecursionError:
        raise ProtocolError("payload nests too deeply") from None
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as error:
        raise ProtocolError(f"payload is not valid msgpack: {type(error).__name__}: {error}"[:300]) from None


def _pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _where(path: str) -> str:
    return path or "message"


def _str(value: object, path: str, *, max_len: int = MAX_TEXT) -> str:
    if not isinstance(value, str):
        raise ProtocolError(f"{_where(path)} must be a string, got {type(value).__name__}")
    if len(value) > max_len:
        raise ProtocolError(f"{_where(path)} is longer than {max_len} characters")
    return value


def _int(value: object, path: str, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{_where(path)} must be an integer, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        raise ProtocolError(f"{_where(path)} must be >= {minimum}, got {value}")
    return value


def _float(value: object, path: str, *, finite: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"{_where(path)} must be a number, got {type(value).__name__}")
    number = float(value)
    if finite and not math.isfinite(number):
        raise ProtocolError(f"{_where(path)} must be finite, got {number!r}")
    return number


def _list(value: object, path: str, *, max_len: int) -> list:
    if not isinstance(value, list):
        raise ProtocolError(f"{_where(path)} must be an array, got {type(value).__name__}")
    if len(value) > max_len:
        raise ProtocolError(f"{_where(path)} has {len(value)} entries, more than {max_len}")
    return value


def _map(value: object, path: str, keys: frozenset[str]) -> dict:
    if not isinstance(value, dict):
        raise ProtocolError(f"{_where(path)} must be a map, got {type(value).__name__}")
    if set(value) != keys:
        missing = sorted(keys - set(value))
        extra = sorted(map(str, set(value) - keys))
        raise ProtocolError(f"{_where(path)}: missing {missing}, unexpected {extra}"[:300])
    return value


class Message:
    """Mixin of every bus message: the envelope and the codec."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int] = PROTOCOL_VERSION

    def _body(self) -> dict:
        raise NotImplementedError

    @classmethod
    def _from_body(cls, body: dict) -> Message:
        raise NotImplementedError

    def to_bytes(self) -> bytes:
        """The message in its msgpack envelope."""
        return _pack({"schema": self.SCHEMA, "version": self.VERSION, "body": self._body()})

    @classmethod
    def from_bytes(cls, data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES):
        """Decode and validate a message of this class.

        Raises
        ------
        ProtocolError
            If the payload is too large, not msgpack, of another schema or version, or
            any field has the wrong type or shape.
        """
        return decode_message(data, max_bytes=max_bytes, expect=(cls,))


def _envelope(obj: object) -> tuple[str, int, object]:
    if not isinstance(obj, dict):
        raise ProtocolError(f"message must be a map, got {type(obj).__name__}")
    envelope = _map(obj, "envelope", frozenset({"schema", "version", "body"}))
    schema = _str(envelope["schema"], "schema", max_len=128)
    version = _int(envelope["version"], "version")
    return schema, version, envelope["body"]


def decode_message(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES,
                   expect: tuple[type[Message], ...] | None = None) -> Message:
    """Decode any bus message (or, with ``expect``, only those classes).

    Raises
    ------
    ProtocolError
        As :meth:`Message.from_bytes`; an unknown version says so, so a worker can
        answer with :attr:`ErrorCode.UNKNOWN_VERSION`.
    """
    schema, version, body = _envelope(_unpack(data, max_bytes))
    kinds = expect if expect is not None else tuple(SCHEMAS.values())
    for kind in kinds:
        if kind.SCHEMA == schema:
            if version != kind.VERSION:
                raise UnknownVersion(f"{schema} version {version} is not supported (this side speaks {kind.VERSION})")
            try:
                return kind._from_body(body)
            except RecursionError:
                raise ProtocolError(f"{schema}: body nests too deeply") from None
    names = ", ".join(kind.SCHEMA for kind in kinds)
    raise ProtocolError(f"unexpected schema {schema!r:.80}; expected {names}")


class UnknownVersion(ProtocolError):
    """A message of a known schema but a version this side does not speak."""


# ------------------------------------------------------------------------------ problem


_PROBLEM_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (Problem, OscillatorNetwork, Primitives, SimulationSettings, KernelSettings,
                MeasureSettings, Objectives, TreeLimits, ConstantFit)
}


def problem_to_wire(problem: Problem) -> dict:
    """The canonical plain-data form of a problem (sorted keys, enums by value)."""
    return _canonical(problem)


def _canonical(value: object) -> object:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: dict[str, object] = {"type": type(value).__name__}
        for field in sorted(dataclasses.fields(value), key=lambda f: f.name):
            item = getattr(value, field.name)
            # Fields added after problems were first hashed are left out at their default,
            # so that those problems keep their hash (model.WIRE_OMIT_DEFAULT).
            if field.metadata.get("wire_omit_default") and item == field.default:
                continue
            out["f." + field.name] = _canonical(item)
        return out
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [_canonical(item) for item in value]
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        return float(value)
    raise TypeError(f"cannot encode {type(value).__name__} canonically")


def problem_hash(problem: Problem) -> str:
    """sha256 (hex) of the canonical msgpack encoding of a problem."""
    return hashlib.sha256(_pack(problem_to_wire(problem))).hexdigest()


def problem_from_wire(obj: object) -> Problem:
    """Rebuild a problem from :func:`problem_to_wire`, validating every field.

    Raises
    ------
    ProtocolError
        On any deviation, including values the dataclasses themselves reject.
    """
    try:
        problem = _rebuild(obj, Problem, "problem", 0)
    except ProtocolError:
        raise
    except (CrystalboxError, ValueError, TypeError) as error:
        raise ProtocolError(f"problem is invalid: {error}"[:300]) from None
    return problem


def _rebuild(obj: object, hint: object, path: str, depth: int) -> object:
    if depth > MAX_NESTING:
        raise ProtocolError(f"{path} nests too deeply")
    origin = typing.get_origin(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(obj, dict) or obj.get("type") != hint.__name__:
            raise ProtocolError(f"{path} must be a {hint.__name__} map")
        fields = {f.name: f for f in dataclasses.fields(hint)}
        optional = {"f." + name for name, field in fields.items() if field.metadata.get("wire_omit_default")}
        present = optional & set(obj)
        _map(obj, path, frozenset({"type"} | present | {"f." + name for name in fields} - (optional - present)))
        hints = typing.get_type_hints(hint)
        values = {
            name: _rebuild(obj["f." + name], hints[name], f"{path}.{name}", depth + 1)
            for name, field in fields.items()
            if "f." + name in obj or not field.metadata.get("wire_omit_default")
        }
        return hint(**values)
    if origin in (types.UnionType, typing.Union):
        options = typing.get_args(hint)
        if obj is None and type(None) in options:
            return None
        (kind,) = [option for option in options if option is not type(None)]
        return _rebuild(obj, kind, path, depth)
    if origin is tuple:
        args = typing.get_args(hint)
        items = _list(obj, path, max_len=100_000)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_rebuild(item, args[0], f"{path}[{i}]", depth + 1) for i, item in enumerate(items))
        raise ProtocolError(f"{path}: unsupported tuple type")
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(obj)
        except ValueError:
            raise ProtocolError(f"{path} must be one of {[m.value for m in hint]}, got {obj!r:.60}") from None
    if hint is float:
        return _float(obj, path)
    if hint is bool:
        if not isinstance(obj, bool):
            raise ProtocolError(f"{path} must be a boolean")
        return obj
    if hint is int:
        return _int(obj, path)
    if hint is str:
        return _str(obj, path)
    raise ProtocolError(f"{path}: unsupported field type {hint!r}")


# ------------------------------------------------------------------------------ messages



def stricter_limits(sender: TreeLimits, receiver: TreeLimits | None) -> TreeLimits:
    """Each of the sender's tree limits capped by the receiver's (``receiver`` None: the sender's)."""
    if receiver is None:
        return sender
    return TreeLimits(max_nodes=min(sender.max_nodes, receiver.max_nodes),
                      max_height=min(sender.max_height, receiver.max_height),
                      max_bytes=min(sender.max_bytes, receiver.max_bytes))


def _laws_from_wire(builders: Sequence[tuple[str, Callable[[], ControlLaw]]]) -> list[ControlLaw]:
    """Laws a peer sent, each built (and so validated) by its ``(label, build)`` pair.

    Raises
    ------
    ProtocolError
        Naming the first law whose build failed, by its label.
    """
    laws = []
    for label, build in builders:
        try:
            laws.append(build())
        except (CrystalboxError, ValueError, TypeError, RecursionError) as error:
            raise ProtocolError(f"{label}: {error}"[:300]) from None
    return laws


@dataclass(frozen=True, slots=True, kw_only=True)
class ProblemAnnouncement(Message):
    """A problem and its content hash, served at ``crystalbox/problem/<hash>``."""

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "ProblemAnnouncement"
    problem_hash: str
    problem: Problem

    @classmethod
    def of(cls, problem: Problem) -> ProblemAnnouncement:
        return cls(problem_hash=problem_hash(problem), problem=problem)

    def _body(self) -> dict:
        return {"problem_hash": self.problem_hash, "problem": problem_to_wire(self.problem)}

    @classmethod
    def _from_body(cls, body: object) -> ProblemAnnouncement:
        body = _map(body, "body", frozenset({"problem_hash", "problem"}))
        announced = check_problem_hash(body["problem_hash"])
        problem = problem_from_wire(body["problem"])
        actual = problem_hash(problem)
        if actual != announced:
            raise ProtocolError(f"problem hashes to {actual}, announced as {announced}")
        return cls(problem_hash=announced, problem=problem)


@dataclass(frozen=True, slots=True, kw_only=True)
class Candidate:
    """One law to evaluate, in wire form, with the dispatcher's task id."""

    task_id: int
    law: dict

    @classmethod
    def of(cls, task_id: int, law: ControlLaw) -> Candidate:
        return cls(task_id=task_id, law=law_to_wire(law))


@dataclass(frozen=True, slots=True, kw_only=True)
class EvaluationRequest(Message):
    """A batch of candidates for one problem, known to the worker by hash only."""

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "EvaluationRequest"
    request_id: int
    problem_hash: str
    candidates: tuple[Candidate, ...]

    def _body(self) -> dict:
        return {
            "request_id": self.request_id,
            "problem_hash": self.problem_hash,
            "candidates": [[c.task_id, c.law] for c in self.candidates],
        }

    @classmethod
    def _from_body(cls, body: object) -> EvaluationRequest:
        body = _map(body, "body", frozenset({"request_id", "problem_hash", "candidates"}))
        candidates = []
        for i, item in enumerate(_list(body["candidates"], "candidates", max_len=MAX_CANDIDATES)):
            pair = _list(item, f"candidates[{i}]", max_len=2)
            if len(pair) != 2:
                raise ProtocolError(f"candidates[{i}] must be [task_id, law]")
            if not isinstance(pair[1], dict):
                raise ProtocolError(f"candidates[{i}] law must be a map, got {type(pair[1]).__name__}")
            candidates.append(Candidate(task_id=_int(pair[0], f"candidates[{i}].task_id", minimum=0), law=pair[1]))
        return cls(
            request_id=_int(body["request_id"], "request_id", minimum=0),
            problem_hash=check_problem_hash(body["problem_hash"]),
            candidates=tuple(candidates),
        )

    def laws(self, problem: Problem, limits: TreeLimits | None = None) -> list[ControlLaw]:
        """The candidates' laws, validated against the problem's primitives and tree limits.

        Parameters
        ----------
        problem
            The problem the request names.
        limits
            The receiver's own tree limits: a law must then pass both these and the
            problem's (the stricter of each), since the problem is the sender's word.

        Raises
        ------
        ProtocolError
            Naming the first invalid candidate.
        """
        bounds = stricter_limits(problem.limits, limits)
        return _laws_from_wire([
            (f"candidate {i} (task {c.task_id})",
             lambda c=c: law_from_wire(c.law, problem.primitives, bounds))
            for i, c in enumerate(self.candidates)])


_EVALUATION = codec(Evaluation)
#: What a receiver accepts in a result (every field of it is checked against these).
RESULT_LIMITS = RecordLimits(max_items=1024, max_text=MAX_TEXT, max_name=128)
_TASK_ID = Integer(minimum=0)


@dataclass(frozen=True, slots=True, kw_only=True)
class CandidateResult:
    """The score of one candidate: its task id and the :class:`Evaluation`'s fields, the law as its constants.

    On the wire ``[task_id, *fields]`` in :class:`Evaluation`'s field order
    (:func:`crystalbox.records.codec`); ``values`` holds the decoded fields by name, the
    law as the (optimised) constants the worker returned, until :meth:`evaluation`
    binds them to the tree the receiver sent.
    """

    task_id: int
    values: Mapping[str, Any]

    @classmethod
    def of(cls, task_id: int, evaluation: Evaluation) -> CandidateResult:
        return cls(task_id=task_id, values=_EVALUATION.values_of(evaluation))

    @property
    def costs(self) -> tuple[float, ...]:
        return self.values["costs"]

    @property
    def omega(self) -> tuple[float, ...]:
        return self.values["omega"]

    @property
    def amplitude(self) -> tuple[float, ...]:
        return self.values["amplitude"]

    @property
    def constants(self) -> tuple[tuple[str, float], ...]:
        return self.values["law"]

    def evaluation(self, law: ControlLaw) -> Evaluation:
        """The :class:`Evaluation` of ``law`` (the tree sent) with the returned constants."""
        return _EVALUATION.build(self.values, law=law)

    def _wire(self) -> list:
        return [self.task_id, *_EVALUATION.encode(self.values, Form.WIRE)]

    @classmethod
    def _from_wire(cls, item: object, path: str) -> CandidateResult:
        fields = _list(item, path, max_len=1 + len(_EVALUATION.fields))
        if not fields:
            raise ProtocolError(f"{path} must be [task_id, {', '.join(_EVALUATION.keys)}]")
        try:
            return cls(task_id=_TASK_ID.decode(fields[0], f"{path}.task_id", RESULT_LIMITS, Form.WIRE),
                       values=_EVALUATION.decode(fields[1:], path, limits=RESULT_LIMITS, form=Form.WIRE))
        except RecordError as error:
            raise ProtocolError(str(error)[:300]) from None


@dataclass(frozen=True, slots=True, kw_only=True)
class EvaluationResult(Message):
    """A worker's answer to an :class:`EvaluationRequest`: one result per candidate."""

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "EvaluationResult"
    request_id: int
    problem_hash: str
    worker: str
    duration: float  # seconds the worker spent on the request, fetch included
    results: tuple[CandidateResult, ...]

    def _body(self) -> dict:
        return {"request_id": self.request_id, "problem_hash": self.problem_hash, "worker": self.worker,
                "duration": self.duration, "results": [r._wire() for r in self.results]}

    @classmethod
    def _from_body(cls, body: object) -> EvaluationResult:
        body = _map(body, "body", frozenset({"request_id", "problem_hash", "worker", "duration", "results"}))
        items = _list(body["results"], "results", max_len=MAX_CANDIDATES)
        return cls(
            request_id=_int(body["request_id"], "request_id", minimum=0),
            problem_hash=check_problem_hash(body["problem_hash"]),
            worker=check_worker_id(body["worker"]),
            duration=_float(body["duration"], "duration", finite=True),
            results=tuple(CandidateResult._from_wire(item, f"results[{i}]") for i, item in enumerate(items)),
        )


class ErrorCode(enum.StrEnum):
    """Why a worker refused a request."""

    MALFORMED = "malformed"  # not a valid request message
    UNKNOWN_VERSION = "unknown_version"  # a request of a protocol version the worker does not speak
    UNKNOWN_PROBLEM = "unknown_problem"  # the problem could not be fetched by its hash
    # the problem was fetched but is invalid, or beyond the worker's limits; the message names the field
    PROBLEM_REJECTED = "problem_rejected"
    INVALID_LAW = "invalid_law"  # a candidate fails validation against the problem
    # the request's simulations × max_steps × step terms exceed the worker's --max-request-work; the message
    # names the numbers
    REQUEST_TOO_LARGE = "request_too_large"
    # the worker's inbox is full: the request was not read (request_id -1) and may be sent again, elsewhere or later
    BUSY = "busy"
    INTERNAL = "internal"  # a bug in the worker, or memory exhausted while evaluating; the message says more


@dataclass(frozen=True, slots=True, kw_only=True)
class ErrorReply(Message):
    """A refused request: ``request_id`` is -1 when the request could not be read."""

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "ErrorReply"
    request_id: int
    worker: str
    code: ErrorCode
    message: str

    def _body(self) -> dict:
        return {"request_id": self.request_id, "worker": self.worker, "code": self.code.value,
                "message": self.message[:MAX_TEXT]}

    @classmethod
    def _from_body(cls, body: object) -> ErrorReply:
        body = _map(body, "body", frozenset({"request_id", "worker", "code", "message"}))
        try:
            code = ErrorCode(body["code"])
        except ValueError:
            raise ProtocolError(f"unknown error code {body['code']!r:.60}") from None
        return cls(request_id=_int(body["request_id"], "request_id", minimum=-1),
                   worker=check_worker_id(body["worker"]), code=code, message=_str(body["message"], "message"))


class FrontSource(enum.StrEnum):
    """Who published a front: a run as it ended, or ``crystalbox replay --publish`` from a log."""

    RUN = "run"
    REPLAY = "replay"


MAX_FRONT = 1024
_FRONT_MEMBER = codec(FrontMember)
#: What a receiver accepts in a published front's member; a tree may have as many tokens as
#: the published problem's tree limits allow (then checked against them by ``control_laws``).
FRONT_LIMITS = RecordLimits(max_items=1024, max_text=MAX_TEXT, max_name=128)


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontPublication(Message):
    """A run's final front, pushed to ``crystalbox/front`` when a run ends (or by a replay).

    ``run_log`` is the path of the run's ``run.mcap`` on the publisher's host (or None):
    a label for reports, which a receiver never uses as a path (any publisher could name
    any file).
    """

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "FrontPublication"
    # Version 2: each law is :class:`~crystalbox.front.FrontMember`'s wire form
    # ([law, tree, length, constants, costs, flags]); version 1 sent [tree, infix, costs, flags].
    VERSION: ClassVar[int] = 2
    run_id: str
    problem_hash: str
    problem: Problem
    generation: int  # the last generation told (-1 if none)
    source: FrontSource
    laws: tuple[FrontMember, ...]
    run_log: str | None = None

    @classmethod
    def of(cls, *, run_id: str, problem: Problem, generation: int, source: FrontSource,
           laws: Sequence[tuple[ControlLaw, Sequence[float], Sequence[str]]],
           run_log: str | None = None) -> FrontPublication:
        """From (law, costs, flags) triples; the infix is computed here."""
        return cls(run_id=run_id, problem_hash=problem_hash(problem), problem=problem, generation=generation,
                   source=FrontSource(source), run_log=run_log,
                   laws=tuple(FrontMember.of(law, costs, flags) for law, costs, flags in laws))

    def control_laws(self, limits: TreeLimits | None = None) -> list[ControlLaw]:
        """The front's laws, validated against the problem's primitives and tree limits.

        ``limits``: the receiver's own tree limits; a law must then pass the stricter of
        these and the published problem's (as :meth:`EvaluationRequest.laws`).

        Raises
        ------
        ProtocolError
            Naming the first invalid law, or one whose length or constants disagree with its tree.
        """
        bounds = stricter_limits(self.problem.limits, limits)
        return _laws_from_wire([
            (f"front law {i}", lambda item=item: item.control_law(self.problem.primitives, bounds))
            for i, item in enumerate(self.laws)])

    def _body(self) -> dict:
        return {"run_id": self.run_id, "problem_hash": self.problem_hash, "problem": problem_to_wire(self.problem),
                "generation": self.generation, "source": self.source.value, "run_log": self.run_log,
                "laws": [_FRONT_MEMBER.to_record(item, Form.WIRE) for item in self.laws]}

    @classmethod
    def _from_body(cls, body: object) -> FrontPublication:
        body = _map(body, "body", frozenset({"run_id", "problem_hash", "problem", "generation", "source", "run_log",
                                             "laws"}))
        announced = check_problem_hash(body["problem_hash"])
        problem = problem_from_wire(body["problem"])
        if problem_hash(problem) != announced:
            raise ProtocolError(f"problem hashes to {problem_hash(problem)}, published as {announced}")
        try:
            source = FrontSource(body["source"])
        except ValueError:
            raise ProtocolError(f"unknown front source {body['source']!r:.40}") from None
        limits = dataclasses.replace(FRONT_LIMITS, max_items=max(FRONT_LIMITS.max_items, problem.limits.max_nodes))
        try:
            laws = [_FRONT_MEMBER.from_record(item, f"laws[{i}]", limits=limits, form=Form.WIRE)
                    for i, item in enumerate(_list(body["laws"], "laws", max_len=MAX_FRONT))]
        except RecordError as error:
            raise ProtocolError(str(error)[:300]) from None
        run_log = body["run_log"]
        publication = cls(run_id=_str(body["run_id"], "run_id", max_len=128), problem_hash=announced,
                          problem=problem, generation=_int(body["generation"], "generation", minimum=-1),
                          source=source, laws=tuple(laws),
                          run_log=None if run_log is None else _str(run_log, "run_log"))
        publication.control_laws()  # reject laws that break the problem's primitives or limits here
        return publication


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontReceipt(Message):
    """A receiver's answer to a :class:`FrontPublication`: it took ``laws`` laws of run ``run_id``."""

    SCHEMA: ClassVar[str] = _SCHEMA_PREFIX + "FrontReceipt"
    run_id: str
    receiver: str
    laws: int

    def _body(self) -> dict:
        return {"run_id": self.run_id, "receiver": self.receiver, "laws": self.laws}

    @classmethod
    def _from_body(cls, body: object) -> FrontReceipt:
        body = _map(body, "body", frozenset({"run_id", "receiver", "laws"}))
        return cls(run_id=_str(body["run_id"], "run_id", max_len=128), receiver=check_worker_id(body["receiver"]),
                   laws=_int(body["laws"], "laws", minimum=0))


SCHEMAS: dict[str, type[Message]] = {
    kind.SCHEMA: kind for kind in (ProblemAnnouncement, EvaluationRequest, EvaluationResult, ErrorReply,
                                   FrontPublication, FrontReceipt)
}
