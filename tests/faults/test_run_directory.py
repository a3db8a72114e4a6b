"""The run directory never loses a log (issue 15, items 1-3; ``crystalbox run --resume LOG --out DIR``).

Real runs on a short sync problem, in process (``workers=0``) where the item is not about
the bus; real processes where it is about processes (a second run on the directory, a
file size limit at the end of a run); real MCAP files read back with the project's reader.
A full disk is the kernel's own: ``/dev/full`` (ENOSPC), or ``RLIMIT_FSIZE`` (EFBIG, with
SIGXFSZ ignored), set in this process for the moment of the write it is to fail.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coordinator import Progress, RunSettings, SearchObserver, load_search_config, read_run_log, run
from crystalbox.io.rundir import OutputWriteError, RunDirectory, RunDirectoryBusy
from crystalbox import cli
from crystalbox.errors import CrystalboxError
from crystalbox.io.runlog import LogWriter, read_log
from workers import LocalEvaluator

ROOT = Path(__file__).resolve().parents[2]
CRYSTALBOX = Path(sys.executable).with_name("crystalbox")
# Overrides the reference run is made with: a resume without the configuration file must take them from the log.
OVERRIDES = {"population": 16, "generations": 3, "seed": 11}
OVERRIDE_ARGS = ["--population", "16", "--generations", "3", "--seed", "11"]


class Stop(Exception):
    """Raised from the progress callback: a run stopped in some generation."""


def _stop_at(generation: int):
    def progress(report: Progress) -> None:
        if report.generation == generation:
            raise Stop
    return progress


@pytest.fixture(scope="module")
def config(short_toml):
    return load_search_config(short_toml)


@pytest.fixture(scope="module")
def reference(config, short_toml, tmp_path_factory):
    """The uninterrupted run with OVERRIDES, in process, its configuration text logged as the CLI logs it."""
    return run(config, RunSettings(out_dir=tmp_path_factory.mktemp("reference"), workers=0,
                                   config_toml=short_toml.read_text(), **OVERRIDES), evaluator=LocalEvaluator())


def _cut(log: Path, target: Path, generations: int) -> Path:
    """``log`` cut short (as a kill leaves it) at the shortest length that holds ``generations`` generations."""
    data = log.read_bytes()
    target.parent.mkdir(parents=True, exist_ok=True)

    def complete(size: int) -> int:
        target.write_bytes(data[:size])
        try:
            return len(read_run_log(target, analysis=False).generations)
        except CrystalboxError:  # the /run record is not complete yet
            return -1

    low, high = 1, len(data)  # complete() grows with the size: bisect for the first size holding enough
    while low < high:
        middle = (low + high) // 2
        if complete(middle) >= generations:
            high = middle
        else:
            low = middle + 1
    assert complete(low) == generations, f"no cut of {log} holds exactly {generations} complete generations"
    return target


def _no_partial_files(directory: Path) -> bool:
    return not any(path.name.endswith(".partial") for path in directory.iterdir())


# ----------------------------------------------------------------------------- item 1


def test_a_busy_port_at_start_up_leaves_the_log_to_resume_byte_identical(config, reference, router, tmp_path):
    """Resume in place over the bus on a port another router holds: start-up fails, the log is untouched.

    Before the fix the new log was opened (truncating ``run.mcap``) before the router.
    """
    out = tmp_path / "run"
    log = _cut(reference.run_log, out / "run.mcap", generations=2)
    before = log.read_bytes()
    with pytest.raises(CrystalboxError, match="cannot start a router"):
        run(config, RunSettings(out_dir=out, workers=1, listen=router, resume=log, **OVERRIDES))
    assert log.read_bytes() == before
    assert _no_partial_files(out) and not (out / "front.json").exists()
    # The directory is free again and the log resumes to the uninterrupted run's front.
    resumed = run(config, RunSettings(out_dir=out, workers=0, resume=log, **OVERRIDES), evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == reference.front_json.read_bytes()
    assert [r.generation for r in read_run_log(log).generations] == list(range(OVERRIDES["generations"] + 1))


def test_a_run_stopped_before_its_first_evaluation_leaves_no_log(config, tmp_path):
    """A run that never evaluates anything (stopped as generation 0 is asked) replaces nothing."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.mcap").write_bytes(b"the user's file")

    class StopAsAsked(Exception):
        pass

    from coordinator import SearchObserver

    class Stopper(SearchObserver):
        def generation_asked(self, asked) -> None:
            raise StopAsAsked

    with pytest.raises(StopAsAsked):
        run(config, RunSettings(out_dir=out, workers=0, **OVERRIDES), evaluator=LocalEvaluator(),
            observers=[Stopper()])
    assert (out / "run.mcap").read_bytes() == b"the user's file" and _no_partial_files(out)


