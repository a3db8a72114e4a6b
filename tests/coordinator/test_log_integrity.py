"""The run log's integrity (issue 15, item 4): damage is corruption, never truncation; resume reads what it needs.

A real finished run (in process, a short problem, with trajectories) is damaged the ways a
disk damages a file: bytes flipped inside a chunk's data, a record's length field, the
message indexes, the metadata, the summary; a record the writer wrote malformed; a tail
of zeros. Each damaged copy is read back with the project's reader, replayed, and resumed
with the project's own run.
"""

from __future__ import annotations

import dataclasses
import io
import json
import random
from collections import Counter
from pathlib import Path

import pytest
from mcap.records import Chunk, DataEnd, Footer, MessageIndex, Metadata
from mcap.stream_reader import StreamReader

from coordinator import RunSettings, run
from coordinator.replay import RESUME_TOPICS, format_replay, read_run_log, replay_json, resume_state
from coordinator.runlog import RunLogWriter
from crystalbox import cli
from crystalbox.io.runlog import CorruptLogError, RunLogError, read_log
from workers import LocalEvaluator
from workers.fast import fast_trajectory


@pytest.fixture(scope="module")
def config(short_sync):
    return dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, population=16, generations=4))


@pytest.fixture(scope="module")
def finished(config, tmp_path_factory):
    """A finished run: its result, and the log's bytes."""
    result = run(config, RunSettings(out_dir=tmp_path_factory.mktemp("finished"), workers=0, trajectory_points=200,
                                     preview_points=20), evaluator=LocalEvaluator(), trajectory=fast_trajectory)
    return result, result.run_log.read_bytes()


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the records of a log are, by MCAP's own stream reader (independent of the reader under test)."""

    chunks: tuple[tuple[int, int], ...]  # (start, end) of each chunk record
    indexes: tuple[tuple[int, int], ...]  # (start, end) of each message index record
    metadata: tuple[int, int]
    data_end: int
    footer: int


def _layout(data: bytes) -> Layout:
    stream = io.BytesIO(data)
    chunks, indexes, metadata, data_end, footer = [], [], None, None, None
    start = 8
    for record in StreamReader(stream, emit_chunks=True).records:
        end = stream.tell()
        if isinstance(record, Chunk):
            chunks.append((start, end))
        elif isinstance(record, MessageIndex):
            indexes.append((start, end))
        elif isinstance(record, Metadata) and metadata is None:
            metadata = (start, end)
        elif isinstance(record, DataEnd):
            data_end = start
        elif isinstance(record, Footer):
            footer = start
        start = end
    return Layout(chunks=tuple(chunks), indexes=tuple(indexes), metadata=metadata, data_end=data_end, footer=footer)


def _flipped(data: bytes, at: int, count: int = 4, mask: int = 0xA5) -> bytes:
    damaged = bytearray(data)
    for i in range(at, at + count):
        damaged[i] ^= mask
    return bytes(damaged)


def _generations(log) -> list[int]:
    return [row.generation for row in log.generations]


def _resume(config, tmp_path: Path, log_path: Path, name: str = "resumed"):
    return run(config, RunSettings(out_dir=tmp_path / name, workers=0, resume=log_path), evaluator=LocalEvaluator())


