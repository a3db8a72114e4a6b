"""The MCAP run log: channels and schemas, per-generation flush, truncation, replay, resume (also after kill -9)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from coordinator import Progress, run
from coordinator.replay import RunLogError, format_replay, read_run_log, replay_json
from coordinator.runlog import SCHEMAS
from workers.service import fast_evaluator

ROOT = Path(__file__).resolve().parents[2]
KILL_DEADLINE = 60.0


class Stop(Exception):
    """Raised from the progress callback: a run killed after some generation."""


@pytest.fixture(scope="module")
def config(short_sync):
    return dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, population=16, generations=4))


@pytest.fixture(scope="module")
def uninterrupted(config, tmp_path_factory):
    return run(config, out_dir=tmp_path_factory.mktemp("a"), workers=0, local_evaluator=fast_evaluator,
               config_toml="# the text\n")


def _stop_at(generation: int):
    def progress(report: Progress) -> None:
        if report.generation == generation:
            raise Stop
    return progress


def test_every_channel_has_schema_valid_json_and_the_file_is_chunked_zstd_and_indexed(uninterrupted):
    path = uninterrupted.front_json.parent / "run.mcap"
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        topics: dict[str, list[dict]] = {}
        for schema, channel, message in reader.iter_messages():
            assert json.loads(schema.data) == SCHEMAS[channel.topic]
            assert message.log_time > 0 and message.publish_time > 0
            topics.setdefault(channel.topic, []).append(json.loads(message.data))
        (metadata,) = list(reader.iter_metadata())
    assert set(topics) == set(SCHEMAS) and len(topics["/run"]) == len(topics["/front"]) == 1
    for topic, records in topics.items():
        for record in records:
            assert set(SCHEMAS[topic]["required"]) <= set(record), topic
    assert metadata.name == "crystalbox.run" and metadata.metadata["config_toml"] == "# the text\n"
    assert topics["/run"][0]["config_toml"] == "# the text\n" and topics["/run"][0]["resumed_from"] is None
    assert topics["/front"][0]["front"] == json.loads(uninterrupted.front_json.read_text())
    assert len(topics["/evaluation"]) == sum(g.asked for g in uninterrupted.generations)


def test_replay_matches_the_run_result(uninterrupted):
    log = read_run_log(uninterrupted.front_json.parent / "run.mcap")
    assert not log.truncated and log.seed == uninterrupted.seed
    assert [(r.generation, r.asked, r.evaluations, r.cache_hits, r.evaluated, r.best_first_cost, r.front_size)
            for r in log.generations] == \
        [(g.generation, g.asked, g.asked, g.cache_hits, g.evaluated, g.best_first_cost, g.front_size)
         for g in uninterrupted.generations]
    assert (log.evaluations, log.cache_hits) == (uninterrupted.evaluations, uninterrupted.cache_hits)
    assert list(log.front) == json.loads(uninterrupted.front_json.read_text())
    summary = replay_json(log)
    assert json.loads(json.dumps(summary)) == summary and summary["finished"]
    assert len(format_replay(log).splitlines()) == 1 + 1 + len(log.generations) + 1 + len(log.front)
    assert "generation 2:" in format_replay(log, generation=2)
    with pytest.raises(ValueError, match="not in the log"):
        format_replay(log, generation=99)


def test_each_generation_is_on_disk_while_the_writer_is_open(config, tmp_path):
    seen: dict[int, list[int]] = {}

    def progress(report: Progress) -> None:
        if report.generation not in seen:  # the first report of a generation: the previous one is told
            seen[report.generation] = [r.generation for r in read_run_log(tmp_path / "run.mcap").generations]

    run(config, out_dir=tmp_path, workers=0, local_evaluator=fast_evaluator, progress=progress)
    assert seen == {g: list(range(g)) for g in range(config.gp.generations + 1)}


def test_a_truncated_log_reads_up_to_its_last_complete_generation(uninterrupted, tmp_path):
    data = (uninterrupted.front_json.parent / "run.mcap").read_bytes()
    counts = []
    for cut in (len(data) // 3, len(data) // 2, len(data) - 8):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        log = read_run_log(tmp_path / "cut.mcap")
        assert log.truncated
        counts.append(len(log.generations))
    assert counts == sorted(counts) and counts[-1] == len(uninterrupted.generations)
    (tmp_path / "none.mcap").write_bytes(data[:20])
    with pytest.raises(RunLogError):
        read_run_log(tmp_path / "none.mcap")


def test_resume_after_a_stop_gives_the_byte_identical_front(config, uninterrupted, tmp_path):
    with pytest.raises(Stop):
        run(config, out_dir=tmp_path / "b", workers=0, local_evaluator=fast_evaluator, progress=_stop_at(3))
    old = read_run_log(tmp_path / "b" / "run.mcap")
    assert [r.generation for r in old.generations] == [0, 1, 2] and old.front is None
    resumed = run(config, out_dir=tmp_path / "c", workers=0, local_evaluator=fast_evaluator,
                  resume=tmp_path / "b" / "run.mcap")
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()
    assert (resumed.evaluations, resumed.cache_hits) == (uninterrupted.evaluations, uninterrupted.cache_hits)
    log = read_run_log(tmp_path / "c" / "run.mcap")
    assert log.run["resumed_from"]["run_id"] == old.run_id and log.run["resumed_from"]["generation"] == 2
    assert [r.generation for r in log.generations] == list(range(config.gp.generations + 1))
    # Resuming the finished log in place continues nothing and rewrites the same front.
    again = run(config, out_dir=tmp_path / "c", workers=0, local_evaluator=fast_evaluator,
                resume=tmp_path / "c" / "run.mcap")
    assert again.front_json.read_bytes() == uninterrupted.front_json.read_bytes()


def test_resume_from_a_log_truncated_after_generation_2(config, uninterrupted, tmp_path):
    data = (uninterrupted.front_json.parent / "run.mcap").read_bytes()
    cut = next(n for n in range(len(data) // 4, len(data), 64)
               if (tmp_path / "cut.mcap").write_bytes(data[:n])
               and len(read_run_log(tmp_path / "cut.mcap").generations) == 3)
    assert cut
    resumed = run(config, out_dir=tmp_path / "d", workers=0, local_evaluator=fast_evaluator,
                  resume=tmp_path / "cut.mcap")
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()


def test_resume_refuses_other_settings(config, uninterrupted, tmp_path):
    with pytest.raises(RunLogError, match="population"):
        run(config, out_dir=tmp_path, workers=0, local_evaluator=fast_evaluator, population=12,
            resume=uninterrupted.front_json.parent / "run.mcap")


_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from conftest import shorten
from crystalbox import load_config
from coordinator import run
from workers.service import fast_evaluator

def slow(problem):
    evaluate = fast_evaluator(problem)
    def slowly(laws):
        time.sleep(0.3)  # make a generation last long enough to be killed in the middle of it
        return evaluate(laws)
    return slowly

config = shorten(load_config({sync!r}), population=16, generations=4, target=None)
run(config, out_dir={out!r}, workers=0, local_evaluator=slow)
"""


