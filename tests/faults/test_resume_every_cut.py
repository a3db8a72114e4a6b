"""Resume is byte-identical from every point a killed writer can leave (issue 15, item 5).

A finished run's log, written in small chunks so that there are many (and some end in
the middle of a generation's records), is cut after every chunk and after every chunk's
message indexes, the two places where a killed writer's file can end; each cut is
resumed in process, and its ``front.json`` must be the uninterrupted run's byte for byte,
its generations' records (population, front, the evolution's state, the counts) the
uninterrupted run's too.

The run is chosen so that the search reproduces an individual by reference (DEAP's
``varOr``), so that some generation's population holds one individual in several slots:
the state a resume must restore as it was (``same_as`` in the /generation record), which
it did not, and a run resumed after generation 1 ended with another front.
"""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path

import pytest
from mcap.records import Chunk, DataEnd, MessageIndex
from mcap.stream_reader import StreamReader

import crystalbox.io.runlog
from coordinator import RunSettings, run
from coordinator.replay import read_run_log
from coordinator.settings import SearchConfig, search_config
from workers import LocalEvaluator
from workers.fast import fast_trajectory

CHUNK_BYTES = 1500  # a generation's records are ~15 KB here (its /generation alone ~8 KB): many chunks each
# Generation-record fields that are not the search's state (timing, the workers present).
NOT_STATE = ("seconds", "workers")


def _short(config, **gp_changes: object) -> SearchConfig:
    """``config`` for a search of 50 periods at 1000 samples (milliseconds per law), with ``[gp]`` changes."""
    config = search_config(config)
    problem = config.problem
    simulation = dataclasses.replace(problem.simulation, t_end=50 * 2 * math.pi / problem.network.omega[0],
                                     n_samples=1000)
    return dataclasses.replace(config, problem=dataclasses.replace(problem, simulation=simulation),
                               gp=dataclasses.replace(config.gp, **gp_changes))


def _boundaries(data: bytes) -> list[int]:
    """Every offset at which a killed writer's file may end: after each chunk, after its message indexes.

    Found with MCAP's own stream reader, independently of the reader under test.
    """
    stream = io.BytesIO(data)
    cuts: list[int] = []
    previous = None
    for record in StreamReader(stream, emit_chunks=True).records:
        end = stream.tell()
        if isinstance(record, Chunk) or (isinstance(record, MessageIndex) and previous is not MessageIndex):
            cuts.append(end)
        elif isinstance(record, MessageIndex):
            cuts[-1] = end  # the last of a chunk's indexes ends the group
        previous = type(record)
        if isinstance(record, DataEnd):
            break
    return cuts


def _state(log_path: Path) -> list[dict]:
    """The /generation records of a log, without timing and worker counts."""
    log = read_run_log(log_path, analysis=False)
    return [{k: v for k, v in m.record.items() if k not in NOT_STATE} for m in log.messages
            if m.topic == "/generation"]


@pytest.mark.slow
def test_a_resume_from_every_chunk_cut_gives_the_byte_identical_front(desync_config, tmp_path, monkeypatch):
    config = _short(desync_config, population=16, generations=4, seed=2, target=None)
    monkeypatch.setattr(crystalbox.io.runlog, "CHUNK_SIZE", CHUNK_BYTES)
    whole = run(config, RunSettings(out_dir=tmp_path / "whole", workers=0, trajectory_points=50, preview_points=10),
                evaluator=LocalEvaluator(), trajectory=fast_trajectory)
    data = whole.run_log.read_bytes()
    state = _state(whole.run_log)
    # The condition of the bug: some population holds one individual in several slots.
    assert any(first != slot for record in state for slot, first in enumerate(record["evolution"]["same_as"]))
    cuts = _boundaries(data)
    messages = read_run_log(whole.run_log, analysis=False).messages
    assert len(cuts) > 4 * len(state)
    # Chunks end inside generations too: a cut there leaves some of a generation's /evaluation messages.
    inside = [cut for cut in cuts if [m.topic for m in messages if m.offset < cut][-1] == "/evaluation"]
    assert len(inside) >= len(state)
    differing = []
    for cut in cuts:
        cut_log = tmp_path / f"cut-{cut}.mcap"
        cut_log.write_bytes(data[:cut])
        resumed = run(config, RunSettings(out_dir=tmp_path / f"resumed-{cut}", workers=0, resume=cut_log),
                      evaluator=LocalEvaluator())
        if (resumed.front_json.read_bytes() != whole.front_json.read_bytes() or _state(resumed.run_log) != state
                or (resumed.evaluations, resumed.cache_hits) != (whole.evaluations, whole.cache_hits)):
            differing.append((cut, len(read_run_log(cut_log, analysis=False).generations)))
    assert not differing, f"cuts (byte, complete generations) resumed otherwise: {differing}"
