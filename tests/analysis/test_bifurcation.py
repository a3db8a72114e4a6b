"""Folds, Hopf points and end points against independent computations.

* Folds: residual and Jacobian determinant at the located point, and a brute-force scan
  that counts equilibria by multi-start Newton on a fine grid of k.
* Hopf points: eigenvalues recomputed by Newton at k on both sides (a complex pair whose
  real part changes sign), and the crossing located a second way (Brent on the real part).
* The birth of the locked state from the trivial state against the Cartesian
  linearisation written by hand from the paper's a0, c0, c1, a1.
* The number of unstable eigenvalues changes at every fold and Hopf point.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from analysis.averaging import average
from analysis.bifurcation import bialternate, hopf_test
from analysis.branches import EndReason, PointKind
from analysis.arclength import ContinuationProblem, ContinuationSettings, correct_start
from analysis.continuation import continuation
from analysis.equilibria import EquilibriumSettings, start_states
from analysis.overrides import apply_overrides

from .conftest import law

C = 0.022  # the desync preset's coupling


@pytest.fixture(scope="module")
def desync(desync_problem):
    system = average(desync_problem, law(desync_problem, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "k", (0.0, 0.2))
    return problem, continuation(problem)


@pytest.fixture(scope="module")
def uncoupled(desync_problem):
    plain = apply_overrides(desync_problem, {"c": 0.0})
    system = average(plain, law(plain, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "k", (0.0, 0.2))
    return problem, continuation(problem)


def test_bialternate_product_has_the_pairwise_eigenvalue_sums(rng):
    for n in (2, 3, 5):
        a = rng.normal(size=(n, n))
        eigenvalues = np.linalg.eigvals(a)
        sums = [eigenvalues[i] + eigenvalues[j] for i in range(n) for j in range(i)]
        got = np.linalg.eigvals(bialternate(a))
        np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.array(sums)), atol=1e-10)
        assert hopf_test(a) == pytest.approx(np.prod(sums).real, rel=1e-9)


def _count_equilibria(problem: ContinuationProblem, value: float) -> int:
    """Distinct non-trivial equilibria at one k by multi-start Newton, phases compared modulo 2π."""
    found: list[np.ndarray] = []
    starts = start_states(problem.system, np.array([2.0, 2.0]),
                          EquilibriumSettings(amplitude_scales=(0.3, 0.7, 1.0), phase_starts=12))
    for start in starts:
        state = np.array(start, dtype=float)
        for _ in range(30):  # plain Newton: independent of the continuation's bordered solver
            value_here = problem.field(state, value)
            if not np.all(np.isfinite(value_here)) or np.max(np.abs(value_here)) < 1e-12:
                break
            state = state - np.linalg.solve(problem.jacobian(state, value), value_here)
            if not np.all(np.isfinite(state)) or np.any(np.abs(state[:2]) > 10):
                break
        state = np.array([abs(state[0]), abs(state[1]), state[2] + math.pi * ((state[0] < 0) + (state[1] < 0))])
        if not np.all(np.isfinite(state)):
            continue
        if np.any(state[:2] < 1e-3) or np.max(np.abs(problem.field(state, value))) > 1e-10:
            continue
        key = np.array([state[0], state[1], math.remainder(state[2], 2 * math.pi)])
        if not any(np.max(np.abs(key - other)) < 1e-6 for other in found):
            found.append(key)
    return len(found)


@pytest.mark.parametrize("case", ["desync", "uncoupled"])
def test_located_folds_vanish_the_determinant_and_match_a_brute_force_scan(case, request):
    problem, result = request.getfixturevalue(case)
    folds = [p for p in result.special_points if p.kind is PointKind.FOLD]
    assert folds
    for fold in folds:
        assert fold.located and fold.residual < 1e-9
        state = np.array(fold.state)
        assert np.max(np.abs(problem.field(state, fold.value))) < 1e-9
        jac = problem.jacobian(state, fold.value)
        singular = np.linalg.svd(jac, compute_uv=False)
        assert singular[-1] < 1e-9 * singular[0]
        assert abs(np.linalg.det(jac)) < 1e-9 * np.prod(singular[:-1])
        # Brute force: the number of equilibria changes by two across the fold, and only there.
        grid = fold.value + np.array([-1e-3, -1e-6, 1e-6, 1e-3])
        counts = [_count_equilibria(problem, k) for k in grid]
        assert counts[0] == counts[1] and counts[2] == counts[3]
        assert abs(counts[1] - counts[2]) == 2


def _eigenvalues_near(problem, special, value):
    state = correct_start(problem, np.array(special.state), value, ContinuationSettings())
    assert state is not None
    return problem.eigenvalues(state, value)


def test_hopf_point_is_a_complex_pair_crossing_found_a_second_way(desync):
    problem, result = desync
    hopfs = [p for p in result.special_points if p.kind is PointKind.HOPF]
    assert len(hopfs) == 1
    (hopf,) = hopfs
    assert hopf.located and hopf.residual < 1e-9
    pair = [e for e in hopf.eigenvalues if abs(e.imag) > 1e-6]
    assert len(pair) == 2 and max(abs(e.real) for e in pair) < 1e-9
    below, above = (_eigenvalues_near(problem, hopf, hopf.value + d) for d in (-1e-3, 1e-3))
    real = [max(e.real for e in v if abs(e.imag) > 1e-6) for v in (below, above)]
    assert real[0] * real[1] < 0  # the pair's real part changes sign

    def critical_real_part(k: float) -> float:
        return max(e.real for e in _eigenvalues_near(problem, hopf, k) if abs(e.imag) > 1e-6)

    second = brentq(critical_real_part, hopf.value - 1e-3, hopf.value + 1e-3, xtol=1e-13)
    assert hopf.value == pytest.approx(second, abs=1e-8)


@pytest.mark.parametrize("case", ["desync", "uncoupled"])
def test_unstable_count_changes_at_every_fold_and_hopf(case, request):
    problem, result = request.getfixturevalue(case)
    checked = 0
    for point in result.special_points:
        if point.kind not in (PointKind.FOLD, PointKind.HOPF):
            continue
        branch = result.branches[point.branch]
        # The branch points on either side (along the branch, not in k: a fold turns back).
        i = int(np.argmin(np.abs(branch.values - point.value) + np.linalg.norm(branch.states - point.state, axis=1)))
        counts = []
        for j in (max(i - 2, 0), min(i + 2, len(branch) - 1)):
            eigenvalues = np.linalg.eigvals(problem.jacobian(branch.states[j], branch.values[j]))
            counts.append(int(np.sum(eigenvalues.real > 1e-9)))
        expected = 1 if point.kind is PointKind.FOLD else 2
        assert abs(counts[0] - counts[1]) == expected, point.meaning
        checked += 1
    assert checked >= 2


def test_locked_state_is_born_where_the_trivial_state_changes_stability(desync, desync_problem):
    problem, result = desync
    births = [p for p in result.special_points if p.end_reason is EndReason.ZERO_AMPLITUDE and not any(p.state[:2])]
    assert len(births) == 1
    net = desync_problem.network
    w = np.mean(net.omega)
    nu = [(net.omega[j] ** 2 - w**2) / (2 * w) for j in range(2)]
    alpha = net.alpha[0]

    def growth(k: float) -> float:
        # Ȧ = M A with the paper's a0 = α − c − k, c0 = c, c1 = c − k, a1 = α − c (x_j = Re A e^{iωt}).
        m = np.array([[(alpha - C - k) / 2 - 1j * nu[0], C / 2], [(C - k) / 2, (alpha - C) / 2 - 1j * nu[1]]])
        return float(np.min(np.linalg.eigvals(m).real))

    expected = brentq(growth, 0.05, 0.15, xtol=1e-14)
    assert births[0].located and births[0].value == pytest.approx(expected, abs=1e-8)


def test_desync_critical_values_and_meanings(desync):
    """The figures quoted in the report (averaged model, c = 0.022, u = −k ẋ0)."""
    _, result = desync
    by_kind = {}
    for p in result.special_points:
        by_kind.setdefault(p.kind, []).append(p)
    (fold,) = by_kind[PointKind.FOLD]
    (hopf,) = by_kind[PointKind.HOPF]
    assert fold.value == pytest.approx(0.016322, abs=1e-6)
    assert "stable locked state" in fold.meaning and "lost" in fold.meaning
    assert hopf.value == pytest.approx(0.031194, abs=1e-6)
    assert "stable for k > 0.0311939" in hopf.meaning
    crossings = [p for p in result.special_points if "passes through zero" in p.meaning]
    assert len(crossings) == 2 and all(p.value == pytest.approx(C, abs=1e-9) for p in crossings)
    assert {p.branch for p in crossings} == {int(p.meaning.rsplit(" ", 1)[1]) for p in crossings}  # partners


def test_symmetry_breaking_branch_point_of_identical_oscillators(desync_problem):
    """ω1 = ω0, u = 0 (k = 0), continued in c: the anti-phase state (ψ = π, R0 = R1,
    R² = 4(α − 2c)/(αβ)) has the antisymmetric eigenvalue −α + 3c (δR0 = −δR1, decoupled
    from ψ since sin ψ = 0), so a pitchfork at c = α/3; the anti-phase state dies into the
    trivial state at c = α/2."""
    identical = apply_overrides(desync_problem, {"omega1": desync_problem.network.omega[0]})
    system = average(identical, law(identical, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "c2", (0.001, 0.06))
    result = continuation(problem)
    alpha = identical.network.alpha[0]
    (bp,) = [p for p in result.special_points if p.kind is PointKind.BRANCH]
    assert bp.located and bp.value == pytest.approx(alpha / 3, abs=1e-8)
    assert bp.state[0] == pytest.approx(bp.state[1], abs=1e-9) and abs(abs(bp.state[2]) - math.pi) < 1e-9
    radius = 2 * math.sqrt((alpha - 2 * bp.value) / alpha)
    assert bp.state[0] == pytest.approx(radius, rel=1e-9)
    singular = np.linalg.svd(problem.jacobian(np.array(bp.state), bp.value), compute_uv=False)
    assert singular[-1] < 1e-9 * singular[0]
    # The asymmetric branch (R0 ≠ R1) turns at the branch point: a pitchfork, named as such.
    (fold,) = [p for p in result.special_points if p.kind is PointKind.FOLD]
    assert fold.value == pytest.approx(alpha / 3, abs=1e-8) and fold.branch != bp.branch
    assert "pitchfork" in fold.meaning and "pitchfork" in bp.meaning
    # The anti-phase branch ends in the trivial state at c = α/2, without a fold there.
    births = [p for p in result.special_points if p.end_reason is EndReason.ZERO_AMPLITUDE]
    assert [p.branch for p in births] == [bp.branch] and births[0].value == pytest.approx(alpha / 2, abs=1e-8)
