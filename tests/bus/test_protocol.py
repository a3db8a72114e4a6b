"""The wire protocol and the key expressions, without a bus."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crystalbox import ControlLaw, Evaluation, ProtocolError, parse_infix
from crystalbox.expression import TreeLimits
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


@pytest.mark.parametrize("path, value, message", [
    ("network.alpha", [0.1], "OscillatorNetwork.alpha has 1 entries"),
    ("network.x_initial", [], "OscillatorNetwork.x_initial has 0 entries"),
    ("network.kappa", [[0.0]], "OscillatorNetwork.kappa must be N × N"),
    ("primitives.sensors", ["xdot0", "xdot2"], r"primitives.sensors\[1\]: sensor 'xdot2' refers to oscillator 2"),
    ("primitives.sensors", ["X_c0"], r"primitives.sensors\[0\]: sensor 'X_c0'"),
    ("simulation.n_samples", 1, "SimulationSettings.n_samples must be >= 2"),
    ("simulation.t_end", 0.0, "SimulationSettings.t_end must be > t_start"),
    ("simulation.rtol", -1.0, "SimulationSettings.rtol must be > 0"),
    ("simulation.max_steps", 0, "SimulationSettings.max_steps must be >= 1"),
    ("kernel.atol", math.nan, "KernelSettings.atol must be finite"),
    ("measure.transient_fraction", 1.0, r"measure.transient_fraction must be in \[0, 1\)"),
    ("measure.amplitude_window_fraction", 0.0, r"measure.amplitude_window_fraction must be in \(0, 1\]"),
    ("objectives.costs", [], "Objectives.costs must name at least one cost"),
    ("objectives.penalty", math.inf, "Objectives.penalty must be finite"),
    ("limits.max_nodes", 0, "limits.max_nodes must be >= 1"),
])
def test_a_problem_whose_parts_do_not_fit_is_a_protocol_error_naming_the_field(short_problem, path, value, message):
    """What the kernel would index past (lengths, sensors, sample fractions) never leaves the decoder."""
    wire = problem_to_wire(short_problem)
    *parents, last = path.split(".")
    node = wire
    for part in parents:
        node = node["f." + part]
    node["f." + last] = value
    with pytest.raises(ProtocolError, match=message):
        problem_from_wire(wire)


def test_the_receivers_tree_limits_bound_a_request_s_laws_with_the_problem_s(short_problem):
    law = parse_infix("xdot0 + xdot1 + xdot0", short_problem.primitives)  # 5 nodes, height 2
    request = EvaluationRequest(request_id=1, problem_hash=HASH, candidates=(Candidate.of(0, law),))
    assert request.laws(short_problem, TreeLimits(max_nodes=5, max_height=2)) == [law]
    with pytest.raises(ProtocolError, match="5 nodes, more than the limit of 4"):
        request.laws(short_problem, TreeLimits(max_nodes=4))
    generous = dataclasses.replace(short_problem, limits=TreeLimits(max_nodes=10**6))
    with pytest.raises(ProtocolError, match="higher than the limit of 1"):
        request.laws(generous, TreeLimits(max_height=1))
    strict = dataclasses.replace(short_problem, limits=TreeLimits(max_nodes=3))
    with pytest.raises(ProtocolError, match="more than the limit of 3"):
        request.laws(strict, TreeLimits())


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


def test_a_result_on_the_wire_is_the_positional_array_of_version_1():
    """[task_id, costs, omega, amplitude, flags, penalty, penalty_message, steps, rhs_calls, constants],
    written out by hand: the codec derived from Evaluation keeps the bytes of protocol version 1."""
    law = ControlLaw(("mul", "k", "xdot0"), (("k", 0.75),))
    evaluation = Evaluation(law=law, omega=(1.5, math.nan), amplitude=(2.0, 0.001), costs=(0.5, 3.0),
                            flags=("quenched:1",), penalty="no_frequency", penalty_message="why", steps=40,
                            rhs_calls=250)
    result = EvaluationResult(request_id=5, problem_hash=HASH, worker="w-1", duration=0.25,
                              results=(CandidateResult.of(9, evaluation),))
    body = {"request_id": 5, "problem_hash": HASH, "worker": "w-1", "duration": 0.25,
            "results": [[9, [0.5, 3.0], [1.5, math.nan], [2.0, 0.001], ["quenched:1"], "no_frequency", "why", 40,
                         250, [["k", 0.75]]]]}
    assert result.to_bytes() == msgpack.packb({"schema": EvaluationResult.SCHEMA, "version": 1, "body": body},
                                              use_bin_type=True)


def _result_body(**item_changes: object) -> bytes:
    item = [9, [0.5, 3.0], [1.5, 1.4], [2.0, 2.0], [], None, None, 40, 250, [["k", 0.75]]]
    for index, value in item_changes.items():
        item[int(index[1:])] = value
    body = {"request_id": 5, "problem_hash": HASH, "worker": "w-1", "duration": 0.25, "results": [item]}
    return msgpack.packb({"schema": EvaluationResult.SCHEMA, "version": 1, "body": body}, use_bin_type=True)


@pytest.mark.parametrize("changes, message", [
    ({"i0": -1}, r"results\[0\].task_id: must be >= 0"),
    ({"i2": [1.0, "nan"]}, r"results\[0\].omega\[1\]: expected a number, got str"),
    ({"i3": [1.0] * 1025}, r"results\[0\].amplitude: 1025 entries, more than 1024"),
    ({"i4": ["x" * 129]}, r"results\[0\].flags\[0\]: longer than 128"),
    ({"i6": "m" * 4097}, r"results\[0\].penalty_message: longer than 4096"),
    ({"i7": True}, r"results\[0\].steps: expected an integer, got bool"),
    ({"i8": -3}, r"results\[0\].rhs_calls: must be >= 0"),
    ({"i9": [["k", math.nan]]}, r"results\[0\].constants\[0\].value: expected a finite number"),
    ({"i9": [["k" * 129, 1.0]]}, r"results\[0\].constants\[0\].name: longer than 128"),
])
def test_every_field_of_a_result_is_checked_against_the_receivers_limits(changes, message):
    EvaluationResult.from_bytes(_result_body())  # the unchanged body is valid
    with pytest.raises(ProtocolError, match=message):
        EvaluationResult.from_bytes(_result_body(**changes))


def test_a_result_with_a_field_too_many_or_too_few_is_refused():
    body = msgpack.unpackb(_result_body())
    for item in (body["body"]["results"][0] + [1], body["body"]["results"][0][:-1], []):
        payload = msgpack.packb({**body, "body": {**body["body"], "results": [item]}})
        with pytest.raises(ProtocolError, match=r"results\[0\]"):
            EvaluationResult.from_bytes(payload)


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
