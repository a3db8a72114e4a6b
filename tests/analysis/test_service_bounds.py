"""The analysis service's bounds on what a front may cost it, and how ``run --analyze`` trusts its service
(issue 15 review of items 9-11): laws, nodes and time per front, one waiting front per run, memory
per law's process (a real child under ``RLIMIT_DATA``), fronts kept under ``--out``, constant names
that are continuation parameters, counts checked before anything is created, and receipts taken only
with the nonce the run gave its own service, within a deadline.

In-process and fast: the intake and the admission are what the bus callback runs; the memory limit
and the wait use real child processes.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from analysis import analyze
from analysis.isolation import Isolation, run_isolated
from analysis.service import (
    DEFAULT_MAX_LAWS,
    FrontIntake,
    FrontRefused,
    ServiceSettings,
    admit_laws,
    analyze_publication,
)
from crystalbox import CrystalboxError, ExpressionError, load_config, parse_infix
from crystalbox.cli import build_parser, main
from crystalbox.cli.analysis import (
    RECEIPT_NONCE_ENV,
    analysis_service_invocation,
    finish_analysis,
)
from crystalbox.io.protocol import FrontPublication, FrontSource

ROOT = Path(__file__).resolve().parents[2]


def _front(problem, run_id: str, formulas=("-k*xdot0",), constants=None) -> FrontPublication:
    return FrontPublication.of(run_id=run_id, problem=problem, generation=0, source=FrontSource.RUN,
                               laws=[(parse_infix(f, problem.primitives, constants or {"k": 0.05}), (0.0, 2.0), ())
                                     for f in formulas])


# ----------------------------------------------------------------- work per front (review item 2)


def test_a_front_is_bounded_in_laws_and_nodes_and_one_waits_per_run(short_problem):
    """40 laws: the service takes its default 32; a node budget of 10 takes two 4-node laws, lists the
    others as not analysed; a second front of a run already waiting is refused, taken again once out."""
    intake = FrontIntake(ServiceSettings())
    assert intake.offer(_front(short_problem, "a" * 32, ["-k*xdot0"] * 40)) == DEFAULT_MAX_LAWS == 32
    with pytest.raises(FrontRefused, match="a front of this run is waiting"):
        intake.offer(_front(short_problem, "a" * 32))
    assert intake.offer(_front(short_problem, "b" * 32)) == 1
    assert [intake.next(0.0).run_id for _ in range(2)] == ["a" * 32, "b" * 32]  # in the order taken
    assert intake.offer(_front(short_problem, "a" * 32)) == 1

    small = ServiceSettings(max_front_nodes=10)
    admitted = admit_laws(_front(short_problem, "c" * 32, ["-k*xdot0", "k*xdot1", "-k*xdot1"]), small)
    assert [item.law is not None for item in admitted] == [True, True, False]
    assert "beyond 10 nodes in all (--max-front-nodes)" in admitted[2].refusal


def test_laws_the_front_deadline_does_not_reach_are_reported_not_analysed(short_problem, tmp_path):
    """A front deadline already spent: no law's process is started, each law is reported with the reason."""
    settings = ServiceSettings(isolation=Isolation(front_deadline=1e-9))
    result = analyze_publication(_front(short_problem, "d" * 32, ("-k*xdot0", "k*xdot1")), tmp_path / "analysis",
                                 log_path=tmp_path / "analysis.mcap", settings=settings)
    assert [record["status"] for record in result.records] == ["failed", "failed"]
    assert all("the front's deadline of 1e-09 s (--front-deadline) was reached" in record["message"]
               for record in result.records)
    assert "--front-deadline" in result.report.path.read_text()


# ------------------------------------------------------------------------ memory (review item 3)


def _allocate_a_gibibyte(channel) -> dict:
    block = np.empty(2**27)  # 1 GiB of float64, not touched: costs no memory where it is allowed
    return {"allocated": int(block.nbytes)}


@pytest.mark.slow  # the forkserver's start, ~5 s on a loaded machine
def test_a_law_process_beyond_its_memory_limit_fails_with_the_limit_named():
    outcome = run_isolated(_allocate_a_gibibyte, deadline=60.0, max_memory_mb=256)
    assert not outcome.ok
    assert outcome.failure.startswith("memory limit of 256 MiB exceeded (--max-memory)")
    assert run_isolated(_allocate_a_gibibyte, deadline=60.0, max_memory_mb=2048).value == {"allocated": 2**30}


def test_a_front_whose_analysis_cannot_fit_in_memory_is_refused(short_problem):
    """100 oscillators and 100 000 samples: within a worker's limits (924 MiB to evaluate), but its
    Kuramoto traces alone take 0.9 GiB more in the analysis (the review's case: N = 512, 200 000 samples
    took 7.4 GB)."""
    big = load_config(ROOT / "examples" / "network-global-100.toml").problem
    assert big.network.size == 100
    big = dataclasses.replace(big, simulation=dataclasses.replace(big.simulation, n_samples=100_000))
    intake = FrontIntake(ServiceSettings(isolation=Isolation(max_memory_mb=2048)))
    laws = [f"-k*{big.primitives.sensors[0]}"]
    with pytest.raises(FrontRefused, match=r"its analysis needs about \d+ MiB, more than the 2048 MiB"):
        intake.offer(_front(big, "e" * 32, laws))
    assert intake.offer(_front(short_problem, "e" * 32)) == 1


# ------------------------------------------------------------------- disk use (review item 8)