def test_four_flipped_bytes_in_a_chunk_are_corruption_with_the_last_good_generation(config, finished, tmp_path):
    result, data = finished
    layout = _layout(data)
    start, end = layout.chunks[3]  # chunk 0 holds /run; chunk k + 1 generation k
    path = tmp_path / "run.mcap"
    path.write_bytes(damaged := _flipped(data, (start + end) // 2))
    log = read_run_log(path)
    assert not log.truncated and log.front is not None  # finished: nothing is taken for the end of the file
    (damage,) = log.damage
    assert (damage.offset, damage.chunk, damage.resumed_at) == (start, 3, end)
    assert "CRC" in damage.reason or "decompress" in damage.reason
    assert damage.topics == {"/evaluation", "/generation"} and damage.lost == result.generations[2].asked + 1
    assert _generations(log) == [0, 1, 3, 4]  # the rest of the log is read around the damage
    text = format_replay(log)
    assert ", corrupt" in text and f"damaged: byte {start} (chunk 3)" in text and "after generation 1, " \
        "before generation 3" in text
    summary = replay_json(log)
    assert summary["corrupt"] and summary["damage"][0]["offset"] == start and json.dumps(summary)
    # The reader's default refuses it, naming the file and the place.
    with pytest.raises(CorruptLogError, match=rf"{path} is corrupt at byte {start} \(chunk 3\)"):
        read_log(path)
    assert read_log(path, topics=["/run", "/front"]).records("/front")  # damage elsewhere is no reason to refuse
    # Resume refuses: never a silent resume from generation 1 with 3 and 4 past the damage.
    with pytest.raises(CorruptLogError) as refused:
        _resume(config, tmp_path, path)
    message = str(refused.value)
    for part in (f"{path} is corrupt at byte {start} (chunk 3)", "the last good generation is 1",
                 "generation(s) 3..4 follow the damage", f"head -c {start} {path}"):
        assert part in message, message
    # Resumed in place, the log is not touched.
    with pytest.raises(CorruptLogError):
        run(config, RunSettings(out_dir=tmp_path, workers=0, resume=path), evaluator=LocalEvaluator())
    assert path.read_bytes() == damaged
    # The way out the message gives: the copy cut before the damage resumes to the same front.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(damaged[:start])
    assert not read_run_log(cut).damage and _generations(read_run_log(cut)) == [0, 1]
    assert _resume(config, tmp_path, cut).front_json.read_bytes() == result.front_json.read_bytes()


def test_a_broken_length_field_is_corruption_and_reading_goes_on_at_the_next_intact_chunk(config, finished,
                                                                                           tmp_path):
    _, data = finished
    layout = _layout(data)
    start, _ = layout.chunks[2]  # generation 1
    for name, damaged in {"finished": data, "killed later": data[:layout.chunks[5][1]]}.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(_flipped(damaged, start + 3, 2))  # the chunk's length: it now runs past the end of the file
        log = read_run_log(path, analysis=False)
        (damage,) = log.damage
        assert (damage.offset, damage.chunk, damage.resumed_at) == (start, 2, layout.chunks[3][0]), name
        assert "runs past the" in damage.reason and damage.loses(RESUME_TOPICS), name
        assert _generations(log) == [0, 2, 3, 4] and log.truncated == (name == "killed later"), name
        with pytest.raises(CorruptLogError, match="the last good generation is 0, and generation.s. 2..4 follow the damage"):
            resume_state(log, config.search_problem, config.gp)


@pytest.mark.parametrize("where", ["chunk", "data"])
def test_damage_where_resume_reads_nothing_does_not_stop_it(config, finished, tmp_path, where):
    """A corrupt /trajectory message, or the chunk of the trajectories and the front flipped: resume does not care."""
    result, data = finished
    path = tmp_path / "run.mcap"
    if where == "chunk":
        start, end = _layout(data).chunks[-1]  # the trajectories and /front
        path.write_bytes(_flipped(data, (start + end) // 2))
    else:  # the writer wrote one /trajectory message that is not msgpack (its chunk's CRC is right)
        contents = read_log(result.run_log)
        with RunLogWriter(path, contents.records("/run")[0]) as writer:
            for message in contents.messages[1:]:
                bad = message.topic == "/trajectory" and message.record["index"] == 0
                writer.write_bytes(message.topic, b"\xc1\xc1 not msgpack" if bad else message.data,
                                   log_time=message.log_time, publish_time=message.publish_time)
                if message.topic == "/generation":
                    writer.end_generation()
    log = read_run_log(path)
    (damage,) = log.damage
    assert not damage.loses(RESUME_TOPICS) and damage.loses({"/trajectory"})
    assert _generations(log) == [row.generation for row in result.generations]
    if where == "chunk":
        assert log.front is None and "final front lost" in format_replay(log)
    else:
        assert log.front is not None and len(log.trajectories) == len(result.front) - 1
        assert "message is not msgpack" in damage.reason
    assert cli.main(["replay", str(path)]) == 0
    assert _resume(config, tmp_path, path).front_json.read_bytes() == result.front_json.read_bytes()


def test_damage_outside_the_messages_loses_none_and_is_still_reported(config, finished, tmp_path):
    result, data = finished
    layout = _layout(data)
    index_start, index_end = layout.indexes[2]
    cases = {  # where: (offset, mask), what the damage says
        "message index": ((index_end - 4, 0xA5), "message index"),  # an offset into the chunk it indexes
        # The settings' text, still text: the metadata reads, only the data-section CRC tells.
        "metadata": ((data.index(b'"population"', layout.metadata[0]), 0x01), "data section fails its CRC"),
        "summary": (((layout.data_end + layout.footer) // 2, 0xA5), "summary"),
    }
    for name, ((at, mask), reason) in cases.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(_flipped(data, at, mask=mask))
        log = read_run_log(path, analysis=False)
        assert len(log.damage) == 1 and reason in log.damage[0].reason, (name, log.damage)
        assert log.damage[0].topics == frozenset() and not log.truncated, name
        assert [m.data for m in log.messages] == [m.data for m in read_run_log(result.run_log).messages], name
        read_log(path)  # no message lost: not refused
    assert _resume(config, tmp_path, tmp_path / "summary.mcap").front_json.read_bytes() == \
        result.front_json.read_bytes()


def test_the_run_record_lost_is_an_error_naming_the_damage(finished, tmp_path):
    _, data = finished
    start, end = _layout(data).chunks[0]
    path = tmp_path / "run.mcap"
    path.write_bytes(_flipped(data, (start + end) // 2))
    with pytest.raises(CorruptLogError, match=rf"corrupt at byte {start} \(chunk 0\).*/run record"):
        read_run_log(path)
    assert cli.main(["replay", str(path)]) == 2


def test_a_log_cut_anywhere_is_cut_short_not_corrupt(finished, tmp_path):
    """What a killed writer leaves (a prefix, or a prefix and zeros the disk never filled) reads as truncation."""
    _, data = finished
    layout = _layout(data)
    rng = random.Random(15)
    cuts = [end for _, end in layout.chunks + layout.indexes] + rng.sample(range(100, len(data)), 40)
    path = tmp_path / "cut.mcap"
    for cut in cuts:
        for tail in (b"", bytes(4096)):
            path.write_bytes(data[:cut] + tail)
            contents = read_log(path)
            assert contents.truncated and not contents.damage, (cut, len(tail), contents.damage)


@pytest.mark.parametrize("finish", ["finished", "killed"])
def test_no_flip_anywhere_goes_unnoticed_or_crashes(finished, tmp_path, finish):
    """4 bytes flipped at spread positions (and in each chunk's framing): damage, or nothing read changed.

    A finished file carries CRCs over all of its bytes: every flip is noticed. In a killed
    run's file only the metadata record (which nothing is read from) and the header are
    outside a chunk's CRC and the checks of the framing. Every message missing is one of
    a channel some damage says it may have lost (what resume's refusal depends on).
    """
    result, data = finished
    layout = _layout(data)
    if finish == "killed":
        data = data[:layout.chunks[-2][1]]  # after the last generation's chunk, before its indexes
    path = tmp_path / "flipped.mcap"
    path.write_bytes(data)
    reference = [(m.topic, m.data) for m in read_log(path).messages]
    rng = random.Random(4)
    positions = rng.sample(range(8, len(data) - 4), 150) + [start + k for start, _ in layout.chunks[:-1]
                                                             for k in (1, 9, 17, 25, 33, 41)]
    for at in positions:
        path.write_bytes(_flipped(data, at))
        try:
            contents = read_log(path, damaged_ok=True)
        except RunLogError as error:
            assert at < layout.metadata[0], (at, error)  # only a broken header is beyond reading
            continue
        read = [(m.topic, m.data) for m in contents.messages]
        remaining = iter(reference)
        assert all(message in remaining for message in read), at  # only intact messages, in order
        missing = Counter(topic for topic, _ in reference) - Counter(topic for topic, _ in read)
        assert all(any(d.loses({topic}) for d in contents.damage) for topic in missing), (at, contents.damage)
        assert contents.truncated == (finish == "killed"), at  # damage is never taken for the end of the file
        if not contents.damage:
            assert finish == "killed" and read == reference and at < layout.metadata[1], at
