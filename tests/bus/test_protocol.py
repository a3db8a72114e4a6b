"""The wire protocol and the key expressions, without a bus."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crystalbox import ControlLaw, Evaluation, ProtocolError, parse_infix
from crystalbox.io.keys import (
    check_namespace,
    eval_key,
    problem_key,
    worker_from_token_key,
    worker_token_key,
    workers_selector,
)
from crystalbox.io.protocol import (
    MAX_MESSAGE_BYTES,
    Candidate,
    CandidateResult,
    ErrorCode,
    ErrorReply,
    EvaluationRequest,
    EvaluationResult,
    ProblemAnnouncement,
    UnknownVersion,
    decode_message,
    problem_from_wire,
    problem_hash,
    problem_to_wire,
)

HASH = "ab" * 32


def test_problem_round_trips_and_hash_is_exact(short_problem, sync_config):
    announcement = ProblemAnnouncement.of(short_problem)
    decoded = ProblemAnnouncement.from_bytes(announcement.to_bytes())
    assert decoded.problem == short_problem
    assert decoded.problem_hash == problem_hash(short_problem) == problem_hash(problem_from_wire(
        problem_to_wire(short_problem)))
    assert problem_hash(sync_config.problem) != problem_hash(short_problem)
    omega = short_problem.network.omega
    nudged = dataclasses.replace(short_problem, network=dataclasses.replace(
        short_problem.network, omega=(math.nextafter(omega[0], 2.0),) + omega[1:]))
    assert problem_hash(nudged) != problem_hash(short_problem)  # one ulp changes the hash


def test_an_announcement_with_a_wrong_hash_is_rejected(short_problem):
    body = {"problem_hash": HASH, "problem": problem_to_wire(short_problem)}
    payload = msgpack.packb({"schema": ProblemAnnouncement.SCHEMA, "version": 1, "body": body})
    with pytest.raises(ProtocolError, match="hashes to"):
        ProblemAnnouncement.from_bytes(payload)


def test_an_invalid_problem_is_a_protocol_error(short_problem):
    wire = problem_to_wire(short_problem)
    wire["f.primitives"]["f.functions"] = ["tan"]
    with pytest.raises(ProtocolError):
        problem_from_wire(wire)


def test_request_laws_are_validated_against_the_problem(short_problem):
    law = parse_infix("-xdot0*exp(k)", short_problem.primitives)
    request = EvaluationRequest(request_id=3, problem_hash=HASH, candidates=(Candidate.of(9, law),))
    decoded = EvaluationRequest.from_bytes(request.to_bytes())
    assert decoded == request and decoded.laws(short_problem) == [law]
    bad = EvaluationRequest(request_id=3, problem_hash=HASH,
                            candidates=(Candidate(task_id=1, law={"tokens": ["tan", "k"]}),))
    with pytest.raises(ProtocolError, match="task 1"):
        EvaluationRequest.from_bytes(bad.to_bytes()).laws(short_problem)


def test_size_limit_is_enforced_before_decoding():
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_message(b"\x00" * (MAX_MESSAGE_BYTES + 1))
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        EvaluationRequest.from_bytes(b"\xc0" * 101, max_bytes=100)


def test_unknown_version_and_schema_are_named():
    request = EvaluationRequest(request_id=1, problem_hash=HASH, candidates=())
    payload = msgpack.packb({"schema": request.SCHEMA, "version": 2, "body": {}})
    with pytest.raises(UnknownVersion, match="version 2"):
        EvaluationRequest.from_bytes(payload)
    with pytest.raises(ProtocolError, match="unexpected schema"):
        EvaluationRequest.from_bytes(ErrorReply(request_id=1, worker="w", code=ErrorCode.MALFORMED,
                                                message="m").to_bytes())


floats = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=200, deadline=None)
@given(costs=st.lists(floats, max_size=3), omega=st.lists(floats, max_size=3), steps=st.integers(0, 2**40),
       k=st.floats(allow_nan=False, allow_infinity=False), penalty=st.sampled_from([None, "non_finite"]),
       duration=st.floats(0, 1e6))
def test_results_round_trip_bit_exactly(costs, omega, steps, k, penalty, duration):
    law = ControlLaw(("mul", "k", "xdot0"), (("k", k),))
    evaluation = Evaluation(law=law, omega=tuple(omega), amplitude=tuple(omega), costs=tuple(costs),
                            flags=("quenched:0",), penalty=penalty, penalty_message=penalty and "why",
                            steps=steps, rhs_calls=steps + 1)
    result = EvaluationResult(request_id=5, problem_hash=HASH, worker="w-1", duration=duration,
                              results=(CandidateResult.of(2, evaluation),))
    back = EvaluationResult.from_bytes(result.to_bytes())
    assert back.to_bytes() == result.to_bytes()  # bit-exact, NaN included
    rebuilt = back.results[0].evaluation(law)
    assert rebuilt.law == law and rebuilt.steps == steps


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_escape_as_anything_but_protocol_error(data):
    try:
        decode_message(data)
    except ProtocolError:
        pass


def test_keys_and_namespaces():
    assert eval_key("w1") == "crystalbox/eval/w1"
    assert eval_key("w1", "lab/a") == "lab/a/crystalbox/eval/w1"
    assert problem_key(HASH, "lab") == f"lab/crystalbox/problem/{HASH}"
    assert workers_selector("lab") == "lab/crystalbox/workers/*"
    assert worker_from_token_key(worker_token_key("w.2", "lab"), "lab") == "w.2"
    for bad in ("a/*", "a//b", "$x", "a b"):
        with pytest.raises(ProtocolError):
            check_namespace(bad)
    with pytest.raises(ProtocolError):
        eval_key("w/*")
    with pytest.raises(ProtocolError):
        worker_from_token_key("other/crystalbox/workers/w", "lab")
