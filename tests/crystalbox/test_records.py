"""The record codec of crystalbox.records: one declaration, four uses, one convention for non-finite numbers."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crystalbox.evaluation import Evaluation
from crystalbox.expression import ControlLaw
from crystalbox.records import (
    Array,
    Form,
    Number,
    RecordError,
    RecordLimits,
    Text,
    codec,
    json_data,
    json_number,
    number_from_json,
    record_field,
)

EVALUATION = codec(Evaluation)
LAW = ControlLaw(("mul", "k", "xdot0"), (("k", 1.0),))


def _bits(value: float) -> bytes:
    return struct.pack("<d", value)


def _same(a: object, b: object) -> bool:
    """Equal, floats bit for bit (NaN included)."""
    if isinstance(a, float) and isinstance(b, float):
        return _bits(a) == _bits(b) or (math.isnan(a) and math.isnan(b))
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _evaluation(**changes: object) -> Evaluation:
    fields = dict(law=ControlLaw(("mul", "k", "xdot0"), (("k", -2.5),)), omega=(1.25, math.nan),
                  amplitude=(2.0, math.inf), costs=(0.125, 3.0), flags=("quenched:0", "no_frequency:1"),
                  penalty=None, penalty_message=None, steps=120, rhs_calls=727)
    fields.update(changes)
    return Evaluation(**fields)


def test_the_json_record_is_the_documented_layout():
    """The /evaluation fields as docs/log-format.md lists them, written out by hand."""
    assert EVALUATION.to_record(_evaluation()) == {
        "costs": [0.125, 3.0], "omega": [1.25, "nan"], "amplitude": [2.0, "inf"],
        "flags": ["quenched:0", "no_frequency:1"], "penalty": None, "penalty_message": None,
        "steps": 120, "rhs_calls": 727, "constants": {"k": -2.5},
    }


def test_the_wire_record_is_the_positional_array_in_field_order():
    wire = EVALUATION.to_record(_evaluation(penalty="non_finite", penalty_message="why"), Form.WIRE)
    expected = [[0.125, 3.0], [1.25, math.nan], [2.0, math.inf], ["quenched:0", "no_frequency:1"],
                "non_finite", "why", 120, 727, [["k", -2.5]]]
    assert msgpack.packb(wire) == msgpack.packb(expected)


floats = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(allow_nan=False, allow_infinity=False)
names = st.text(max_size=20)


@settings(max_examples=300, deadline=None)
@given(costs=st.lists(floats, max_size=4), omega=st.lists(floats, max_size=4), amplitude=st.lists(floats, max_size=4),
       flags=st.lists(names, max_size=3), penalty=st.none() | names, message=st.none() | st.text(max_size=50),
       steps=st.integers(0, 2**62), calls=st.integers(0, 2**62), k=finite)
def test_records_round_trip_bit_exactly_in_both_forms(costs, omega, amplitude, flags, penalty, message, steps,
                                                      calls, k):
    law = ControlLaw(("mul", "k", "xdot0"), (("k", k),))
    evaluation = Evaluation(law=law, costs=tuple(costs), omega=tuple(omega), amplitude=tuple(amplitude),
                            flags=tuple(flags), penalty=penalty, penalty_message=message, steps=steps,
                            rhs_calls=calls)
    text = json.dumps(EVALUATION.to_record(evaluation), allow_nan=False)  # JSON proper: no NaN tokens
    wire = msgpack.packb(EVALUATION.to_record(evaluation, Form.WIRE))
    sent = law.with_constants({"k": 0.0})  # the receiver's tree, before the returned constants
    for back in (EVALUATION.from_record(json.loads(text), "e", law=sent),
                 EVALUATION.from_record(msgpack.unpackb(wire), "e", form=Form.WIRE, law=sent)):
        assert all(_same(getattr(back, f.name), getattr(evaluation, f.name)) for f in dataclasses.fields(Evaluation))


@pytest.mark.parametrize("change, path, message", [
    (lambda r: r["omega"].__setitem__(1, True), "e.omega[1]", "boolean"),
    (lambda r: r["omega"].__setitem__(0, "1.0"), "e.omega[0]", "expected a number"),
    (lambda r: r.__setitem__("steps", -1), "e.steps", ">= 0"),
    (lambda r: r.__setitem__("rhs_calls", 2.0), "e.rhs_calls", "integer"),
    (lambda r: r.__setitem__("flags", "quenched:0"), "e.flags", "array"),
    (lambda r: r["flags"].__setitem__(0, "x" * 129), "e.flags[0]", "longer than 128"),
    (lambda r: r.__setitem__("penalty", 3), "e.penalty", "string"),
    (lambda r: r["constants"].__setitem__("k", "nan"), "e.constants.k", "finite"),
    (lambda r: r.__setitem__("constants", [["k", 1.0]]), "e.constants", "map"),
    (lambda r: r.pop("costs"), "e", "missing costs"),
])
def test_a_bad_json_record_names_the_field(change, path, message):
    record = EVALUATION.to_record(_evaluation())
    change(record)
    with pytest.raises(RecordError, match=message) as caught:
        EVALUATION.from_record(record, "e", law=LAW)
    assert str(caught.value).startswith(path + ":")


@pytest.mark.parametrize("change, path, message", [
    (lambda r: r[1].__setitem__(1, "nan"), "r.omega[1]", "expected a number"),  # msgpack has real NaN
    (lambda r: r[8].__setitem__(0, ["k"]), "r.constants[0]", r"\[name, value\]"),
    (lambda r: r[8].__setitem__(0, ["k", math.inf]), "r.constants[0].value", "finite"),
    (lambda r: r.append(1), "r", "expected 9 fields, got 10"),
])
def test_a_bad_wire_record_names_the_field(change, path, message):
    record = EVALUATION.to_record(_evaluation(), Form.WIRE)
    change(record)
    with pytest.raises(RecordError, match=message) as caught:
        EVALUATION.from_record(record, "r", form=Form.WIRE, law=LAW)
    assert str(caught.value).startswith(path + ":")


def test_the_receivers_limits_decide():
    record = EVALUATION.to_record(_evaluation(omega=(1.0,) * 40, penalty_message="m" * 200))
    EVALUATION.decode(record, "e")  # the defaults take it
    with pytest.raises(RecordError, match=r"^e.omega: 40 entries, more than 8"):
        EVALUATION.decode(record, "e", limits=RecordLimits(max_items=8))
    with pytest.raises(RecordError, match=r"^e.penalty_message: longer than 100"):
        EVALUATION.decode(record, "e", limits=RecordLimits(max_text=100))


def test_the_law_is_bound_to_the_tree_the_receiver_holds():
    values = EVALUATION.decode(EVALUATION.to_record(_evaluation()), "e")
    assert values["law"] == (("k", -2.5),)
    assert EVALUATION.build(values, law=LAW).law == ControlLaw(("mul", "k", "xdot0"), (("k", -2.5),))
    with pytest.raises(TypeError, match="needs law="):
        EVALUATION.build(values)


def _conforms(value: object, schema: dict) -> bool:
    """The subset of JSON Schema the record schemas use: type, items, properties, additionalProperties."""
    types = schema.get("type", [])
    types = [types] if isinstance(types, str) else types
    checks = {"number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "string": lambda v: isinstance(v, str), "null": lambda v: v is None,
              "array": lambda v: isinstance(v, list), "object": lambda v: isinstance(v, dict),
              "boolean": lambda v: isinstance(v, bool)}
    if types and not any(checks[t](value) for t in types):
        return False
    if isinstance(value, str) and types == ["number", "string"] and value not in ("nan", "inf", "-inf"):
        return False
    if isinstance(value, list) and "items" in schema:
        return all(_conforms(item, schema["items"]) for item in value)
    if isinstance(value, dict):
        if not set(schema.get("required", ())) <= set(value):
            return False
        properties = schema.get("properties", {})
        extra = schema.get("additionalProperties")
        return all(_conforms(item, properties[key]) if key in properties else
                   extra is None or _conforms(item, extra) for key, item in value.items())
    return "minimum" not in schema or value >= schema["minimum"]


def test_the_schema_is_derived_from_the_same_declarations():
    schema = EVALUATION.schema("crystalbox.Evaluation")
    assert schema["required"] == [f.name if f.name != "law" else "constants" for f in dataclasses.fields(Evaluation)]
    assert set(schema["properties"]) == set(EVALUATION.to_record(_evaluation()))
    for evaluation in (_evaluation(), _evaluation(penalty="max_steps", penalty_message="m", omega=(-math.inf,))):
        assert _conforms(EVALUATION.to_record(evaluation), schema)
    bad = EVALUATION.to_record(_evaluation())
    bad["omega"][0] = "NaN"
    assert not _conforms(bad, schema)


def test_a_new_field_is_one_edit():
    """A field declared once is in the JSON record, the wire array, the decoder and the schema."""

    @dataclass(frozen=True, slots=True, kw_only=True)
    class Timed(Evaluation):
        seconds: float = record_field(Number(), description="wall time")

    timed = codec(Timed)
    value = Timed(**{f.name: getattr(_evaluation(), f.name) for f in dataclasses.fields(Evaluation)}, seconds=0.5)
    assert timed.to_record(value)["seconds"] == 0.5 and timed.to_record(value, Form.WIRE)[-1] == 0.5
    assert timed.schema()["properties"]["seconds"]["description"] == "wall time" and "seconds" in timed.keys
    assert timed.from_record(timed.to_record(value), "t", law=LAW).seconds == 0.5
    with pytest.raises(RecordError, match="missing seconds"):
        timed.from_record(EVALUATION.to_record(_evaluation()), "t", law=LAW)


def test_a_field_without_a_declaration_is_refused():
    @dataclass(frozen=True)
    class Loose:
        x: float
        names: tuple[str, ...] = record_field(Array(Text()))

    with pytest.raises(TypeError, match="Loose.x is not declared"):
        codec(Loose)


def test_the_non_finite_convention():
    assert [json_number(v) for v in (1.5, math.nan, math.inf, -math.inf, 0)] == [1.5, "nan", "inf", "-inf", 0.0]
    assert math.isnan(number_from_json("nan", "x")) and number_from_json("-inf", "x") == -math.inf
    assert math.isnan(number_from_json(None, "x", legacy_null=True))  # version-1 analysis records
    for bad in (None, "NaN", True, [1.0]):
        with pytest.raises(RecordError, match="^x: expected a number"):
            number_from_json(bad, "x")
    assert json_data({"a": (1.0, math.nan), "b": [{"c": -math.inf}], "d": "nan", "e": None}) == \
        {"a": [1.0, "nan"], "b": [{"c": "-inf"}], "d": "nan", "e": None}