# ----------------------------------------------------------------------------- item 2


@pytest.mark.slow
def test_a_second_run_on_the_directory_is_refused_naming_the_holder(short_toml, tmp_path):
    """Two real ``crystalbox run`` processes on one ``--out``: the second fails at once; the first's log is whole.

    Before the fix the second opened ``run.mcap`` with "wb" under the first.
    """
    out = tmp_path / "run"
    # A file, not a pipe, for its progress lines: nobody drains a pipe, and a full one blocks the writer.
    with open(tmp_path / "first.log", "wb") as first_log:
        first = subprocess.Popen([str(CRYSTALBOX), "run", str(short_toml), "--workers", "0", "--population", "16",
                                  "--generations", "100000", "--out", str(out)], cwd=ROOT,
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=first_log)
    try:
        deadline = time.monotonic() + 60
        while _generations(out / "run.mcap") < 1:  # the first run is going: its log holds a generation
            assert first.poll() is None, _text(tmp_path / "first.log")
            assert time.monotonic() < deadline, "the first run did not get going"
            time.sleep(0.05)  # polling files: there is no event to wait on across processes
        second = subprocess.run([str(CRYSTALBOX), "run", str(short_toml), "--workers", "0", "--generations", "1",
                                 "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2, second.stderr
        assert f'"pid": {first.pid}' in _text(out / ".lock")
        (line,) = second.stderr.strip().splitlines()
        assert line.startswith("crystalbox: error: the run directory") and f"pid {first.pid}" in line
        assert str(out / ".lock") in line
        assert first.poll() is None, "the first run kept running"
        first.send_signal(signal.SIGINT)
        assert first.wait(timeout=120) == 130, _text(tmp_path / "first.log")
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(timeout=10)
    # The first run's log: finished (footer written on Ctrl-C), every generation from 0 on, nothing foreign.
    assert not read_log(out / "run.mcap").truncated
    log = read_run_log(out / "run.mcap")
    assert log.generations and [r.generation for r in log.generations] == list(range(len(log.generations)))
    assert len(log.messages[0:1]) == 1 and sum(m.topic == "/run" for m in log.messages) == 1
    assert _no_partial_files(out) and _text(out / ".lock") == ""  # released: no holder any more


def _generations(path: Path) -> int:
    try:
        return len(read_run_log(path, analysis=False).generations)
    except (OSError, CrystalboxError):  # not there yet, or its first records not written yet
        return 0


def _text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


def test_the_lock_is_held_in_process_too(tmp_path):
    """``RunDirectory`` refuses a second holder in the same process (flock is per open file)."""
    with RunDirectory(tmp_path / "d") as held:
        assert json.loads((tmp_path / "d" / ".lock").read_text())["pid"] == os.getpid()
        with pytest.raises(RunDirectoryBusy, match=f"pid {os.getpid()}"):
            RunDirectory(tmp_path / "d").__enter__()
        assert held.locked
    with RunDirectory(tmp_path / "d"):  # released on exit
        pass


# ----------------------------------------------------------------------------- item 3


def test_a_full_disk_at_front_json_keeps_the_old_file_and_the_log_resumable(config, reference, tmp_path):
    """ENOSPC writing ``front.json``: a real one, from ``/dev/full``.

    The partial file ``front.json.partial`` (the fixed name :class:`RunDirectory` writes
    first) is a symlink to ``/dev/full``, so the write of ``front.json`` fails with the
    kernel's ENOSPC while every other file is on a normal disk. Before the fix the
    ``/front`` record came first and the error escaped without naming a file.
    """
    out = tmp_path / "run"
    out.mkdir()
    (out / "front.json").write_text("the front of an earlier run\n")
    (out / "front.json.partial").symlink_to("/dev/full")
    with pytest.raises(OutputWriteError) as caught:
        run(config, RunSettings(out_dir=out, workers=0, **OVERRIDES), evaluator=LocalEvaluator())
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"cannot write {out / 'front.json'}: No space left on device")
    assert f"crystalbox run --resume {out / 'run.mcap'} --out {out}" in message and "is unchanged" in message
    assert (out / "front.json").read_text() == "the front of an earlier run\n"  # never truncated
    assert not (out / "front.txt").exists()  # front.json first: nothing after it was attempted
    assert _no_partial_files(out) and os.path.exists("/dev/full")
    log = read_run_log(out / "run.mcap")
    assert not log.truncated and log.front is None
    assert len(log.generations) == OVERRIDES["generations"] + 1
    resumed = run(config, RunSettings(out_dir=out, workers=0, resume=out / "run.mcap", **OVERRIDES),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == reference.front_json.read_bytes()
    assert read_run_log(out / "run.mcap").front is not None


_LIMITED = """
import os, resource, signal, sys
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead of killing
os.execv(sys.argv[1], sys.argv[1:])
"""


@pytest.mark.slow
def test_a_file_size_limit_at_the_end_of_the_log_leaves_the_front_and_a_resumable_log(
        config, reference, short_toml, tmp_path):
    """EFBIG while the log's trajectories and ``/front`` are written, for real, without root.

    ``crystalbox run`` runs under ``RLIMIT_FSIZE`` (SIGXFSZ ignored, so the write fails
    with EFBIG, as a full disk fails with ENOSPC): the limit lets every generation into
    the log (it is the size of the whole log without trajectories, plus 2 KiB) but not
    the final front's trajectories (tens of KiB). Before the fix ``/front`` and the log's
    end came before ``front.json``: neither front file existed, and the error named no file.
    """
    plain = run(config, RunSettings(out_dir=tmp_path / "sized", workers=0, config_toml=short_toml.read_text(),
                                    **OVERRIDES), evaluator=LocalEvaluator())
    limit = plain.run_log.stat().st_size + 2048
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-c", _LIMITED.format(limit=limit), str(CRYSTALBOX), "run",
                             str(short_toml), *OVERRIDE_ARGS, "--workers", "0", "--out", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith(f"crystalbox: error: cannot write {out / 'run.mcap'}: File too large"), line
    assert "front.json and front.txt are written" in line
    assert f"crystalbox run --resume {out / 'run.mcap'} --out {out}" in line
    assert (out / "front.json").read_bytes() == reference.front_json.read_bytes()
    assert (out / "front.txt").read_text() == reference.front_table.read_text()
    # Cut back to the end of its last generation: it reads (and resumes) like a log killed there.
    assert (out / "run.mcap").stat().st_size <= limit and _no_partial_files(out)
    log = read_run_log(out / "run.mcap")
    assert log.front is None and len(log.generations) == OVERRIDES["generations"] + 1
    assert cli.main(["run", "--resume", str(out / "run.mcap"), "--out", str(out), "--workers", "0"]) == 0
    finished = read_run_log(out / "run.mcap")
    assert finished.front is not None and finished.trajectories and not finished.truncated
    assert (out / "front.json").read_bytes() == reference.front_json.read_bytes()


class _FileSizeLimit(SearchObserver):
    """Limits this process's file size (RLIMIT_FSIZE) to the log's size once ``generation`` is told.

    Told after the log's observers (``run(observers=...)``): the log is flushed and in
    place; the next generation's chunk, written ``headroom`` bytes past it, fails with
    EFBIG (SIGXFSZ ignored), as a disk that fills mid-run fails with ENOSPC.
    """

    def __init__(self, log: Path, generation: int, headroom: int) -> None:
        self.log, self.generation, self.headroom = log, generation, headroom
        self.complete_size: int | None = None

    def generation_told(self, told) -> None:
        if told.generation == self.generation:
            self.complete_size = self.log.stat().st_size
            resource.setrlimit(resource.RLIMIT_FSIZE, (self.complete_size + self.headroom,
                                                       resource.getrlimit(resource.RLIMIT_FSIZE)[1]))


@contextlib.contextmanager
def _file_size_limit_restored():
    """SIGXFSZ ignored, and RLIMIT_FSIZE back as it was at the end (however the block ends)."""
    limits = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limits)
        signal.signal(signal.SIGXFSZ, previous)


def _limited_run(config, out: Path, limit: _FileSizeLimit):
    with _file_size_limit_restored(), pytest.raises(OutputWriteError) as caught:
        run(config, RunSettings(out_dir=out, workers=0, **OVERRIDES), evaluator=LocalEvaluator(), observers=[limit])
    return str(caught.value)


def test_a_file_size_limit_crossed_mid_run_names_the_log_the_user_has_and_it_resumes(config, reference, tmp_path):
    """EFBIG writing generation 2, after the log was renamed into place: the error names ``run.mcap``.

    Before the fix it named ``run.mcap.partial``, the name the writer opened and a file
    that no longer exists.
    """
    out = tmp_path / "run"
    limit = _FileSizeLimit(out / "run.mcap", generation=1, headroom=1000)
    message = _limited_run(config, out, limit)
    assert "\n" not in message and "partial" not in message, message
    assert message.startswith(f"cannot write {out / 'run.mcap'}: File too large; the log {out / 'run.mcap'} holds "
                              f"the run up to generation 1: resume with "
                              f"`crystalbox run --resume {out / 'run.mcap'} --out {out}`"), message
    # Cut back to the end of generation 1 (the torn chunk of generation 2 gone): it resumes as a killed run's log.
    assert (out / "run.mcap").stat().st_size == limit.complete_size and _no_partial_files(out)
    log = read_run_log(out / "run.mcap")
    assert [r.generation for r in log.generations] == [0, 1] and not log.damage and log.front is None
    resumed = run(config, RunSettings(out_dir=out, workers=0, resume=out / "run.mcap", **OVERRIDES),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == reference.front_json.read_bytes()


def test_a_writer_that_fails_otherwise_as_it_closes_does_not_hide_the_write_error(config, reference, tmp_path,
                                                                                  monkeypatch, log_event):
    """The same failed write, and the log's close after it raising a ValueError instead of an OSError.

    The MCAP library's close after a failed flush is not bound to fail with an OSError
    (a closed stream raises ValueError): the writer's real close runs, and its failure is
    re-raised as a ValueError. Before the fix that ValueError escaped in place of the
    one-line write error, and the log was not cut back to its last complete generation.
    """
    real_close = LogWriter.close

    def close_failing_otherwise(writer: LogWriter) -> None:
        try:
            real_close(writer)
        except OSError as error:
            raise ValueError("I/O operation on closed file.") from error

    monkeypatch.setattr(LogWriter, "close", close_failing_otherwise)
    out = tmp_path / "run"
    limit = _FileSizeLimit(out / "run.mcap", generation=1, headroom=1000)
    with log_event("coordinator.run", "cannot finish") as warned:
        message = _limited_run(config, out, limit)
    assert message.startswith(f"cannot write {out / 'run.mcap'}: File too large; the log {out / 'run.mcap'} holds "
                              f"the run up to generation 1"), message
    assert warned.messages and "ValueError('I/O operation on closed file.')" in warned.messages[0]
    assert (out / "run.mcap").stat().st_size == limit.complete_size
    monkeypatch.undo()
    assert [r.generation for r in read_run_log(out / "run.mcap").generations] == [0, 1]
    resumed = run(config, RunSettings(out_dir=out, workers=0, resume=out / "run.mcap", **OVERRIDES),
                  evaluator=LocalEvaluator())
    assert resumed.front_json.read_bytes() == reference.front_json.read_bytes()


def test_a_disk_too_full_to_describe_the_lock_holder_does_not_stop_a_resume(config, reference, tmp_path, log_event):
    """The lock file is ``/dev/full``: its holder's description fails with a real ENOSPC.

    The lock is still taken (a second holder is refused, without a name) and the resume
    runs to the uninterrupted run's front. Before the fix the ENOSPC aborted the run.
    """
    out = tmp_path / "run"
    log = _cut(reference.run_log, out / "run.mcap", generations=2)
    (out / ".lock").symlink_to("/dev/full")
    with log_event("crystalbox.io.rundir", "cannot describe this run") as warned:
        with RunDirectory(out) as held:
            with pytest.raises(RunDirectoryBusy, match="another run .it has not described itself yet."):
                RunDirectory(out).__enter__()
            resumed = run(config, RunSettings(out_dir=out, workers=0, resume=log, **OVERRIDES),
                          evaluator=LocalEvaluator(), directory=held)
    assert len(warned.messages) == 1 and "No space left on device" in warned.messages[0]
    assert resumed.front_json.read_bytes() == reference.front_json.read_bytes()
    assert (out / ".lock").is_symlink() and os.path.exists("/dev/full")


# ----------------------------------------------------------------------------- the command checks before it locks


@pytest.mark.parametrize(("arguments", "message"), [
    (["{missing}"], "cannot read"),
    (["{config}", "--population", "1"], "population must be >= 2, got 1"),
    (["{config}", "--workers", "0", "--worker-wait", "5"], "worker_wait (--worker-wait) bounds the wait for workers"),
    (["{config}", "--workers", "0", "--analyze"], "--analyze receives the front over the bus"),
])
def test_a_command_refused_for_its_arguments_leaves_no_run_directory(short_toml, tmp_path, capsys, arguments,
                                                                    message):
    """A typo (a missing file, a bad override, options that do not go together): exit 2 and no directory.

    Before the fix the directory and its lock were created before the configuration was
    loaded, and ``--worker-wait`` with ``--workers 0`` was silently ignored.
    """
    out = tmp_path / "new" / "run"
    given = [a.format(missing=tmp_path / "missing.toml", config=short_toml) for a in arguments]
    assert cli.main(["run", *given, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "new").exists()


def test_a_run_that_fails_before_it_starts_removes_the_directory_it_created_only(reference, tmp_path, capsys):
    """A resume refused (other overrides) into a new ``--out``: removed with the parents made for it; others stay."""
    log = _cut(reference.run_log, tmp_path / "old" / "run.mcap", generations=2)
    fresh = tmp_path / "new" / "deeper" / "run"
    assert cli.main(["run", "--resume", str(log), "--out", str(fresh), "--workers", "0", "--population", "12"]) == 2
    assert "population" in capsys.readouterr().err and not (tmp_path / "new").exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    assert cli.main(["run", "--resume", str(log), "--out", str(existing), "--workers", "0", "--population", "12"]) == 2
    assert [p.name for p in existing.iterdir()] == [".lock"]  # it was there before: it stays
    with RunDirectory(tmp_path / "kept") as held:  # anything but the lock in it: kept
        (held.path / "notes.txt").write_text("mine\n")
        assert not held.discard_unused()
    assert (tmp_path / "kept" / "notes.txt").read_text() == "mine\n"


# ----------------------------------------------------------------------------- --resume LOG --out DIR


def test_resume_without_the_configuration_file_takes_it_and_the_overrides_from_the_log(
        reference, tmp_path, capsys):
    """``crystalbox run --resume LOG --out DIR``: no config argument, no overrides; given ones must match."""
    out = tmp_path / "run"
    log = _cut(reference.run_log, out / "run.mcap", generations=2)
    mismatch = cli.main(["run", "--resume", str(log), "--out", str(out), "--workers", "0", "--population", "12"])
    assert mismatch == 2 and "population" in capsys.readouterr().err
    assert cli.main(["run", "--resume", str(log), "--out", str(out), "--workers", "0"]) == 0
    assert (out / "front.json").read_bytes() == reference.front_json.read_bytes()
    resumed = read_run_log(out / "run.mcap")
    assert resumed.run["resumed_from"]["generation"] == 1
    assert resumed.run["config_toml"] == read_run_log(reference.run_log).run["config_toml"]
    assert resumed.settings["gp"] == read_run_log(reference.run_log).settings["gp"]
    nothing = cli.main(["run", "--out", str(out), "--workers", "0"])
    assert nothing == 2 and "needs a configuration file, or --resume" in capsys.readouterr().err


def test_a_log_with_no_complete_generation_restarts_from_its_configuration_and_seed(reference, tmp_path):
    """A log killed in generation 0 restarts the run: the front of a fresh run (before: "start the run afresh")."""
    out = tmp_path / "run"
    log = _cut(reference.run_log, out / "run.mcap", generations=0)
    assert cli.main(["run", "--resume", str(log), "--out", str(out), "--workers", "0"]) == 0
    assert (out / "front.json").read_bytes() == reference.front_json.read_bytes()
    restarted = read_run_log(out / "run.mcap")
    assert restarted.run["resumed_from"] is None and restarted.seed == OVERRIDES["seed"]
    assert [r.generation for r in restarted.generations] == list(range(OVERRIDES["generations"] + 1))