def test_no_more_fronts_than_max_fronts_are_kept_under_out(short_problem, tmp_path):
    for name in ("one", "two"):
        (tmp_path / name).mkdir()
    (tmp_path / "not-a-front.txt").write_text("")
    intake = FrontIntake(ServiceSettings(), out=tmp_path, max_fronts=3)
    assert intake.offer(_front(short_problem, "f" * 32)) == 1  # two kept, none waiting
    with pytest.raises(FrontRefused, match=r"keeps 2 analysed fronts and 1 are waiting: at most 3 \(--max-fronts"):
        intake.offer(_front(short_problem, "g" * 32))


# --------------------------------------------------- constants named like parameters (review item 9)


@pytest.mark.parametrize("name", ["c", "c1", "delta_omega"])
def test_a_constant_named_like_a_continuation_parameter_is_refused_with_its_name(short_problem, name):
    problem = dataclasses.replace(short_problem, primitives=dataclasses.replace(short_problem.primitives,
                                                                                constants=(name,)))
    publication = _front(problem, "h" * 32, (f"-{name}*xdot0",), {name: 0.05})
    (item,) = admit_laws(publication, ServiceSettings())
    assert item.law is None and f"its constant(s) {name} are named like parameters of the analysis" in item.refusal
    with pytest.raises(ExpressionError, match=f"law constant.s. {name} clash with .* continuation parameters"):
        analyze(problem, publication.control_laws()[0])


def test_gamma_stays_a_constant_the_analysis_continues_in(short_problem):
    problem = dataclasses.replace(short_problem, primitives=dataclasses.replace(short_problem.primitives,
                                                                                constants=("gamma",)))
    (item,) = admit_laws(_front(problem, "i" * 32, ("-gamma*xdot0",), {"gamma": 0.05}), ServiceSettings())
    assert item.law is not None


# ------------------------------------------------------------------- counts checked (review item 13)


@pytest.mark.parametrize("command", ["analyze", "analysis-service"])
def test_a_negative_law_count_is_refused_before_anything_is_created(tmp_path, capsys, command):
    out = tmp_path / "out"
    arguments = (["analyze", str(tmp_path / "run.mcap"), "--report", str(out)] if command == "analyze" else
                 ["analysis-service", "--connect", "tcp/127.0.0.1:1", "--out", str(out)])
    with pytest.raises(SystemExit) as exit_:
        main([*arguments, "--laws", "-1"])
    assert exit_.value.code == 2 and "--laws: expected an integer >= 0, got '-1'" in capsys.readouterr().err
    assert not out.exists()


# ------------------------------------------------ the run's own service and its receipts (review item 5)


def test_the_command_line_of_the_runs_service_carries_out_run_id_and_the_nonce_apart(tmp_path):
    """What start_analysis_service runs: the real parser reads it back; the nonce is in the environment only."""
    nonce = "0123456789abcdef" * 2
    arguments, environment = analysis_service_invocation("tcp/0.0.0.0:7447", 3, out=tmp_path / "run",
                                                         run_id="ab" * 16, nonce=nonce)
    args = build_parser().parse_args(arguments)
    assert (args.handler.__name__, args.connect, args.once, args.laws, args.out, args.run_id) == (
        "analysis_service_command", "tcp/127.0.0.1:7447", True, 3, str(tmp_path / "run"), "ab" * 16)
    assert args.front_deadline > 0
    assert environment == {RECEIPT_NONCE_ENV: nonce} and not any(nonce in item for item in arguments)


def _child(seconds: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", f"import sys, time; print('working', file=sys.stderr, flush=True);"
                             f" time.sleep({seconds})"], stderr=subprocess.STDOUT, stdout=subprocess.DEVNULL)


def _result(tmp_path: Path, receiver: str) -> SimpleNamespace:
    not_a_log = tmp_path / "run.mcap"
    not_a_log.write_bytes(b"not an MCAP file")
    return SimpleNamespace(receipts=[SimpleNamespace(receiver=receiver)], front=[1], run_log=not_a_log)


def test_a_receipt_naming_the_services_pid_without_its_nonce_is_not_trusted(tmp_path, capsys):
    """A rogue names itself after our child's pid: the run does not wait for it, it analyses its own log here."""
    child = _child(30.0)
    try:
        result = _result(tmp_path, f"analysis-host-{child.pid}-beef")
        with pytest.raises(CrystalboxError, match="run.mcap"):  # the run's log (here not one) is read here
            finish_analysis(child, result, 0, tmp_path / "service.log", nonce="f" * 32)
        assert child.poll() is not None  # the service was stopped, not waited for
        assert "did not take the front in time" in capsys.readouterr().err
    finally:
        child.kill()
        child.wait()


def test_the_wait_for_the_runs_service_has_a_deadline(tmp_path, capsys):
    nonce = "e" * 32
    log = tmp_path / "service.log"
    with open(log, "wb") as output:
        child = subprocess.Popen([sys.executable, "-c", "import sys, time; print('working', file=sys.stderr, "
                                  "flush=True); time.sleep(60)"], stdout=output, stderr=subprocess.STDOUT)
    try:
        result = _result(tmp_path, f"analysis-host-{os.getpid()}-x-{nonce}")
        started = time.monotonic()
        with pytest.raises(CrystalboxError, match="run.mcap"):
            finish_analysis(child, result, 0, log, nonce=nonce, deadline=1.5)
        assert time.monotonic() - started < 20.0 and child.poll() is not None
        err = capsys.readouterr().err
        assert "analysing the front" in err and "did not finish in 1.5 s" in err
    finally:
        child.kill()
        child.wait()
