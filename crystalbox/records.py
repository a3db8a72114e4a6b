"""Records as data: one codec per record type, and the one convention for numbers JSON cannot spell.

JSON has no NaN or infinity. Everywhere crystalbox writes JSON (the run and analysis
logs, ``front.json``, every ``--json``), a non-finite float is the string ``"nan"``,
``"inf"`` or ``"-inf"``: lossless, so that a log read back gives the same floats (an
unmeasured frequency stays NaN, a diverged residual stays infinite), and a finite float
is written by ``repr`` and read back exactly. msgpack carries floats natively.

A record type is a frozen dataclass whose fields declare their kind in their metadata
(:func:`record_field`); :func:`codec` derives everything else from those declarations, so
that a new field is one edit::

    @dataclass(frozen=True, slots=True, kw_only=True)
    class Sample:
        t: float = record_field(Number())
        flags: tuple[str, ...] = record_field(Array(Text(name=True)))

    codec(Sample).to_record(sample)                  # JSON data, maps by key
    codec(Sample).to_record(sample, Form.WIRE)       # msgpack data, a positional array
    codec(Sample).from_record(data, "sample")        # checked against the receiver's limits
    codec(Sample).schema()                           # the JSON Schema of the JSON form

Decoding trusts nothing: every value is checked for its type and against the limits the
*receiver* passes (:class:`RecordLimits`), and a :class:`RecordError` names the field's
path (``results[3].omega[1]: expected a number, got str``). A field may carry only part
of its value when the receiver holds the rest: :class:`FittedConstants` sends a control
law as its constants, and the receiver, who sent the tree, binds it back
(``from_record(data, where, law=sent)``).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

from .errors import CrystalboxError

#: JSON Schema of one number in this convention.
NUMBER_SCHEMA = {"type": ["number", "string"], "description": "a float; non-finite as \"nan\", \"inf\" or \"-inf\""}

_NON_FINITE = ("nan", "inf", "-inf")


def json_number(value: float) -> float | str:
    """A float for JSON: finite as is, else ``"nan"``, ``"inf"`` or ``"-inf"``."""
    value = float(value)
    return value if math.isfinite(value) else str(value)


def number_from_json(value: object, where: str, *, legacy_null: bool = False) -> float:
    """The inverse of :func:`json_number` (msgpack's native non-finite floats pass too).

    Parameters
    ----------
    value
        A decoded JSON or msgpack value.
    where
        Where the value was read, for the error message.
    legacy_null
        Read ``null`` as NaN: version-1 analysis records wrote non-finite numbers so.

    Raises
    ------
    RecordError
        On anything but a number or one of the three strings (a ``ValueError``).
    """
    if isinstance(value, bool):
        raise RecordError(f"{where}: expected a number, got a boolean")
    if isinstance(value, (int, float)):
        return float(value)
    if value in _NON_FINITE:
        return float(value)
    if value is None and legacy_null:
        return math.nan
    raise RecordError(f"{where}: expected a number, got {value!r:.60}")


def json_data(value: Any) -> Any:
    """Plain data for JSON: every float through :func:`json_number`, tuples as lists, maps as dicts.

    For records assembled by hand (the analysis service's); declared record types use
    :meth:`RecordCodec.to_record`.
    """
    if isinstance(value, float):
        return json_number(value)
    if isinstance(value, Mapping):
        return {key: json_data(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_data(item) for item in value]
    return value


class RecordError(CrystalboxError, ValueError):
    """A record cannot be decoded; the message starts with the path of the field at fault."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordLimits:
    """What a receiver accepts: the bounds every decoded value is checked against.

    Parameters
    ----------
    max_items
        Entries of any array or map.
    max_text
        Characters of free text (a message).
    max_name
        Characters of a name or a code (a flag, a penalty reason, a constant's name).
    """

    max_items: int = 1024
    max_text: int = 4096
    max_name: int = 128


LIMITS = RecordLimits()


class Form(enum.Enum):
    """The two shapes of a record."""

    JSON = "json"  # a map by key, non-finite floats as strings: logs, front.json, --json
    WIRE = "wire"  # a positional array in field order, floats native: the msgpack bus


# ------------------------------------------------------------------------------ kinds


class Kind:
    """How one field's value is encoded, checked and described; subclasses are frozen dataclasses.

    ``encode`` takes the *unbound* value (:meth:`unbind`), ``decode`` returns it, and
    :meth:`bind` completes it with what the receiver holds (``context`` names that).
    """

    context: ClassVar[str | None] = None

    def encode(self, value: Any, form: Form) -> Any:
        raise NotImplementedError

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> Any:
        raise NotImplementedError

    def schema(self) -> dict:
        raise NotImplementedError

    def unbind(self, value: Any) -> Any:
        return value

    def bind(self, value: Any, given: Any) -> Any:
        return value


@dataclass(frozen=True, slots=True)
class Number(Kind):
    """A float; ``finite`` refuses NaN and infinities."""

    finite: bool = False

    def encode(self, value: float, form: Form) -> float | str:
        return json_number(value) if form is Form.JSON else float(value)

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> float:
        if form is Form.WIRE and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise RecordError(f"{where}: expected a number, got {type(value).__name__}")  # msgpack has real NaN
        number = number_from_json(value, where)
        if self.finite and not math.isfinite(number):
            raise RecordError(f"{where}: expected a finite number, got {number!r}")
        return number

    def schema(self) -> dict:
        return {"type": "number"} if self.finite else dict(NUMBER_SCHEMA)


@dataclass(frozen=True, slots=True)
class Integer(Kind):
    """An integer (not a boolean), at least ``minimum`` if given."""

    minimum: int | None = None

    def encode(self, value: int, form: Form) -> int:
        return int(value)

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecordError(f"{where}: expected an integer, got {type(value).__name__}")
        if self.minimum is not None and value < self.minimum:
            raise RecordError(f"{where}: must be >= {self.minimum}, got {value}")
        return value

    def schema(self) -> dict:
        return {"type": "integer"} if self.minimum is None else {"type": "integer", "minimum": self.minimum}


@dataclass(frozen=True, slots=True)
class Text(Kind):
    """A string: a name or code (``name=True``, at most ``max_name`` characters) or free text (``max_text``)."""

    name: bool = False

    def encode(self, value: str, form: Form) -> str:
        return value

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> str:
        if not isinstance(value, str):
            raise RecordError(f"{where}: expected a string, got {type(value).__name__}")
        limit = limits.max_name if self.name else limits.max_text
        if len(value) > limit:
            raise RecordError(f"{where}: longer than {limit} characters")
        return value

    def schema(self) -> dict:
        return {"type": "string"}


@dataclass(frozen=True, slots=True)
class Nullable(Kind):
    """``None`` or a value of ``kind``."""

    kind: Kind

    def encode(self, value: Any, form: Form) -> Any:
        return None if value is None else self.kind.encode(value, form)

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> Any:
        return None if value is None else self.kind.decode(value, where, limits, form)

    def schema(self) -> dict:
        inner = self.kind.schema()
        types = inner["type"] if isinstance(inner["type"], list) else [inner["type"]]
        return {**inner, "type": [*types, "null"]}


def _array(value: object, where: str, limits: RecordLimits) -> list:
    if not isinstance(value, list):
        raise RecordError(f"{where}: expected an array, got {type(value).__name__}")
    if len(value) > limits.max_items:
        raise RecordError(f"{where}: {len(value)} entries, more than {limits.max_items}")
    return value


@dataclass(frozen=True, slots=True)
class Array(Kind):
    """A tuple of values of ``item``, at most ``max_items`` of them."""

    item: Kind

    def encode(self, value: Any, form: Form) -> list:
        return [self.item.encode(entry, form) for entry in value]

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> tuple:
        return tuple(self.item.decode(entry, f"{where}[{i}]", limits, form)
                     for i, entry in enumerate(_array(value, where, limits)))

    def schema(self) -> dict:
        return {"type": "array", "items": self.item.schema()}


@dataclass(frozen=True, slots=True)
class Constants(Kind):
    """Named constants, a tuple of ``(name, value)`` pairs: ``{name: value}`` in JSON, ``[[name, value], ...]`` on the wire.

    Values are finite and names at most ``max_name`` characters.
    """

    def encode(self, value: tuple[tuple[str, float], ...], form: Form) -> Any:
        if form is Form.JSON:
            return {name: float(number) for name, number in value}
        return [[name, float(number)] for name, number in value]

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> tuple[tuple[str, float], ...]:
        name, number = Text(name=True), Number(finite=True)
        if form is Form.JSON:
            if not isinstance(value, dict):
                raise RecordError(f"{where}: expected a map, got {type(value).__name__}")
            if len(value) > limits.max_items:
                raise RecordError(f"{where}: {len(value)} entries, more than {limits.max_items}")
            pairs = [(name.decode(key, f"{where} name", limits, form),
                      number.decode(item, f"{where}.{key}", limits, form)) for key, item in value.items()]
        else:
            pairs = []
            for i, pair in enumerate(_array(value, where, limits)):
                if not isinstance(pair, list) or len(pair) != 2:
                    raise RecordError(f"{where}[{i}]: expected [name, value]")
                pairs.append((name.decode(pair[0], f"{where}[{i}].name", limits, form),
                              number.decode(pair[1], f"{where}[{i}].value", limits, form)))
        return tuple(pairs)

    def schema(self) -> dict:
        return {"type": "object", "additionalProperties": {"type": "number"}, "description": "{name: value}"}


@dataclass(frozen=True, slots=True)
class FittedConstants(Constants):
    """A control law carried as its constants only (:class:`Constants`); the receiver holds the tree and binds it.

    Decoding needs ``law=`` (the tree sent), whose constants it replaces.
    """

    context: ClassVar[str | None] = "law"

    def unbind(self, value: Any) -> tuple[tuple[str, float], ...]:
        return tuple(value.constants)

    def bind(self, value: tuple[tuple[str, float], ...], given: Any) -> Any:
        return given.with_constants(dict(value))

    def schema(self) -> dict:
        return {"type": "object", "additionalProperties": {"type": "number"},
                "description": "the law's constants, {name: value}"}


# ------------------------------------------------------------------------------ codec


_METADATA_KEY = "crystalbox.record"


@dataclass(frozen=True, slots=True)
class RecordField:
    """One declared field: the dataclass attribute, its key in the record, its kind."""

    name: str
    key: str
    kind: Kind
    description: str | None = None


def record_field(kind: Kind, *, key: str | None = None, description: str | None = None) -> Any:
    """A dataclass field (no default) declaring its record kind, its key (default: its name) and a description.

    Use as ``omega: tuple[float, ...] = record_field(Array(Number()))``.
    """
    return dataclasses.field(metadata={_METADATA_KEY: (kind, key, description)})


@dataclass(frozen=True, slots=True)
class RecordCodec:
    """The codec of one record type, derived from its field declarations (:func:`codec`)."""

    type: type
    fields: tuple[RecordField, ...]

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(field.key for field in self.fields)

    def values_of(self, value: Any) -> Mapping[str, Any]:
        """The record's values by field name, unbound (a law carried as its constants)."""
        return MappingProxyType({field.name: field.kind.unbind(getattr(value, field.name)) for field in self.fields})

    def encode(self, values: Mapping[str, Any], form: Form = Form.JSON) -> dict | list:
        """Unbound values (:meth:`values_of`, :meth:`decode`) as plain data."""
        if form is Form.WIRE:
            return [field.kind.encode(values[field.name], form) for field in self.fields]
        return {field.key: field.kind.encode(values[field.name], form) for field in self.fields}

    def to_record(self, value: Any, form: Form = Form.JSON) -> dict | list:
        """An instance as plain data: a map by key (JSON) or a positional array (wire)."""
        return self.encode(self.values_of(value), form)

    def decode(self, data: object, where: str, *, limits: RecordLimits = LIMITS,
               form: Form = Form.JSON) -> Mapping[str, Any]:
        """Checked, unbound values by field name, from plain data.

        A JSON map must hold every key (other keys are left to the caller: a record may
        sit inside a larger one); a wire array must have exactly one entry per field.

        Raises
        ------
        RecordError
            Naming the path of the first bad value.
        """
        if form is Form.WIRE:
            if not isinstance(data, list):
                raise RecordError(f"{where}: expected an array, got {type(data).__name__}")
            if len(data) != len(self.fields):
                raise RecordError(f"{where}: expected {len(self.fields)} fields, got {len(data)}")
            items = data
        else:
            if not isinstance(data, Mapping):
                raise RecordError(f"{where}: expected a map, got {type(data).__name__}")
            missing = [key for key in self.keys if key not in data]
            if missing:
                raise RecordError(f"{where}: missing {', '.join(missing)}")
            items = [data[key] for key in self.keys]
        return MappingProxyType({field.name: field.kind.decode(item, f"{where}.{field.key}", limits, form)
                                 for field, item in zip(self.fields, items, strict=True)})

    def build(self, values: Mapping[str, Any], **given: Any) -> Any:
        """The instance from unbound values and what the receiver holds (e.g. ``law=`` the tree sent).

        Raises
        ------
        TypeError
            If a field needs a value that was not given.
        """
        bound = {}
        for field in self.fields:
            value = values[field.name]
            if field.kind.context is not None:
                if field.kind.context not in given:
                    raise TypeError(f"{self.type.__name__}.{field.name} needs {field.kind.context}=")
                value = field.kind.bind(value, given[field.kind.context])
            bound[field.name] = value
        return self.type(**bound)

    def from_record(self, data: object, where: str, *, limits: RecordLimits = LIMITS, form: Form = Form.JSON,
                    **given: Any) -> Any:
        """:meth:`decode` then :meth:`build`.

        Raises
        ------
        RecordError
            Naming the path of the first bad value.
        """
        return self.build(self.decode(data, where, limits=limits, form=form), **given)

    def properties(self) -> dict[str, dict]:
        """The JSON Schema of each key of the JSON form."""
        return {field.key: {**field.kind.schema(), **({"description": field.description} if field.description
                                                       else {})}
                for field in self.fields}

    def schema(self, title: str | None = None) -> dict:
        """The JSON Schema of the JSON form (every key required)."""
        schema = {"type": "object", "required": list(self.keys), "properties": self.properties()}
        return schema if title is None else {"title": title, **schema}


@functools.cache
def codec(record_type: type) -> RecordCodec:
    """The codec of a record type: every field of the frozen dataclass must be declared with :func:`record_field`.

    Raises
    ------
    TypeError
        If ``record_type`` is not a dataclass or a field lacks its declaration.
    """
    if not (isinstance(record_type, type) and dataclasses.is_dataclass(record_type)):
        raise TypeError(f"{record_type!r} is not a dataclass")
    fields = []
    for field in dataclasses.fields(record_type):
        if _METADATA_KEY not in field.metadata:
            raise TypeError(f"{record_type.__name__}.{field.name} is not declared with record_field()")
        kind, key, description = field.metadata[_METADATA_KEY]
        fields.append(RecordField(name=field.name, key=key or field.name, kind=kind, description=description))
    return RecordCodec(type=record_type, fields=tuple(fields))


__all__ = [
    "Array", "Constants", "FittedConstants", "Form", "Integer", "Kind", "LIMITS", "NUMBER_SCHEMA", "Number",
    "Nullable", "RecordCodec", "RecordError", "RecordField", "RecordLimits", "Text", "codec", "json_data", "json_number",
    "number_from_json", "record_field",
]
