"""The MCAP run log: channels and schemas, trajectories, the analysis log beside it, errors of the
command, per-generation flush, truncation, replay, resume (also after kill -9)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from coordinator import Progress, RunSettings, run
from coordinator.front import FRONT_MEMBER
from coordinator.evolution import Evolution
from coordinator.replay import RunLogError, format_replay, read_run_log, replay_json, resume_state
from coordinator.runlog import SCHEMAS, RunLogWriter, subsample_indices
from crystalbox import cli
from crystalbox.frequency import kuramoto_order_parameter
from analysis.log import AnalysisLogWriter, read_analysis_log
from crystalbox.io.runlog import LOG_FORMAT_VERSION, LogKind, analysis_log_path, read_log
from crystalbox.records import json_data
from workers import LocalEvaluator
from workers.fast import fast_trajectory

ROOT = Path(__file__).resolve().parents[2]
KILL_DEADLINE = 60.0
POINTS, PREVIEW = 300, 40


class Stop(Exception):
    """Raised from the progress callback: a run killed after some generation."""


@pytest.fixture(scope="module")
def config(short_sync):
    return dataclasses.replace(short_sync, gp=dataclasses.replace(short_sync.gp, population=16, generations=4))


@pytest.fixture(scope="module")
def uninterrupted(config, tmp_path_factory):
    return run(config, RunSettings(out_dir=tmp_path_factory.mktemp("a"), workers=0, config_toml="# the text\n",
                                   trajectory_points=POINTS, preview_points=PREVIEW),
               evaluator=LocalEvaluator(), trajectory=fast_trajectory)


def _stop_at(generation: int):
    def progress(report: Progress) -> None:
        if report.generation == generation:
            raise Stop
    return progress


def test_every_channel_has_its_schema_and_the_file_is_chunked_zstd_and_indexed(uninterrupted):
    path = uninterrupted.front_json.parent / "run.mcap"
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == \
            {topic: "msgpack" if topic == "/trajectory" else "json" for topic in SCHEMAS}
        topics: dict[str, list[dict]] = {}
        for schema, channel, message in reader.iter_messages():
            assert json.loads(schema.data) == SCHEMAS[channel.topic]
            assert message.log_time > 0 and message.publish_time > 0
            decode = msgpack.unpackb if channel.message_encoding == "msgpack" else json.loads
            topics.setdefault(channel.topic, []).append(decode(message.data))
        (metadata,) = list(reader.iter_metadata())
    # In process there are no workers: every channel but /worker has messages.
    assert set(topics) == set(SCHEMAS) - {"/worker"} and len(topics["/run"]) == len(topics["/front"]) == 1
    for topic, records in topics.items():
        for record in records:
            assert set(SCHEMAS[topic]["required"]) <= set(record), topic
    assert metadata.name == "crystalbox.run" and metadata.metadata["config_toml"] == "# the text\n"
    assert topics["/run"][0]["config_toml"] == "# the text\n" and topics["/run"][0]["resumed_from"] is None
    assert topics["/front"][0]["front"] == json.loads(uninterrupted.front_json.read_text())
    assert len(topics["/evaluation"]) == sum(g.asked for g in uninterrupted.generations)
    assert len(topics["/generation"]) == len(uninterrupted.generations)
    assert len(topics["/trajectory"]) == len(topics["/trajectory/preview"]) == len(uninterrupted.front)


def test_trajectories_are_the_front_laws_subsampled(config, uninterrupted):
    problem = config.search_problem
    log = read_run_log(uninterrupted.front_json.parent / "run.mcap")
    previews = read_log(log.path, topics=["/trajectory/preview"]).records("/trajectory/preview")
    assert [t["law"] for t in log.trajectories] == [m.infix for m in log.front]
    simulate = fast_trajectory(problem)
    n = problem.simulation.n_samples
    keep, keep_preview = subsample_indices(n, POINTS), subsample_indices(n, PREVIEW)
    assert (keep[0], keep[-1], len(keep), len(keep_preview)) == (0, n - 1, POINTS, PREVIEW)
    for member, record, preview in zip(uninterrupted.front, log.trajectories, previews, strict=True):
        assert record["tree"]["constants"] == dict(member.law.constants)  # fitted constants, as on the front
        trajectory = simulate(member.law)
        assert record["status"] == trajectory.status.code and (record["samples"], record["points"]) == (n, POINTS)
        # msgpack float64 is exact: the logged samples are the kernel's samples.
        assert np.array_equal(record["t"], trajectory.t[keep])
        assert np.array_equal(np.array(record["x"]).T, trajectory.x[keep], equal_nan=True)
        assert np.array_equal(np.array(record["xdot"]).T, trajectory.xdot[keep], equal_nan=True)
        if trajectory.status.ok:
            r = kuramoto_order_parameter(trajectory.x)  # on all samples, then subsampled
            assert np.array_equal(record["r"], r[keep]) and 0 <= min(record["r"]) <= max(record["r"]) <= 1 + 1e-12
        assert preview["points"] == PREVIEW and preview["t"] == [record_t for record_t in trajectory.t[keep_preview]]
        assert np.array_equal(np.array(preview["x"], dtype=float).T, trajectory.x[keep_preview], equal_nan=True)


def test_replay_matches_the_run_result(uninterrupted):
    log = read_run_log(uninterrupted.front_json.parent / "run.mcap")
    assert not log.truncated and log.seed == uninterrupted.seed and log.analysis_path is None
    assert [(r.generation, r.asked, r.evaluations, r.cache_hits, r.evaluated, r.best_first_cost, r.front_size)
            for r in log.generations] == \
        [(g.generation, g.asked, g.asked, g.cache_hits, g.evaluated, g.best_first_cost, g.front_size)
         for g in uninterrupted.generations]
    assert all(r.workers is None for r in log.generations)  # in process
    assert (log.evaluations, log.cache_hits) == (uninterrupted.evaluations, uninterrupted.cache_hits)
    assert [FRONT_MEMBER.to_record(m) for m in log.front] == json.loads(uninterrupted.front_json.read_text())
    summary = replay_json(log)
    assert json.loads(json.dumps(summary)) == summary and summary["finished"]
    assert len(summary["trajectories"]) == len(log.front)
    # header, table header, one row per generation, "final front:", the front, the trajectory line
    assert len(format_replay(log).splitlines()) == 1 + 1 + len(log.generations) + 1 + len(log.front) + 1
    assert "generation 2:" in format_replay(log, generation=2)
    with pytest.raises(ValueError, match="not in the log"):
        format_replay(log, generation=99)


def _continuation_json() -> dict:
    """A real ContinuationResult.to_json(): the analysis package's own result type, built by hand."""
    from analysis.branches import Branch, ContinuationResult, EndReason, PointKind, SpecialPoint

    fold = SpecialPoint(kind=PointKind.FOLD, parameter="k", value=0.25, state=(1.0, 1.2, 0.3), located=True,
                        bracket=(0.24, 0.26), residual=1e-12, eigenvalues=(0j, -1 + 0j, -2 + 0j), branch=0,
                        meaning="stable locked state loses stability (fold)")
    branch = Branch(parameter="k", values=np.array([0.1, 0.25]), states=np.array([[1.0, 1.1, 0.2], [1.0, 1.2, 0.3]]),
                    eigenvalues=np.array([[-0.1, -1, -2], [0, -1, -2]], dtype=complex),
                    stable=np.array([True, False]), unstable_count=np.array([0, 0]), special_points=(fold,),
                    ends=(EndReason.PARAMETER_BOUND, EndReason.MAX_STEPS))
    return ContinuationResult(parameter="k", bounds=(0.0, 1.0), state_names=("R0", "R1", "psi1"),
                              fixed={"c2": 0.1, "gamma": float("nan")}, branches=(branch,)).to_json()


