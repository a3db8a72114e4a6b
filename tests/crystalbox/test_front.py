"""A final front's member as a record: one declaration (FrontMember) behind front.json, /front and the bus."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest

from crystalbox import ExpressionError, ProtocolError, parse_infix
from crystalbox.front import FrontMember
from crystalbox.io.protocol import FrontPublication, FrontSource
from crystalbox.io.runlog import schemas
from crystalbox.records import Form, RecordError, RecordLimits, codec

MEMBER = codec(FrontMember)
KEYS = ["law", "tree", "length", "constants", "costs", "flags"]  # front.json's keys, in its order


@pytest.fixture(scope="module")
def primitives(sync_config):
    return sync_config.problem.primitives


def test_a_member_is_its_law_and_round_trips_in_both_forms(primitives):
    law = parse_infix("k * sin(xdot0)", primitives).with_constants({"k": 0.5})
    member = FrontMember.of(law, (0.25, math.inf), ("quenched:1",))
    # Written out by hand: what front.json holds for this law.
    assert MEMBER.to_record(member) == {
        "law": "k*sin(xdot0)", "tree": {"tokens": ["mul", "k", "sin", "xdot0"], "constants": {"k": 0.5}},
        "length": 4, "constants": {"k": 0.5}, "costs": [0.25, "inf"], "flags": ["quenched:1"]}
    assert list(MEMBER.to_record(member)) == KEYS
    assert MEMBER.to_record(member, Form.WIRE) == [
        "k*sin(xdot0)", {"tokens": ["mul", "k", "sin", "xdot0"], "constants": {"k": 0.5}}, 4, [["k", 0.5]],
        [0.25, math.inf], ["quenched:1"]]
    for form in Form:
        again = MEMBER.from_record(MEMBER.to_record(member, form), "front[0]", form=form)
        assert again == member
        assert again.control_law(primitives) == law


def test_schema_front_json_and_bus_are_derived_from_the_one_declaration():
    declared = [field.name for field in dataclasses.fields(FrontMember)]
    assert MEMBER.keys == tuple(KEYS) and [field.name for field in MEMBER.fields] == declared
    front = schemas()["/front"]["properties"]["front"]["items"]
    assert front == MEMBER.schema() and front["required"] == KEYS and list(front["properties"]) == KEYS
    assert front["properties"]["costs"]["items"]["type"] == ["number", "string"]  # non-finite as strings
    assert front["properties"]["length"] == {"type": "integer", "minimum": 1, "description": "tokens of the tree"}


@pytest.mark.parametrize("change, message", [
    ({"law": 3}, r"front\[0\].law: expected a string, got int"),
    ({"tree": {"tokens": ["k"]}}, r"front\[0\].tree: expected the keys tokens and constants"),
    ({"tree": {"tokens": [True], "constants": {}}}, r"front\[0\].tree.tokens\[0\]: expected a number"),
    ({"tree": {"tokens": ["k"] * 9, "constants": {}}}, r"front\[0\].tree.tokens: 9 entries, more than 8"),
    ({"tree": {"tokens": ["k"], "constants": {"k": "nan"}}}, r"front\[0\].tree.constants.k: expected a finite"),
    ({"length": 0}, r"front\[0\].length: must be >= 1"),
    ({"constants": {"k" * 17: 1.0}}, r"front\[0\].constants name: longer than 16"),
    ({"costs": [1.0, None]}, r"front\[0\].costs\[1\]: expected a number"),
    ({"flags": ["x" * 17]}, r"front\[0\].flags\[0\]: longer than 16"),
])
def test_every_field_is_checked_against_the_receivers_limits(change, message):
    record = {"law": "k", "tree": {"tokens": ["k"], "constants": {"k": 1.0}}, "length": 1, "constants": {"k": 1.0},
              "costs": [1.0, "nan"], "flags": []}
    limits = RecordLimits(max_items=8, max_text=64, max_name=16)
    assert MEMBER.from_record(record, "front[0]", limits=limits).costs[1] != 0  # NaN: the unchanged record reads
    with pytest.raises(RecordError, match=message):
        MEMBER.from_record({**record, **change}, "front[0]", limits=limits)
    with pytest.raises(RecordError, match=r"front\[0\]: missing flags"):
        MEMBER.from_record({key: value for key, value in record.items() if key != "flags"}, "front[0]")


def test_the_tree_is_checked_against_the_problem_and_the_other_fields(primitives):
    member = FrontMember.of(parse_infix("k * xdot0", primitives).with_constants({"k": 2.0}), (1.0,), ())
    with pytest.raises(RecordError, match="length: 2, but the tree has 3 tokens"):
        dataclasses.replace(member, length=2).control_law(primitives)
    with pytest.raises(RecordError, match="constants: they differ"):
        dataclasses.replace(member, constants=(("k", 3.0),)).control_law(primitives)
    with pytest.raises(ExpressionError):
        dataclasses.replace(member, tree={"tokens": ["mul", "k", "x9"], "constants": {"k": 2.0}}).control_law(
            primitives)


def test_the_bus_carries_each_member_in_its_wire_form_and_checks_it(sync_config):
    problem = sync_config.problem
    law = parse_infix("k * xdot0", problem.primitives).with_constants({"k": 2.0})
    publication = FrontPublication.of(run_id="r", problem=problem, generation=3, source=FrontSource.RUN,
                                      laws=[(law, (0.5, 3.0), ("quenched:0",))])
    envelope = msgpack.unpackb(publication.to_bytes())
    assert envelope["version"] == 2
    assert envelope["body"]["laws"] == [["k*xdot0", {"tokens": ["mul", "k", "xdot0"], "constants": {"k": 2.0}}, 3,
                                         [["k", 2.0]], [0.5, 3.0], ["quenched:0"]]]
    assert FrontPublication.from_bytes(publication.to_bytes()) == publication
    for index, value, message in ((2, 4, "front law 0: length: 4"), (5, ["x" * 129], r"laws\[0\].flags\[0\]"),
                                  (4, [1.0] * 1025, r"laws\[0\].costs: 1025 entries")):
        changed = [*envelope["body"]["laws"][0]]
        changed[index] = value
        payload = msgpack.packb({**envelope, "body": {**envelope["body"], "laws": [changed]}})
        with pytest.raises(ProtocolError, match=message):
            FrontPublication.from_bytes(payload)
