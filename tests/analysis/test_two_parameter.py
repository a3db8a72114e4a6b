"""Two-parameter curves of folds and Hopf points in the (k, c) plane, and contour data.

Checks against independent computations: points of the fold curve are folds of a fresh
one-parameter continuation in k at that c; every point of the Hopf curve has a complex
pair on the imaginary axis; the Hopf curve ends where its pair turns real, on the fold
curve (a Bogdanov–Takens point lies on both); the contour data at c = 0 follow the
analytic R0 = 2√((α − k)/α) and are stable exactly between the isola's analytic folds.
"""

from __future__ import annotations

import numpy as np
import pytest

from analysis.branches import EndReason, PointKind
from analysis.arclength import ContinuationProblem, ContinuationSettings
from analysis.continuation import continuation
from analysis.parameters import continuation_parameters
from analysis.two_parameter import contour_data, continue_curve

from .conftest import law

ALPHA = 0.1


@pytest.fixture(scope="module")
def plane(desync_problem):
    found = law(desync_problem, "-k*xdot0", k=0.03)
    system, (k, c) = continuation_parameters(desync_problem, found, ("k", "c"))
    problem = ContinuationProblem(system=system, parameter=k, bounds=(0.0, 0.2))
    result = continuation(problem)
    (fold,) = [p for p in result.special_points if p.kind is PointKind.FOLD]
    (hopf,) = [p for p in result.special_points if p.kind is PointKind.HOPF]
    return {
        "system": system, "k": k, "c": c, "problem": problem,
        "fold": continue_curve(problem, fold, c, (0.0, 0.1)),
        "hopf": continue_curve(problem, hopf, c, (0.0, 0.1)),
    }


def test_fold_curve_points_are_folds_of_a_fresh_one_parameter_continuation(plane):
    curve = plane["fold"]
    assert curve.kind is PointKind.FOLD and curve.parameters == ("k", "c") and len(curve) > 10
    system = plane["system"]
    for (k, c), state in zip(curve.values, curve.states):
        values = {"k": k, "c2": c}
        assert np.max(np.abs(system.vector_field(state, values))) < 1e-9
        singular = np.linalg.svd(system.jacobian(state, values), compute_uv=False)
        assert singular[-1] < 1e-8 * singular[0]
    # Two interior points of the curve: a k-continuation at their c finds a fold at their k.
    for index in (len(curve) // 4, len(curve) // 2):
        k_curve, c_curve = curve.values[index]
        fixed = ContinuationProblem(system=system, parameter=plane["k"], bounds=(0.0, 0.2), fixed={"c2": c_curve})
        folds = [p.value for p in continuation(fixed).special_points if p.kind is PointKind.FOLD]
        assert min(abs(np.array(folds) - k_curve)) < 1e-7


def test_hopf_curve_has_a_pair_on_the_imaginary_axis_and_ends_on_the_fold_curve(plane):
    curve = plane["hopf"]
    system = plane["system"]
    for (k, c), state in zip(curve.values, curve.states):
        eigenvalues = np.linalg.eigvals(system.jacobian(state, {"k": k, "c2": c}))
        pair = [e for e in eigenvalues if abs(e.imag) > 1e-8]
        assert len(pair) == 2 and max(abs(e.real) for e in pair) < 1e-8
    # One end: the locked state shrinks into the trivial state as c -> 0 (k -> α there).
    assert EndReason.ZERO_AMPLITUDE in curve.ends
    # The other: the pair turns real, a Bogdanov–Takens point, which lies on the fold curve.
    assert EndReason.CORRECTOR_FAILED in curve.ends
    end = curve.values[-1] if curve.ends[1] is EndReason.CORRECTOR_FAILED else curve.values[0]
    gaps = np.linalg.norm(plane["fold"].values - end, axis=1)
    assert np.min(gaps) < 2e-3


def test_contour_data_follow_the_analytic_uncoupled_row(desync_problem):
    settings = ContinuationSettings(start_values=5)
    columns = np.array([0.03, 0.037, 0.038, 0.06, 0.088, 0.09])
    data = contour_data(desync_problem, law(desync_problem, "-k*xdot0", k=0.03), ("c", [0.0, 0.022]),
                        ("k", columns), settings)
    assert data.parameters == ("c", "k") and data.states.shape == (2, 6, 3)
    r0 = data.component("R0")[0]
    # The isola's folds are at k = 0.03749 and 0.08888 (test_continuation derives them by hand).
    inside = (columns > 0.0375) & (columns < 0.0888)
    np.testing.assert_array_equal(data.stable_count[0], inside.astype(int))
    np.testing.assert_allclose(r0[inside], 2 * np.sqrt((ALPHA - columns[inside]) / ALPHA), rtol=1e-9)
    assert np.all(np.isnan(r0[~inside]))
    # c = 0.022: the sync state is stable below the fold at 0.0163 and the small-R0 state above the Hopf at 0.0312.
    assert np.all(data.stable_count[1][columns > 0.0312] >= 1)
    json_data = data.to_json()
    assert json_data["components"]["R0"][0][0] == "nan"  # crystalbox.records.json_number: no stable state
