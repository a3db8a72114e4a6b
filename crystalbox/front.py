"""A member of a final front as a record: the one declaration behind ``front.json``, /front and the bus.

A scored law of the front is written in three places: ``front.json``, the run log's
/front message (the same records) and :class:`~crystalbox.io.protocol.FrontPublication`
on the bus. All three are :func:`~crystalbox.records.codec` of :class:`FrontMember`, so
that a field added here is in all of them, with its schema and its checks::

    member = FrontMember.of(law, costs, flags)
    codec(FrontMember).to_record(member)               # {"law", "tree", "length", "constants", "costs", "flags"}
    codec(FrontMember).to_record(member, Form.WIRE)    # the same fields, positional, for msgpack
    codec(FrontMember).from_record(data, "front[0]")   # every field checked against the receiver's limits
    member.control_law(primitives, limits)             # the tree rebuilt and checked against the other fields

The infix, the length and the constants repeat what the tree holds, for people reading
``front.json``; :meth:`FrontMember.control_law` checks that length and constants agree
with the tree. The infix is not compared: it is a rendering, and a log written by an
earlier printer must still read.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .expression import ControlLaw, TreeLimits, law_from_wire, law_to_wire, to_infix
from .primitives import Primitives
from .records import Array, Constants, Form, Integer, Kind, Number, RecordError, RecordLimits, Text, record_field


@dataclass(frozen=True, slots=True)
class WireTree(Kind):
    """A law's wire form (:func:`~crystalbox.expression.law_to_wire`), ``{"tokens": [...], "constants": {...}}``.

    Decoding checks the shape only (tokens are names or numbers, constants finite), at
    most ``max_items`` tokens; whether the tokens make a law of the problem is
    :func:`~crystalbox.expression.law_from_wire`'s to check, against the problem's primitives
    and tree limits. The value is the map itself (the same in both forms).
    """

    def encode(self, value: Mapping[str, Any], form: Form) -> dict:
        return {"tokens": list(value["tokens"]), "constants": dict(value["constants"])}

    def decode(self, value: object, where: str, limits: RecordLimits, form: Form) -> dict:
        if not isinstance(value, dict):
            raise RecordError(f"{where}: expected a map, got {type(value).__name__}")
        if set(value) != {"tokens", "constants"}:
            raise RecordError(f"{where}: expected the keys tokens and constants, got "
                              f"{', '.join(sorted(map(str, value)))}"[:300])
        tokens = value["tokens"]
        if not isinstance(tokens, list):
            raise RecordError(f"{where}.tokens: expected an array, got {type(tokens).__name__}")
        if len(tokens) > limits.max_items:
            raise RecordError(f"{where}.tokens: {len(tokens)} entries, more than {limits.max_items}")
        name, number = Text(name=True), Number(finite=True)
        for i, token in enumerate(tokens):  # checked, but kept as sent: an integer token stays an integer
            (name if isinstance(token, str) else number).decode(token, f"{where}.tokens[{i}]", limits, form)
        # The tree's constants are a map in both forms (law_to_wire's), unlike a Constants field on the wire.
        constants = Constants().decode(value["constants"], f"{where}.constants", limits, Form.JSON)
        return {"tokens": list(tokens), "constants": dict(constants)}

    def schema(self) -> dict:
        return {"type": "object", "required": ["tokens", "constants"],
                "properties": {"tokens": {"type": "array", "items": {"type": ["string", "number"]}},
                               "constants": {"type": "object", "additionalProperties": {"type": "number"}}}}


@dataclass(frozen=True, slots=True, kw_only=True)
class FrontMember:
    """One law of a final front with what the search found of it (``front.json``'s record; see the module)."""

    infix: str = record_field(Text(), key="law", description="the law in infix")
    tree: Mapping[str, Any] = record_field(WireTree(), description="the law's wire form (tokens in prefix order)")
    length: int = record_field(Integer(minimum=1), description="tokens of the tree")
    constants: tuple[tuple[str, float], ...] = record_field(Constants(), description="fitted constants, {name: value}")
    costs: tuple[float, ...] = record_field(Array(Number()), description="the problem's costs, in order")
    flags: tuple[str, ...] = record_field(Array(Text(name=True)),
                                          description="the evaluation's flags and the penalty, if any")

    @classmethod
    def of(cls, law: ControlLaw, costs: Sequence[float], flags: Sequence[str]) -> FrontMember:
        """The member of ``law``: infix, tree, length and constants from the law itself."""
        return cls(infix=to_infix(law), tree=law_to_wire(law), length=law.length, constants=tuple(law.constants),
                   costs=tuple(float(cost) for cost in costs), flags=tuple(flags))

    def control_law(self, primitives: Primitives, limits: TreeLimits = TreeLimits()) -> ControlLaw:
        """The law of the tree, validated against ``primitives`` and ``limits``.

        Raises
        ------
        ExpressionError
            If the tree is not a law of these primitives within these limits.
        RecordError
            If the length or the constants disagree with the tree.
        """
        law = law_from_wire(self.tree, primitives, limits)
        if law.length != self.length:
            raise RecordError(f"length: {self.length}, but the tree has {law.length} tokens")
        if dict(law.constants) != dict(self.constants):
            raise RecordError("constants: they differ from the tree's")
        return law


__all__ = ["FrontMember", "WireTree"]
