"""Regimes from all attractors, against direct integration of the averaged system; the
``analyze --continue`` contract (regions, thresholds, cycle points, criticality)."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from analysis.branches import PointKind, SpecialPoint
from analysis.continuation import CRYSTALBOX
from analysis.frame import rotating_frame
from analysis.parameter_study import study_parameter
from analysis.orbits import OrbitSettings
from analysis.regimes import Regime, StableSegment, regime_map, trivial_segments
from crystalbox.cli import main
from workers import LocalEvaluator

from ..conftest import EXAMPLES
from .conftest import law


@pytest.fixture(scope="module")
def desync_json():
    """The issue's command: ``crystalbox analyze --law=-k*xdot0 --problem examples/desync.toml --continue k
    --range 0:0.2 --json`` (in this process; direct simulations on the compiled kernel)."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["analyze", "--law=-k*xdot0", "--problem", str(EXAMPLES / "desync.toml"), "--continue", "k",
                     "--range", "0:0.2", "--json"]) == 0
    return json.loads(printed.getvalue())


def _settles_on(problem, value: float, start_polar) -> str:
    """What the averaged system does at k = value, integrated in the frame of oscillator 1 (no continuation).

    ``equilibrium`` when the field has died out, else ``libration`` or ``rotation`` by
    whether arg z0 slips by 2π over the last 3000 time units.
    """
    candidate = law(problem, "-k*xdot0", k=value)
    frame = rotating_frame(problem, candidate, reference=1)
    solution = solve_ivp(lambda t, y: frame.system.vector_field(y), (0.0, 9000.0), frame.from_polar(start_polar),
                         method="LSODA", rtol=1e-9, atol=1e-11, dense_output=True)
    times = np.linspace(6000.0, 9000.0, 6001)
    states = solution.sol(times).T
    if np.max(np.abs(frame.system.vector_field(states[-1]))) < 1e-7:
        return "equilibrium"
    phase = np.unwrap(np.arctan2(states[:, 2], states[:, 1]))
    return "rotation" if abs(phase[-1] - phase[0]) > 2 * math.pi else "libration"


@pytest.mark.slow
def test_the_desync_window_is_bounded_by_the_fold_and_the_cycle_end(desync_json, desync_problem):
    regions = desync_json["regions"]
    assert [r["regime"] for r in regions] == ["phase_locked", "drifting", "libration", "phase_locked"]
    fold, cycle_end, hopf = desync_json["thresholds"]
    assert fold["kind"] == "fold" and fold["predicted"] == pytest.approx(0.01632158568, abs=1e-9)
    assert cycle_end["kind"] == "cycle_end" and 0.0275 < cycle_end["predicted"] < 0.0285
    assert hopf["kind"] == "hopf" and hopf["predicted"] == pytest.approx(0.0311938767, abs=1e-9)
    (point,) = [p for p in desync_json["special_points"] if p["kind"] == "hopf"]
    assert point["criticality"] == "super"  # not the window's edge: a stable libration is born below it
    # Independent: integrate the averaged equations in the middle of every region.
    start = np.array([1.9, 1.9, 0.3])
    expected = {"phase_locked": "equilibrium", "drifting": "rotation", "libration": "libration"}
    for region in regions:
        middle = 0.5 * (region["from"] + min(region["to"], 0.05))
        assert _settles_on(desync_problem, middle, start) == expected[region["regime"]], region
    # Just either side of the cycle end (1 %): rotation below, libration above.
    assert _settles_on(desync_problem, 0.99 * cycle_end["predicted"], start) == "rotation"
    assert _settles_on(desync_problem, 1.01 * cycle_end["predicted"], start) == "libration"


@pytest.mark.slow
def test_continue_json_has_regions_cycle_points_and_criticality(desync_json):
    data = desync_json
    assert {"parameter", "bounds", "state_names", "branches", "special_points", "regions", "thresholds", "cycles",
            "warnings", "notes"} <= set(data)
    assert data["regions"][1]["from"] == pytest.approx(0.01632158568, abs=1e-9)
    kinds = {p["kind"] for p in data["special_points"]}
    assert {"fold", "hopf", "endpoint", "cycle_end"} <= kinds
    (hopf,) = [p for p in data["special_points"] if p["kind"] == "hopf"]
    assert hopf["criticality"] == "super" and hopf["lyapunov"] < 0
    psi = data["state_names"].index("psi1")
    assert all(-math.pi < p["state"][psi] <= math.pi for p in data["special_points"])
    assert all(-math.pi < row[psi] <= math.pi for branch in data["branches"] for row in branch["states"])
    (edge,) = [t for t in data["thresholds"] if t["kind"] == "cycle_end"]
    assert edge["below"] == "drifting" and edge["above"] == "libration" and edge["predicted_by"] == "averaged"
    assert edge["full_system_below"] == "drifting" and edge["full_system_above"] == "locked"
    assert {"predicted", "full_system", "below", "above", "method"} <= set(edge)
    assert any("averaging predicts" in note for note in data["notes"])


