"""What a resume checks before it continues a log, and what replay shows of one (issue 15, items 4 and 12).

A log is a file the user keeps, and may hand-edit or find damaged: its generations lost
to damage are never taken for "no generation" (a restart in place would drop them), a
damaged channel other than ``/run`` does not stop the configuration from being read (the
resume's own refusal is the useful message), a hand-edited ``[gp]`` is a configuration
error naming the key (not a traceback), and what replay prints of it cannot drive the
terminal. Real in-process runs on the short sync problem; real MCAP files, damaged or
rewritten with the project's own writer, read back with its reader.
"""

from __future__ import annotations

import copy
import dataclasses
import io
import json
from pathlib import Path

import pytest
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from coordinator import CorruptLogError, RunSettings, check_resumable, logged_search_config, read_run_log, run
from coordinator.runlog import RunLogWriter
from crystalbox import cli
from crystalbox.errors import ConfigError
from crystalbox.io import runlog
from crystalbox.io.runlog import RunLogError, read_log
from workers import LocalEvaluator


@pytest.fixture(scope="module")
def config(short_sync):
    return dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, population=12, generations=1))


@pytest.fixture(scope="module")
def finished(config, tmp_path_factory):
    """A finished run of generations 0 and 1 (its log: /run, one chunk per generation, /front); its result."""
    return run(config, RunSettings(out_dir=tmp_path_factory.mktemp("finished"), workers=0),
               evaluator=LocalEvaluator())


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each chunk record, by MCAP's own stream reader (independent of the reader under test)."""
    stream = io.BytesIO(data)
    chunks, start = [], 8
    for record in StreamReader(stream, emit_chunks=True).records:
        if isinstance(record, Chunk):
            chunks.append((start, stream.tell()))
        start = stream.tell()
    return chunks


def _flipped(data: bytes, at: int, count: int = 4) -> bytes:
    damaged = bytearray(data)
    for i in range(at, at + count):
        damaged[i] ^= 0xA5
    return bytes(damaged)


def _rewritten(source: Path, target: Path, change) -> Path:
    """``source`` written again by the project's writer, each record passed through ``change(topic, record)``."""
    contents = read_log(source)
    messages = contents.messages
    record = change("/run", copy.deepcopy(dict(messages[0].record)))
    with RunLogWriter(target, record) as writer:
        for message in messages[1:]:
            changed = change(message.topic, copy.deepcopy(dict(message.record)))
            writer.write(message.topic, changed, log_time=message.log_time, publish_time=message.publish_time)
            if message.topic == "/generation":
                writer.end_generation()
    return target


# ----------------------------------------------------------------------------- generations lost to damage