def test_the_analysis_log_beside_the_run_log_is_read_by_replay(uninterrupted, tmp_path):
    run_log = tmp_path / "run.mcap"
    run_log.write_bytes((uninterrupted.front_json.parent / "run.mcap").read_bytes())
    log = read_run_log(run_log)
    continuation = _continuation_json()
    records = [{"run_id": log.run_id, "front_index": i, "source": "replay", "status": "ok",
                "law": {"tree": member.tree, "infix": member.infix},
                "simplified": {"infix": member.infix, "latex": "u", "tree": None},
                "averaged_equations": {"variables": ["R0", "R1", "psi1"],
                                       "equations": [{"lhs": "\\dot R_0", "rhs": "\\frac{R_0}{2}"}]},
                "equilibria": [{"state": [1.0, 1.2, 0.3], "stable": True, "eigenvalues": [[-0.1, 0.0]]},
                               {"state": (0.0, 0.0, float("nan")), "stable": None, "kind": "trivial"}],
                "continuation": [continuation],
                "critical_values": [{"parameter": "k", "predicted": 0.25, "full_system": 0.2625,
                                     "below": "phase_locked", "above": "drifting", "kind": "fold",
                                     "method": "bisection on direct simulations"}],
                "regions": [{"parameter": "k", "regions": [
                    {"from": 0.0, "to": 0.25, "regime": "phase_locked", "attractors": ["phase_locked"]},
                    {"from": 0.25, "to": 1.0, "regime": "drifting", "attractors": ["drifting"]}]}],
                "floquet": {"verdict": "stable", "multipliers": [[0.5, 0.0]], "message": None},
                "report": f"report-{i}.md"} for i, member in enumerate(log.front)]
    with AnalysisLogWriter(analysis_log_path(run_log), run_id=log.run_id, run_log=run_log) as writer:
        for record in records:
            writer.write("/analysis", record)
        with pytest.raises(RunLogError, match="lacks law"):
            writer.write("/analysis", {"run_id": log.run_id, "status": "ok"})
    assert analysis_log_path(run_log) == tmp_path / "analysis.mcap"
    stored = [dict(r) for r in read_analysis_log(tmp_path / "analysis.mcap")]
    assert stored[0]["equilibria"][1]["state"] == [0.0, 0.0, "nan"]  # JSON has no NaN: the log's convention
    records = json_data(records)
    assert stored == records
    assert read_analysis_log(tmp_path / "analysis.mcap")[0]["continuation"][0]["special_points"][0]["kind"] == "fold"
    contents = read_log(tmp_path / "analysis.mcap")
    assert contents.kind is LogKind.ANALYSIS and contents.metadata["crystalbox.analysis"]["run_id"] == log.run_id
    with pytest.raises(RunLogError, match="not a run log"):
        read_log(tmp_path / "analysis.mcap", LogKind.RUN)
    replayed = read_run_log(run_log)
    assert replayed.analysis_path == tmp_path / "analysis.mcap" and len(replayed.analysis) == len(log.front)
    text = format_replay(replayed)
    assert f"analysis ({tmp_path / 'analysis.mcap'}): {len(log.front)} law(s)" in text
    assert "k = 0.25 (full system 0.2625): fold, phase_locked → drifting" in text and "report report-0.md" in text
    assert replay_json(replayed)["analysis"] == records


