"""The study of a law and its report: critical values against independent equilibrium searches
and direct simulations, the report's files, the /analysis record."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from analysis import EquilibriumSettings, average, find_equilibria, is_synchronised
from analysis.arclength import ContinuationSettings
from analysis.figures import draw_bifurcation
from analysis.parameters import continuation_parameter
from analysis.arclength import ContinuationProblem
from analysis.continuation import continuation
from analysis.report import analysis_record, stable_intervals, write_report
from analysis.study import Stage, StageStatus, StudySettings, locked_at, study_law
from analysis.thresholds import ThresholdSettings
from crystalbox import CrystalboxError, Problem, parse_infix
from analysis.log import CHANNELS as ANALYSIS_CHANNELS
from crystalbox.io.runlog import check_record
from workers.fast import FastEvaluator

from .conftest import law


class FastPairs:
    """An Evaluator on the compiled kernel, one set-up per problem."""

    def evaluate(self, problem, laws, *, timeout=None):
        return FastEvaluator(problem).evaluate_many(list(laws))


def synchronised_by_search(problem: Problem, formula: str, k: float) -> bool:
    """Independent of the continuation: multi-start Newton + integration at one k."""
    system = average(problem, parse_infix(formula, problem.primitives, {"k": k}))
    base = 2.0 / np.sqrt(np.asarray(problem.network.beta))
    search = find_equilibria(system, base, settings=EquilibriumSettings())
    return is_synchronised(search)


@pytest.fixture(scope="module")
def desync_k(desync_problem):
    system, parameter = continuation_parameter(desync_problem, law(desync_problem, "-k*xdot0", k=1.0), "k")
    return continuation(ContinuationProblem(system=system, parameter=parameter, bounds=(0.0, 0.2)),
                        ContinuationSettings())


def test_stable_intervals_of_the_paper_law_agree_with_independent_searches(desync_problem, desync_k):
    intervals = stable_intervals(desync_k)
    k_star = intervals[0][1]
    assert intervals[0][0] == 0.0 and 0.01 < k_star < 0.03  # the paper reads about 0.05 off its figure
    fold = next(p for p in desync_k.special_points if p.kind == "fold")
    assert k_star == pytest.approx(fold.value, abs=2e-4)
    # independent: the equilibrium search of analysis.equilibria on both sides of k*
    assert synchronised_by_search(desync_problem, "-k*xdot0", k_star - 2e-3)
    assert not synchronised_by_search(desync_problem, "-k*xdot0", k_star + 2e-3)
    for delta in (2e-3, -2e-3):
        assert locked_at(desync_k, fold.value - delta) is (delta > 0)


@pytest.mark.slow
def test_study_locates_each_edge_on_the_full_system_and_writes_the_report(desync_problem, tmp_path):
    # The problem's own window for the searches (the settled default is the CLI test's in test_regimes.py).
    settings = StudySettings(family_couplings=(1.0,), family_fractions=(1.0,), grid=3, thresholds=ThresholdSettings(),
                             two_parameter=True, floquet=None, orbits=None, harmonics=3, law_parameter_span=0.05)
    study = study_law(desync_problem, law(desync_problem, "-k*xdot0", k=1.0), settings, evaluator=FastPairs(),
                      trajectory=lambda p, l: FastEvaluator(p, flag_quenching=False).trajectory(l))
    assert not study.notes, study.notes
    (regimes,) = [m for m in study.regimes if m.parameter == "k"]
    assert [str(r.regime) for r in regimes.regions] == ["phase_locked", "drifting", "libration", "phase_locked"]
    fold = next(c for c in study.critical if c.parameter == "k" and c.edge.kind == "fold")
    assert fold.search.below == "locked" and fold.search.above == "drifting"
    # The full system's own edge lies within a few per cent of the averaged fold (0.016322).
    assert fold.full_system == pytest.approx(0.01686, rel=0.01)
    hopf = next(c for c in study.critical if c.parameter == "k" and c.edge.kind == "hopf")
    assert hopf.search is None and math.isnan(hopf.full_system)  # orbits=None: no torus search
    assert study.curves and {curve.kind for curve in study.curves} >= {"fold"}
    assert study.contours is not None and np.isfinite(study.contours.component("R0")).any()
    assert study.harmonic_balance is not None and study.harmonic_balance.convergence[-1].converged
    report = write_report(tmp_path, desync_problem, [study], title="test report")
    text = report.path.read_text(encoding="utf-8")
    assert f"{fold.predicted:.8g}" in text and f"{fold.full_system:.6g}" in text and "libration" in text
    for figure in report.figures:
        image = matplotlib.image.imread(figure)
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert f"]({figure.name})" in text
    record = analysis_record(study, run_id="run-1", source="cli", report=report.path)
    check_record("/analysis", record, ANALYSIS_CHANNELS)
    (k_regions,) = [r for r in record["regions"] if r["parameter"] == "k"]
    assert [r["regime"] for r in k_regions["regions"]][:3] == ["phase_locked", "drifting", "libration"]
    assert {"predicted", "full_system", "below", "above", "method"} <= set(record["critical_values"][0])
    assert record["cycles"] and record["warnings"] is not None


def test_bifurcation_figure_has_labelled_axes_and_a_legend(desync_k):
    figure = draw_bifurcation([("c = 0.022", desync_k)], title="t")
    axes = figure.axes
    assert [a.get_ylabel() for a in axes] == ["$R_0$", "$R_1$", r"$\Delta\Theta = \psi_1$"]
    assert all(a.get_xlabel() == "$k$" for a in axes)
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert "c = 0.022" in labels and "stable" in labels and "unstable" in labels and "fold" in labels


def test_a_large_network_gets_the_closed_form_prediction_of_r(tmp_path):
    from crystalbox import load_config

    problem = load_config(Path(__file__).resolve().parents[2] / "examples" / "network-global-100.toml").problem
    feedback = parse_infix("k*Xdot", problem.primitives, {"k": -0.2})
    study = study_law(problem, feedback, trajectory=lambda p, l: FastEvaluator(p, flag_quenching=False).trajectory(l))
    assert study.analysis is None and study.order_parameter is not None
    comparison = study.order_parameter
    assert comparison.predicted.status.ok and comparison.simulated_mean_r < 0.3
    assert abs(comparison.difference) < 0.02  # 0.094 predicted against 0.089 simulated at k = -0.2
    nonlinear = study_law(problem, parse_infix("sin(X)", problem.primitives), StudySettings())
    assert nonlinear.order_parameter is None and any("linear law" in note for note in nonlinear.notes)
    text = write_report(tmp_path, problem, [study, nonlinear], title="network").path.read_text(encoding="utf-8")
    assert "predicted mean Kuramoto r" in text and "linear law" in text


def test_a_failed_stage_is_data_in_the_study_the_report_and_the_record(desync_problem, tmp_path):
    """A stage that raises becomes a FAILED StageResult with the error; the others still run."""
    def no_kernel(problem, candidate):
        raise CrystalboxError("no simulation kernel in this test")

    settings = StudySettings(family_couplings=(), family_fractions=(), grid=0, two_parameter=False, floquet=None,
                             cycles=None, harmonics=0)
    study = study_law(desync_problem, law(desync_problem, "-k*xdot0", k=1.0), settings, trajectory=no_kernel)
    by_stage = {s.stage: s for s in study.stages}
    failed = by_stage[Stage.KURAMOTO]
    assert failed.status is StageStatus.FAILED and failed.value is None
    assert failed.message == "no simulation kernel in this test"
    assert study.kuramoto is None and study.unsuccessful == (failed,)
    assert by_stage[Stage.LAW_CONTINUATION].ok and study.law_continuation is by_stage[Stage.LAW_CONTINUATION].value
    assert study.analysis is not None and study.critical  # the fold at k = 0.0163 is still found
    text = write_report(tmp_path, desync_problem, [study], title="t").path.read_text(encoding="utf-8")
    assert "| Kuramoto order parameter, controlled and uncontrolled | **failed** | no simulation kernel" in text
    record = analysis_record(study, run_id="run-1", source="cli", report=None)
    check_record("/analysis", record, ANALYSIS_CHANNELS)
    assert record["status"] == "ok" and record["message"] == "kuramoto: failed: no simulation kernel in this test"
    stages = {s["stage"]: s for s in record["stages"]}
    assert stages["kuramoto"]["status"] == "failed" and stages["law_continuation"]["status"] == "ok"