def test_a_log_whose_only_generations_were_lost_to_damage_is_refused_not_restarted(config, finished, tmp_path):
    """Both generations' chunks damaged: no complete generation is left, and the resume refuses.

    Before the fix the run saw no generation and started again from the configuration:
    resumed in place, that replaces a log whose generations are still there to recover.
    """
    data = finished.run_log.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) == 4  # /run, generation 0, generation 1, /front
    damaged = data
    for start, end in chunks[1:3]:
        damaged = _flipped(damaged, (start + end) // 2)
    out = tmp_path / "run"
    out.mkdir()
    (path := out / "run.mcap").write_bytes(damaged)
    log = read_run_log(path, analysis=False)
    assert log.generations == () and len(log.damage) == 2
    with pytest.raises(CorruptLogError) as refused:
        check_resumable(log)
    with pytest.raises(CorruptLogError) as resumed:
        run(config, RunSettings(out_dir=out, workers=0, resume=path), evaluator=LocalEvaluator())
    message = str(resumed.value)
    assert message == str(refused.value)
    assert f"{path} is corrupt at byte {chunks[1][0]} (chunk 1)" in message
    assert "no generation before it is complete" in message and f"head -c {chunks[1][0]} {path}" in message
    assert path.read_bytes() == damaged and sorted(p.name for p in out.iterdir()) == [".lock", "run.mcap"]


def test_a_log_with_no_complete_generation_names_the_gp_settings_that_differ(config, finished, tmp_path):
    """The restart of a log with no complete generation checks the run as a resume does, with the same message."""
    data = finished.run_log.read_bytes()
    path = tmp_path / "run.mcap"
    path.write_bytes(data[:_chunks(data)[1][0]])  # killed before generation 0 was written
    assert read_run_log(path).generations == ()
    with pytest.raises(RunLogError, match=r"written with other \[gp\] settings \(population\): resume with the same"):
        run(config, RunSettings(out_dir=tmp_path / "run", workers=0, resume=path, population=14),
            evaluator=LocalEvaluator())


# ----------------------------------------------------------------------------- the configuration of a damaged log


def test_the_configuration_of_a_log_damaged_past_its_run_record_is_read_and_the_resume_refusal_shown(
        config, finished, tmp_path, capsys):
    """A killed run's log (no indexes) with a chunk's length field broken: unknown channels lost, /run intact.

    Before the fix reading the configuration refused the log (any damage of unknown
    channels) with the reader's bare message; the resume's refusal says what is left.
    """
    data = finished.run_log.read_bytes()
    chunks = _chunks(data)
    start, _ = chunks[2]  # generation 1
    path = tmp_path / "run.mcap"
    path.write_bytes(_flipped(data[:chunks[3][1]], start + 3, 2))  # killed after the front's chunk
    (damage,) = read_run_log(path, analysis=False).damage
    assert damage.topics is None  # unknown channels: read_log(topics=("/run",)) refuses this
    logged, toml = logged_search_config(path)
    assert logged.gp == config.gp and toml is None
    out = tmp_path / "run"
    assert cli.main(["run", "--resume", str(path), "--out", str(out), "--workers", "0"]) == 2
    error = capsys.readouterr().err
    assert "the last good generation is 0" in error and f"head -c {start} {path}" in error, error
    assert not out.exists()  # the run never started: its new directory is not left behind


# ----------------------------------------------------------------------------- a hand-edited [gp]


@pytest.mark.parametrize(("change", "message"), [
    ({"population": 1}, "gp.population must be >= 2, got 1"),
    ({"population": 2.5}, "gp.population must be an integer, got 2.5"),
    ({"tournament_size": 0}, "gp.tournament_size must be >= 1, got 0"),
    ({"min_height": 3, "max_height": 2}, "gp.max_height must be >= gp.min_height (3), got 2"),
    ({"crossover_probability": 0.9}, "gp.crossover_probability + gp.mutation_probability must be <= 1"),
    ({"crossover": "two_point"}, "gp.crossover must be one of 'one_point', got 'two_point'"),
    ({"populaton": 16}, "unknown key gp.populaton (did you mean gp.population?)"),
    ({"constant_budget": 3}, "does not rebuild into the logged problem and [gp]"),
])
def test_a_hand_edited_gp_record_is_a_configuration_error_naming_the_key(finished, tmp_path, capsys, change,
                                                                          message):
    """The /run record rewritten with a bad ``settings.gp`` value, in a real MCAP file.

    Before the fix ``[gp]`` was rebuilt field by field without the checks of
    ``gp_settings`` (its comparison with the record could not fail): the run started and
    failed with a traceback deep in the search, or ran with settings no file may give.
    """
    def edit(topic: str, record: dict) -> dict:
        if topic == "/run":
            record["settings"]["gp"].update(change)
        return record

    path = _rewritten(finished.run_log, tmp_path / "run.mcap", edit)
    assert read_run_log(path).settings["gp"] != read_run_log(finished.run_log).settings["gp"]
    with pytest.raises(ConfigError) as caught:
        logged_search_config(path)
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value)
    out = tmp_path / "run"
    assert cli.main(["run", "--resume", str(path), "--out", str(out), "--workers", "0"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("crystalbox: error: ") and message in line
    assert not out.exists()


def test_an_unedited_log_gives_back_its_configuration(config, finished):
    logged, _ = logged_search_config(finished.run_log)
    assert logged.gp == config.gp and logged.search_problem == config.search_problem


# ----------------------------------------------------------------------------- what replay prints


def test_replay_shows_escape_codes_from_the_log_as_text(finished, tmp_path, capsys):
    """A log whose problem name, run id and laws carry ``ESC [ 2 J``: replay prints them escaped, never raw."""
    clear = "\x1b[2J"

    def edit(topic: str, record: dict) -> dict:
        if topic == "/run":
            record["problem_name"] += clear
            record["run_id"] += clear
        elif topic == "/generation":
            for member in record["population"]:
                member["infix"] += clear
        elif topic == "/front":
            for member in record["front"]:
                member["law"] += clear
        return record

    path = _rewritten(finished.run_log, tmp_path / "run.mcap", edit)
    log = read_run_log(path)
    assert clear in log.run["problem_name"] and all(clear in m.infix for m in log.front)  # the file holds them
    outputs = []
    for arguments in ([], ["--generation", "1"], ["--json"]):
        assert cli.main(["replay", str(path), *arguments]) == 0
        outputs.append(capsys.readouterr().out)
    table, generation, summary = outputs
    for text in outputs:
        assert "\x1b" not in text, text
    assert f"{log.run['problem_name'][:-len(clear)]}\\x1b[2J" in table and "\\x1b[2J" in table.split("final front:")[1]
    assert f"run {log.run_id[:-len(clear)]}\\x1b[2J:" in table
    assert generation.count("\\x1b[2J") >= len(read_run_log(path).generations[-1].front) + 1
    assert json.loads(summary)["problem_name"] == log.run["problem_name"]  # JSON escapes it, and keeps it exact


def test_the_coordinator_exports_what_resume_refusals_are_made_of():
    assert CorruptLogError is runlog.CorruptLogError and issubclass(CorruptLogError, RunLogError)
    assert callable(check_resumable)