@pytest.mark.slow
def test_the_full_system_decides_each_edge_of_the_desync_window(desync_json):
    """Bisection on the compiled kernel for the fold and the cycle end, the orbit's torus for the Hopf point."""
    fold, end, hopf = desync_json["thresholds"]
    assert (fold["full_system_below"], fold["full_system_above"]) == ("locked", "drifting")
    assert fold["full_system"] == pytest.approx(0.0168, rel=0.01)  # the full orbit's fold of cycles is at 0.01685
    assert (end["full_system_below"], end["full_system_above"]) == ("drifting", "locked")
    assert end["full_system"] == pytest.approx(0.0273, rel=0.01)
    low, high = end["search"]["bracket"]
    assert high - low <= 1.01e-3 * end["full_system"]
    assert "Neimark" in hopf["method"] and hopf["full_system"] == pytest.approx(0.02997, abs=2e-4)
    # The three edges keep their order on the full system: the window is (fold, cycle end).
    assert fold["full_system"] < end["full_system"] < hopf["full_system"] < hopf["predicted"]


def test_regions_list_coexisting_attractors_and_edges_snap_to_points():
    segments = [StableSegment(low=0.0, high=0.4, regime=Regime.PHASE_LOCKED),
                StableSegment(low=0.3, high=1.0, regime=Regime.DRIFTING)]
    fold = SpecialPoint(kind=PointKind.FOLD, parameter="k", value=0.4, state=(1.0, 1.0, 0.0), located=True,
                        bracket=(0.39, 0.41), residual=0.0, eigenvalues=(), branch=0, meaning="fold")
    result = regime_map("k", (0.0, 1.0), segments, [fold], samples=101)
    assert [(r.regime, r.attractors) for r in result.regions] == [
        (Regime.PHASE_LOCKED, (Regime.PHASE_LOCKED, Regime.DRIFTING)), (Regime.DRIFTING, (Regime.DRIFTING,))]
    (edge,) = result.edges
    assert edge.value == 0.4 and edge.point is fold and edge.kind == "fold"
    assert result.regime_at(0.2) is Regime.PHASE_LOCKED and result.regime_at(0.9) is Regime.DRIFTING


@pytest.mark.slow
def test_a_law_averaging_cannot_see_gets_its_critical_gain_from_the_full_systems_orbit(sync_problem):
    """cos ẋ1 (first harmonic zero on every orbit): harmonic balance and the full orbit predict, simulations decide."""
    study = study_parameter(sync_problem, law(sync_problem, "cos(xdot1)"), "gamma", (0.45, 1.0), engine=CRYSTALBOX,
                            evaluator=LocalEvaluator(), orbit_settings=OrbitSettings(rtol=1e-9, atol=1e-10),
                            harmonics=7)
    assert study.continuation is None and any("does not depend on gamma" in note for note in study.notes)
    frequencies = [h.frequency for h in study.harmonic.convergence]
    assert frequencies[-1] == pytest.approx(1.35738, abs=2e-5)  # the full system's locked frequency
    assert abs(frequencies[0] - 1.35738) > 0.01  # one harmonic (first order) does not get it
    (entry,) = study.thresholds
    assert entry.edge.kind == "cycle_fold" and entry.predicted == pytest.approx(0.48943, abs=1e-4)
    assert entry.predicted_by == "full_orbit"
    assert (entry.edge.below, entry.edge.above) == ("drifting", "phase_locked")
    assert entry.search.below == "drifting" and entry.search.above == "locked"
    assert entry.full_system == pytest.approx(entry.predicted, rel=2e-3)
    data = json.loads(json.dumps(study.to_json(), allow_nan=False))
    assert data["harmonic_balance"]["branch"]["folds"] and data["regions"][-1]["regime"] == "phase_locked"


def test_a_branch_starting_a_rounding_error_inside_the_bounds_covers_the_bound():
    """AUTO-07p starts its branches at k = 5e-12, not 0: no region of width 5e-12 may appear."""
    segments = [StableSegment(low=5e-12, high=1.0, regime=Regime.PHASE_LOCKED)]
    result = regime_map("k", (0.0, 1.0), segments, [], samples=101)
    assert [(r.low, r.high, r.regime) for r in result.regions] == [(0.0, 1.0, Regime.PHASE_LOCKED)]


def test_the_trivial_states_stability_is_located_not_sampled():
    """Amplitude death sets in where a locked branch dies: the edge is located, not a grid value."""
    edge = 0.0502074936748
    (segment,) = trivial_segments((0.0, 0.11), lambda c: c > edge)
    assert segment.low == pytest.approx(edge, abs=1e-12) and segment.high == 0.11
    assert segment.regime is Regime.QUENCHED
