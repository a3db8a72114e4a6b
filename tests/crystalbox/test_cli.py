"""`crystalbox evaluate`, run as a real process on a short version of the sync preset."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CRYSTALBOX = Path(sys.executable).with_name("crystalbox")


@pytest.fixture(scope="module")
def short_sync(tmp_path_factory) -> Path:
    """The sync preset over 100 periods instead of 2000 (same sample step)."""
    text = (ROOT / "examples" / "sync.toml").read_text()
    t_end = 100 * 2 * math.pi / math.log(4)
    text = text.replace("t_end = 9064.720283654387", f"t_end = {t_end!r}").replace("n_samples = 40000", "n_samples = 2000")
    path = tmp_path_factory.mktemp("config") / "short.toml"
    path.write_text(text)
    return path


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(CRYSTALBOX), *args], capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_json_output_has_the_documented_keys(short_sync):
    laws = ["0", "cos(xdot1)", "-xdot0", "exp(exp(exp(xdot0)))"]
    result = run("evaluate", str(short_sync), "--json", "--", *laws)
    assert result.returncode == 0, result.stderr
    records = json.loads(result.stdout)
    assert [r["law"] for r in records] == laws
    for record in records:
        documented = {"law", "length", "omega", "amplitude", "costs", "flags", "penalty", "elapsed_ms"}
        # Every field of the evaluation's one record, so that a new field shows without another edit.
        assert set(record) == documented | {"penalty_message", "steps", "rhs_calls", "constants"}
        assert isinstance(record["elapsed_ms"], float) and record["elapsed_ms"] > 0
    uncontrolled, cos_law, neg_law, blow_up = records
    assert uncontrolled["length"] == 1 and uncontrolled["penalty"] is None and uncontrolled["flags"] == []
    assert uncontrolled["costs"][0] == pytest.approx(abs(uncontrolled["omega"][0] - uncontrolled["omega"][1]))
    assert cos_law["costs"] == [0.0, 2.0]
    assert "quenched:0" in neg_law["flags"]
    assert blow_up["penalty"] in {"non_finite", "state_bound", "max_steps", "step_collapse"}
    # Non-finite numbers as the one JSON convention (crystalbox.records): lossless strings.
    assert blow_up["omega"] == ["nan", "nan"] and blow_up["costs"] == [1000.0, 4.0]


def test_both_evaluators_print_the_same_record(short_sync):
    laws = ["0", "sin(exp(xdot0))", "exp(exp(exp(xdot0)))"]
    fast = json.loads(run("evaluate", str(short_sync), "--json", "--evaluator", "fast", *laws).stdout)
    reference = json.loads(run("evaluate", str(short_sync), "--json", "--evaluator", "reference", *laws).stdout)
    for f, r in zip(fast, reference, strict=True):
        assert set(f) == set(r) and f["law"] == r["law"] and f["length"] == r["length"]
        assert (f["penalty"] is None) == (r["penalty"] is None) and f["flags"] == r["flags"]
        assert f["costs"] == pytest.approx(r["costs"], abs=2e-3)


def test_table_output_and_overrides(short_sync):
    result = run("evaluate", str(short_sync), "--measure", "robust", "--const", "k=0", "--", "0", "k", "-26*xdot0")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split()[:4] == ["law", "Ω0", "Ω1", "Γ1"]
    rows = {line.split()[0]: line.split() for line in lines[2:]}
    assert set(rows) == {"0", "k", "-26*xdot0"}
    assert rows["k"][1:4] == rows["0"][1:4]  # with k = 0 the law k is the uncontrolled system
    assert "quenched:0" in rows["-26*xdot0"][-1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["evaluate", "{config}", "xdot0 / xdot1"], "not in the function set"),
        (["evaluate", "{config}", "tan(xdot0)"], "unknown function 'tan'"),
        (["evaluate", "{config}", "--const", "q=1", "xdot0"], "no constant 'q'"),
        (["evaluate", "examples/missing.toml", "xdot0"], "cannot read"),
    ],
)
def test_bad_input_exits_2_with_one_line(short_sync, args, message):
    result = run(*[a.replace("{config}", str(short_sync)) for a in args])
    assert result.returncode == 2
    assert result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1 and message in result.stderr


def test_bad_config_key_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "examples" / "sync.toml").read_text().replace("alpha = 0.1", "alpha = -0.1"))
    result = run("evaluate", str(bad), "xdot0")
    assert result.returncode == 2
    assert "oscillators.alpha must be >= 0, got -0.1" in result.stderr


def test_run_checks_gp_and_its_overrides_exits_2(tmp_path):
    typo = tmp_path / "typo.toml"
    typo.write_text((ROOT / "examples" / "sync.toml").read_text().replace("population = 500", "populaton = 500"))
    result = run("run", str(typo), "--workers", "0", "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and result.stdout == ""
    assert "unknown key gp.populaton (did you mean gp.population?)" in result.stderr
    assert run("evaluate", str(typo), "--", "0").returncode == 0  # [gp] is the search's, not evaluate's
    small = run("run", "examples/sync.toml", "--workers", "0", "--population", "1", "--out", str(tmp_path / "o"))
    assert small.returncode == 2 and "population must be >= 2, got 1" in small.stderr
    worker = run("worker", "--connect", "tcp/127.0.0.1:9", "--worker-id", "w", "--procs", "2")
    assert worker.returncode == 2 and "--worker-id names one process" in worker.stderr


def test_the_process_starter_runs_the_installed_command(tmp_path):
    from crystalbox.io.processes import crystalbox_command, start_crystalbox, stop_processes

    assert crystalbox_command() == [str(CRYSTALBOX)]  # the console script beside this interpreter
    log = tmp_path / "logs" / "version.log"
    process = start_crystalbox(["--version"], log=log, environment={"CRYSTALBOX_TEST_MARK": "1"})
    assert process.wait(timeout=60) == 0
    assert log.read_text().startswith("crystalbox ")
    assert stop_processes([process], 1.0) == [0]


def test_analyze_json_has_the_documented_keys():
    result = run("analyze", "--law=-k*xdot0", "--problem", "examples/desync.toml", "--const", "k=0.05", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report) == {"law", "simplified", "equations", "state_names", "equilibria", "synchronised",
                           "warnings", "notes", "explanations"}
    assert report["law"] == "-k*xdot0" and report["simplified"] == "-0.05*xdot0"
    assert report["state_names"] == ["R0", "R1", "psi1"] and len(report["equations"]) == 3
    assert report["synchronised"] is True  # k = 0.05 damps oscillator 0, which locks to oscillator 1
    stable = [e for e in report["equilibria"] if e["stable"]]
    assert stable and all(set(e) == {"state", "eigenvalues", "stable"} for e in report["equilibria"])
    assert all(re < 0 for re, _ in stable[0]["eigenvalues"])


def test_analyze_overrides_and_errors():
    locked = run("analyze", "--law", "0", "--problem", "examples/sync.toml", "--set", "c=0.05", "--json")
    drifting = run("analyze", "--law", "0", "--problem", "examples/sync.toml", "--json")
    assert json.loads(locked.stdout)["synchronised"] is True  # c = 0.05 > detuning 0.04
    assert json.loads(drifting.stdout)["synchronised"] is False
    text = run("analyze", "--law", "0", "--problem", "examples/sync.toml")
    assert "not synchronised" in text.stdout and "dR0/dt" in text.stdout
    bad = run("analyze", "--law", "0", "--problem", "examples/sync.toml", "--set", "q=1")
    assert bad.returncode == 2 and "unknown model parameter 'q'" in bad.stderr


def test_validate_compares_with_a_full_simulation():
    result = run("validate", "--law", "0", "--problem", "examples/desync.toml", "--point", "c=0.022")
    assert result.returncode == 0, result.stderr
    assert "sync agreement 100%" in result.stdout and "sync True /True" in result.stdout


@pytest.mark.slow
def test_evaluate_through_router_and_workers_prints_the_local_output(short_sync):
    """`crystalbox router`, `crystalbox worker --procs 2` and `evaluate --connect`, all real processes."""
    from crystalbox.io.bus import free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    router = subprocess.Popen([str(CRYSTALBOX), "router", "--listen", endpoint], cwd=ROOT)
    worker = subprocess.Popen([str(CRYSTALBOX), "worker", "--connect", endpoint, "--procs", "2"], cwd=ROOT)
    try:
        laws = ["0", "-xdot0*exp(exp(k)+cos(k))", "exp(exp(exp(xdot0)))", "sin(exp(xdot0))"]
        remote = run("evaluate", str(short_sync), "--json", "--connect", endpoint, "--", *laws)
        local = run("evaluate", str(short_sync), "--json", "--", *laws)
        assert remote.returncode == 0, remote.stderr
        strip = lambda records: [{k: v for k, v in r.items() if k != "elapsed_ms"} for r in records]  # noqa: E731
        assert strip(json.loads(remote.stdout)) == strip(json.loads(local.stdout))
        worker.terminate()
        assert worker.wait(timeout=30) == 0  # SIGTERM ends the workers cleanly
    finally:
        for process in (worker, router):
            if process.poll() is None:
                process.kill()
                process.wait(timeout=30)


def test_run_writes_a_front_and_a_log_that_replay_reads(short_sync, tmp_path):
    out = tmp_path / "run"
    result = run("run", str(short_sync), "--workers", "0", "--population", "16", "--generations", "2",
                 "--seed", "5", "--out", str(out))
    assert result.returncode == 0, result.stderr
    # stderr is not a terminal here: plain progress lines, one per generation, no live display.
    lines = [line for line in result.stderr.splitlines() if line.startswith("generation ")]
    told = int(re.search(r"(\d+) generation\(s\)", result.stdout).group(1))  # the preset's target may stop it early
    assert [line.split(":")[0] for line in lines] == [f"generation {g}/2" for g in range(told)]
    assert all("16/16 evaluated" in line and "0 workers" in line for line in lines) and "\x1b[" not in result.stderr
    front = json.loads((out / "front.json").read_text())
    assert front and all(set(m) >= {"law", "tree", "length", "constants", "costs", "flags"} for m in front)
    replay = run("replay", str(out / "run.mcap"), "--json")
    assert replay.returncode == 0, replay.stderr
    log = json.loads(replay.stdout)
    assert [m["law"] for m in log["front"]] == [m["law"] for m in front]
    text = run("replay", str(out / "run.mcap"))
    assert "final front" in text.stdout
    missing = run("replay", str(tmp_path / "nothing.mcap"))
    assert missing.returncode == 2 and missing.stderr.startswith("crystalbox: error:")


def test_a_law_that_begins_with_a_minus_is_taken_as_the_value_of_law():
    # The form users type: --law "-k*xdot0" (argparse alone reads it as an option: "expected one argument").
    spaced = run("analyze", "--law", "-k*xdot0", "--problem", "examples/desync.toml", "--const", "k=0.05", "--json")
    joined = run("analyze", "--law=-k*xdot0", "--problem", "examples/desync.toml", "--const", "k=0.05", "--json")
    assert spaced.returncode == 0, spaced.stderr
    assert json.loads(spaced.stdout) == json.loads(joined.stdout)
    # A missing value is still argparse's own error, not a law called "--problem".
    missing = run("analyze", "--law", "--problem", "examples/desync.toml")
    assert missing.returncode == 2 and "expected one argument" in missing.stderr


def test_law_option_values_joins_only_a_law_or_range_that_begins_with_a_minus():
    from crystalbox.cli.common import law_option_values

    assert law_option_values(["analyze", "--law", "-k*xdot0", "--range", "-1:1", "--set", "c=-1"]) == [
        "analyze", "--law=-k*xdot0", "--range=-1:1", "--set", "c=-1"]
    assert law_option_values(["analyze", "--law", "--problem", "p.toml"]) == ["analyze", "--law", "--problem", "p.toml"]
    assert law_option_values(["evaluate", "p.toml", "--", "--law", "-x"]) == ["evaluate", "p.toml", "--", "--law", "-x"]
    assert law_option_values(["analyze", "--law"]) == ["analyze", "--law"]


def test_a_reader_that_goes_away_ends_the_command_quietly():
    # `crystalbox replay RUN.mcap | head`: the reader closes the pipe before the replay is printed.
    process = subprocess.Popen([str(CRYSTALBOX), "replay", str(ROOT / "tests" / "data" / "run-v1.mcap")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    process.stdout.close()  # before the child (still importing) writes a byte
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stderr
    assert stderr == b""


def test_version_and_help_load_no_service():
    version = run("--version")
    assert version.returncode == 0 and re.fullmatch(r"crystalbox \S+\n", version.stdout)
    assert run("--help").returncode == 0


def test_the_analysis_service_speaks_only_after_the_search_table(tmp_path, capsys):
    # run --analyze: the service's output goes to its log while the search owns the terminal,
    # and is relayed, in order and whole, once finish_analysis is called after the table.
    from types import SimpleNamespace

    from crystalbox.cli.analysis import finish_analysis

    log = tmp_path / "logs" / "analysis-service.log"
    log.parent.mkdir()
    with open(log, "wb") as output:
        child = subprocess.Popen(
            [sys.executable, "-c", "import sys, time\n"
             "for i in range(5):\n    print(f'[00:00:0{i}] stage {i}', file=sys.stderr, flush=True); time.sleep(0.3)\n"
             "print('[00:00:09] report written', end='', file=sys.stderr, flush=True)"],
            stdout=output, stderr=subprocess.STDOUT)
    result = SimpleNamespace(receipts=[SimpleNamespace(receiver=f"analysis-host-{child.pid}-{'b' * 32}")], front=[1, 2],
                             run_log=tmp_path / "run.mcap")
    print("the search's table")
    assert capsys.readouterr().err == ""  # nothing of the service before it is relayed
    finish_analysis(child, result, 0, log, nonce="b" * 32)
    relayed = capsys.readouterr().err.splitlines()
    # Every line, in order, the last one (no newline: the service was cut short) too.
    assert relayed[1:] == [f"[00:00:0{i}] stage {i}" for i in range(5)] + ["[00:00:09] report written"]
    assert "analysing the front (2 laws" in relayed[0] and str(log) in relayed[0]