@pytest.mark.slow
def test_resume_after_kill_9_mid_generation(config, uninterrupted, tmp_path):
    out = tmp_path / "killed"
    script = _CHILD.format(tests=str(ROOT / "tests" / "coordinator"), sync=str(ROOT / "examples" / "sync.toml"),
                           out=str(out))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(tmp_path / "child.log", "wb") as child_log:
        process = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=child_log)
    try:
        deadline = time.monotonic() + KILL_DEADLINE
        while True:
            assert process.poll() is None, (tmp_path / "child.log").read_text()
            assert time.monotonic() < deadline, "generation 2 did not reach the log in time"
            path = out / "run.mcap"
            if path.exists() and path.stat().st_size > 0:
                try:
                    if len(read_run_log(path).generations) >= 3:
                        break
                except RunLogError:  # the header is not written yet
                    pass
            time.sleep(0.02)  # polling a file: there is no event to wait on across processes
        process.send_signal(signal.SIGKILL)
        assert process.wait(timeout=10) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)
    killed = read_run_log(out / "run.mcap")
    assert killed.truncated and killed.front is None and len(killed.generations) in (3, 4)
    resumed = run(config, out_dir=tmp_path / "resumed", workers=0, local_evaluator=fast_evaluator,
                  resume=out / "run.mcap")
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()