def _foreign_mcap(path: Path, *, profile: str, library: str) -> None:
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile=profile, library=library)
        schema = writer.register_schema(name="x", encoding="jsonschema", data=b"{}")
        channel = writer.register_channel(topic="/run", message_encoding="json", schema_id=schema)
        writer.add_message(channel_id=channel, log_time=1, data=b"{}", publish_time=1)
        writer.finish()


@pytest.mark.parametrize("case, expected", [
    ("text", "is not an MCAP file"),
    ("version", "of format version 3; this crystalbox reads versions 1, 2"),
    ("profile", "is an MCAP file but not a crystalbox log"),
    ("missing", "No such file"),
])
def test_replay_of_a_bad_file_is_a_one_line_error_and_exit_2(case, expected, tmp_path, capsys):
    path = tmp_path / "run.mcap"
    if case == "text":
        path.write_text("generation,best\n0,0.5\n" * 20)
    elif case == "version":
        _foreign_mcap(path, profile="crystalbox", library="crystalbox run log 3")
    elif case == "profile":
        _foreign_mcap(path, profile="ros2", library="rosbag2")
    assert cli.main(["replay", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and captured.err.startswith("crystalbox: error: ") and expected in captured.err


def test_each_generation_is_on_disk_while_the_writer_is_open(config, tmp_path):
    seen: dict[int, list[int]] = {}

    def progress(report: Progress) -> None:
        if report.generation not in seen:  # the first report of a generation: the previous one is told
            seen[report.generation] = [r.generation for r in read_run_log(tmp_path / "run.mcap").generations]

    run(config, RunSettings(out_dir=tmp_path, workers=0), evaluator=LocalEvaluator(), progress=progress)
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
        run(config, RunSettings(out_dir=tmp_path / "b", workers=0), evaluator=LocalEvaluator(), progress=_stop_at(3))
    old = read_run_log(tmp_path / "b" / "run.mcap")
    assert [r.generation for r in old.generations] == [0, 1, 2] and old.front is None
    resumed = run(config, RunSettings(out_dir=tmp_path / "c", workers=0, resume=tmp_path / "b" / "run.mcap"),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()
    assert (resumed.evaluations, resumed.cache_hits) == (uninterrupted.evaluations, uninterrupted.cache_hits)
    log = read_run_log(tmp_path / "c" / "run.mcap")
    assert log.run["resumed_from"]["run_id"] == old.run_id and log.run["resumed_from"]["generation"] == 2
    assert [r.generation for r in log.generations] == list(range(config.gp.generations + 1))
    # Resuming the finished log in place continues nothing and rewrites the same front.
    again = run(config, RunSettings(out_dir=tmp_path / "c", workers=0, resume=tmp_path / "c" / "run.mcap"),
                evaluator=LocalEvaluator())
    assert again.front_json.read_bytes() == uninterrupted.front_json.read_bytes()


def test_resume_from_a_log_truncated_after_generation_2(config, uninterrupted, tmp_path):
    data = (uninterrupted.front_json.parent / "run.mcap").read_bytes()
    cut = next(n for n in range(len(data) // 4, len(data), 64)
               if (tmp_path / "cut.mcap").write_bytes(data[:n])
               and len(read_run_log(tmp_path / "cut.mcap").generations) == 3)
    assert cut
    resumed = run(config, RunSettings(out_dir=tmp_path / "d", workers=0, resume=tmp_path / "cut.mcap"),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()


def test_slots_holding_one_individual_are_logged_and_restored_as_one(config, uninterrupted, tmp_path):
    """DEAP's varOr reproduces by reference: the log says which slots share an individual, restore shares them."""
    log = read_run_log(uninterrupted.front_json.parent / "run.mcap")
    last = [m.record for m in log.messages if m.topic == "/generation"][-1]
    same_as = last["evolution"]["same_as"]
    assert len(same_as) == len(last["population"]) and any(first != slot for slot, first in enumerate(same_as))
    for slot, first in enumerate(same_as):
        assert last["population"][slot] == last["population"][first]
    state = resume_state(log, config.search_problem, config.gp)
    assert state.snapshot.same_as == tuple(same_as)
    population = Evolution.restore(config.search_problem, config.gp, state.snapshot).population
    assert [next(i for i, other in enumerate(population) if other is individual) for individual in population] == \
        same_as
    # A log's same_as is checked: one that names a later slot, or a slot with another law, is refused.
    path = uninterrupted.front_json.parent / "run.mcap"
    for bad in ([len(same_as) - 1] * len(same_as), [0] * len(same_as), same_as[:-1]):
        record = dict(last, evolution=dict(last["evolution"], same_as=bad))
        forged = tmp_path / "forged.mcap"
        contents = read_log(path)
        with RunLogWriter(forged, contents.records("/run")[0]) as writer:
            for message in contents.messages[1:]:
                if message.topic == "/generation" and message.record["generation"] == last["generation"]:
                    writer.write("/generation", record)
                else:
                    writer.write_bytes(message.topic, message.data)
        with pytest.raises(RunLogError, match="same_as"):
            resume_state(read_run_log(forged), config.search_problem, config.gp)


def test_resume_refuses_other_settings(config, uninterrupted, tmp_path):
    with pytest.raises(RunLogError, match="population"):
        run(config, RunSettings(out_dir=tmp_path, workers=0, population=12,
                                resume=uninterrupted.front_json.parent / "run.mcap"), evaluator=LocalEvaluator())


_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from conftest import shorten
from crystalbox import load_config
from coordinator import RunSettings, run
from workers import LocalEvaluator

class Slow(LocalEvaluator):
    def evaluate(self, problem, laws, *, timeout=None):
        time.sleep(0.3)  # make a generation last long enough to be killed in the middle of it
        return super().evaluate(problem, laws, timeout=timeout)

config = shorten(load_config({sync!r}), population=16, generations=4, target=None)
run(config, RunSettings(out_dir={out!r}, workers=0), evaluator=Slow())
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
    resumed = run(config, RunSettings(out_dir=tmp_path / "resumed", workers=0, resume=out / "run.mcap"),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == uninterrupted.front_json.read_bytes()


# ------------------------------------------------------------------------------ format version 1

V1_LOG = ROOT / "tests" / "data" / "run-v1.mcap"
V1_FRONT = ROOT / "tests" / "data" / "run-v1-front.json"
# How the previous release made V1_LOG and V1_FRONT (tests/data/README.md).
V1_COMMAND = ["run", str(ROOT / "examples" / "sync.toml"), "--population", "16", "--generations", "1", "--seed", "3",
              "--workers", "0"]


def test_a_version_1_log_is_replayed(capsys):
    assert read_log(V1_LOG).version == 1 and LOG_FORMAT_VERSION == 2
    log = read_run_log(V1_LOG)
    assert log.run["format_version"] == 1 and not log.truncated and [r.generation for r in log.generations] == [0]
    assert [FRONT_MEMBER.to_record(m) for m in log.front] == json.loads(V1_FRONT.read_text())
    assert log.generations[0].best_costs == (0.0, 2.0) and log.evaluations == 15 and log.cache_hits == 1
    assert cli.main(["replay", str(V1_LOG)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"run {log.run_id}: two-vdp-sync, seed 3, 1 complete generation(s)\n")
    assert out.endswith("final front:\n  0, 2  -xdot0\n  0, 2  -xdot1\n  0, 2  sin(xdot1)\n"
                        "trajectories of 3 front law(s), 2000 of 40000 samples each (/trajectory)\n")
    assert cli.main(["replay", str(V1_LOG), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["front"] == json.loads(V1_FRONT.read_text())


def test_resuming_a_version_1_log_gives_its_byte_identical_front(tmp_path, capsys):
    old = tmp_path / "old" / "run.mcap"
    old.parent.mkdir()
    old.write_bytes(V1_LOG.read_bytes())
    assert cli.main([*V1_COMMAND, "--out", str(tmp_path / "new"), "--resume", str(old)]) == 0
    capsys.readouterr()
    assert (tmp_path / "new" / "front.json").read_bytes() == V1_FRONT.read_bytes()
    resumed = read_log(tmp_path / "new" / "run.mcap")
    assert resumed.version == 2 and resumed.records("/run")[0]["format_version"] == 2
    assert resumed.records("/run")[0]["resumed_from"]["run_id"] == read_run_log(V1_LOG).run_id
    # The carried-over /evaluation messages are the version-1 bytes, still readable as version 2 records.
    assert [m.data for m in resumed.messages if m.topic == "/evaluation"] == \
        [m.data for m in read_log(V1_LOG).messages if m.topic == "/evaluation"]


def _v1_analysis_log(path: Path, record: dict) -> None:
    """An analysis log as version 1 wrote it: its header and a stored schema naming the required keys."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="crystalbox", library="crystalbox analysis log 1")
        schema = writer.register_schema(name="crystalbox.Analysis", encoding="jsonschema",
                                        data=json.dumps({"required": ["run_id", "law", "status"]}).encode())
        channel = writer.register_channel(topic="/analysis", message_encoding="json", schema_id=schema)
        writer.add_message(channel_id=channel, log_time=1, data=json.dumps(record).encode(), publish_time=1)
        writer.finish()


def test_null_numbers_of_a_version_1_analysis_log_are_read_as_nan(tmp_path):
    """Version 1 of the analysis service wrote some non-finite numbers as null."""
    run_log = tmp_path / "run.mcap"
    run_log.write_bytes(V1_LOG.read_bytes())
    record = {"run_id": "r", "status": "ok", "law": {"tree": {"tokens": ["xdot0"], "constants": {}}, "infix": "xdot0"},
              "critical_values": [{"parameter": "k", "value": None, "meaning": "not located"}]}
    _v1_analysis_log(analysis_log_path(run_log), record)
    log = read_run_log(run_log)
    assert log.analysis_version == 1 and log.analysis == (record,)
    assert "  [ok] xdot0; k = nan: not located\n" in format_replay(log)
    _v1_analysis_log(analysis_log_path(run_log), {key: value for key, value in record.items() if key != "law"})
    with pytest.raises(RunLogError, match="/analysis: message lacks law"):  # the schema stored in the file
        read_run_log(run_log)
