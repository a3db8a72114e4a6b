"""Pseudo-arclength continuation against the analytic uncoupled case and the averaged equations.

The uncoupled case (c = 0, u = −k ẋ0, the desync preset otherwise) is solvable by hand:
R0 decouples, R0² = 4(α − k)/(αβ), and oscillator 1 is forced by −k ẋ0 with the
strength E = k R0 / 2, so with Δν = (ω1² − ω0²)/(2ω)

    E cos ψ = (α/2) R1 (1 − β R1²/4),     E sin ψ = −Δν R1,
    E² = R1² [Δν² + (α/2)² (1 − β R1²/4)²].

Every branch point is checked against these, not only the end at k = α.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from analysis.averaging import average
from analysis.branches import EndReason, PointKind
from analysis.arclength import ContinuationProblem, ContinuationSettings, start_points
from analysis.continuation import continuation, iterate_branch, iterate_continuation
from analysis.engine import continue_law
from analysis.overrides import apply_overrides
from analysis.parameters import apply_parameter, continuation_parameter, parameter_names
from crystalbox import ConfigError

from .conftest import law

ALPHA = 0.1


@pytest.fixture(scope="module")
def uncoupled(desync_problem):
    problem = apply_overrides(desync_problem, {"c": 0.0})
    return problem, continue_law(problem, law(problem, "-k*xdot0", k=0.03), "k", (0.0, 0.2))


def _detuning(problem) -> float:
    w0, w1 = problem.network.omega
    return (w1**2 - w0**2) / (2 * (w0 + w1) / 2)


def test_settings_validate_with_messages():
    with pytest.raises(ValueError, match="min_step <= step <= max_step"):
        ContinuationSettings(step=1.0, max_step=0.1)
    with pytest.raises(ValueError, match="growth must be >= 1"):
        ContinuationSettings(growth=0.5)
    with pytest.raises(ValueError, match="amplitude_floor"):
        ContinuationSettings(amplitude_floor=0.0)


def test_uncoupled_branch_ends_at_k_equal_alpha(uncoupled):
    problem, result = uncoupled
    births = [p for p in result.special_points if p.end_reason is EndReason.ZERO_AMPLITUDE and p.value > 0.05]
    assert len(births) == 1
    (birth,) = births
    assert birth.kind is PointKind.ENDPOINT and birth.located
    assert birth.value == pytest.approx(ALPHA, abs=1e-6)
    assert abs(birth.value - ALPHA) < 1e-9  # the extrapolation is much better than asked
    assert birth.state[0] == 0.0 and birth.state[1] == 0.0  # both amplitudes vanish
    # Residual = |Re λ| of the Cartesian linearisation at the origin: (α − k)/2 there.
    assert birth.residual < 1e-9
    assert "trivial state" in birth.meaning and "not a fold" in birth.meaning
    branch = result.branches[birth.branch]
    assert branch.ends[1] is EndReason.ZERO_AMPLITUDE or branch.ends[0] is EndReason.ZERO_AMPLITUDE


def test_uncoupled_branches_follow_the_analytic_amplitude_law(uncoupled):
    problem, result = uncoupled
    nu = _detuning(problem)
    assert len(result.branches) == 2  # the R1-small branch from k = 0 to α, and the isola
    for branch in result.branches:
        k = branch.values
        r0, r1, psi = branch.states.T
        # k(R0) = α(1 − β R0²/4) is the well-conditioned form of R0² = 4(α − k)/(αβ) near R0 = 0.
        np.testing.assert_allclose(k, ALPHA * (1 - r0**2 / 4), atol=1e-10)
        away = r0 > 0.1  # where R0(k) itself is well conditioned
        np.testing.assert_allclose(r0[away], 2 * np.sqrt((ALPHA - k[away]) / ALPHA), rtol=1e-9)
        e = k * r0 / 2
        np.testing.assert_allclose(e**2, r1**2 * (nu**2 + (ALPHA / 2) ** 2 * (1 - r1**2 / 4) ** 2), atol=1e-12)
        np.testing.assert_allclose(e * np.sin(psi), -nu * r1, atol=1e-10)
        np.testing.assert_allclose(e * np.cos(psi), ALPHA / 2 * r1 * (1 - r1**2 / 4), atol=1e-10)


def test_isola_is_found_closed_and_its_folds_are_analytic(uncoupled):
    problem, result = uncoupled
    closed = [b for b in result.branches if b.ends == (EndReason.CLOSED, EndReason.CLOSED)]
    assert len(closed) == 1
    (isola,) = closed
    # Closed modulo 2π: last state equals the first up to a phase shift of 2πm.
    shift = (isola.states[-1] - isola.states[0])[2] / (2 * math.pi)
    assert abs(shift - round(shift)) < 1e-8
    np.testing.assert_allclose(isola.states[-1][:2], isola.states[0][:2], atol=1e-8)
    assert isola.values[-1] == pytest.approx(isola.values[0], abs=1e-10)
    # Folds in k: the isola's states with E(R1) at its local minimum near R1 = 2 (dE/dR1 = 0),
    # E = k R0(k)/2 solved for k on both sides of the maximum of E(k).
    from scipy.optimize import brentq, minimize_scalar

    nu = _detuning(problem)

    def e_of_r1(r1: float) -> float:
        return r1 * math.sqrt(nu**2 + (ALPHA / 2) ** 2 * (1 - r1**2 / 4) ** 2)

    e_min = minimize_scalar(e_of_r1, bounds=(1.5, 2.5), method="bounded", options={"xatol": 1e-12}).fun

    def gap(k: float) -> float:
        return k * math.sqrt((ALPHA - k) / ALPHA) - e_min

    expected = sorted((brentq(gap, 1e-6, 2 * ALPHA / 3, xtol=1e-15), brentq(gap, 2 * ALPHA / 3, ALPHA, xtol=1e-15)))
    folds = sorted(p.value for p in result.special_points if p.kind is PointKind.FOLD)
    assert len(folds) == 2
    np.testing.assert_allclose(folds, expected, atol=1e-8)


def test_phases_are_continuous_along_every_branch(uncoupled):
    _, result = uncoupled
    for branch in result.branches:
        assert np.max(np.abs(np.diff(branch.states[:, 2]))) < 0.5


@pytest.mark.parametrize(("formula", "name"), [("-k*xdot0", "delta_omega"), ("-k*sin(xdot0)", "k")])
def test_parameter_derivative_is_analytic(desync_problem, rng, formula, name):
    # The second case is averaged numerically (trapezoid rule over the fast phase).
    system, parameter = continuation_parameter(desync_problem, law(desync_problem, formula, k=0.03), name)
    problem = ContinuationProblem(system=system, parameter=parameter, bounds=(0.0, 0.05))
    for _ in range(5):
        state = np.array([rng.uniform(0.5, 2), rng.uniform(0.5, 2), rng.uniform(-3, 3)])
        value = rng.uniform(0.0, 0.05)
        h = 1e-6
        central = (problem.field(state, value + h) - problem.field(state, value - h)) / (2 * h)
        np.testing.assert_allclose(problem.derivative(state, value), central, atol=1e-8)


@pytest.mark.parametrize(("name", "value"), [("k", 0.04), ("c", 0.03), ("delta_omega", 0.02), ("gamma", 1.7)])
def test_parameter_directions_match_averaging_the_full_problem_at_the_value(desync_problem, name, value):
    found = law(desync_problem, "-k*xdot0", k=0.03)
    system, parameter = continuation_parameter(desync_problem, found, name)
    problem = ContinuationProblem(system=system, parameter=parameter, bounds=(-1.0, 2.0))
    full_problem, full_law = apply_parameter(desync_problem, found, name, value)
    direct = average(full_problem, full_law)
    state = np.array([1.3, 1.7, -0.8])
    np.testing.assert_allclose(problem.field(state, value), direct.vector_field(state), atol=1e-13)


def test_parameter_names_and_unknown_names(desync_problem):
    assert parameter_names(desync_problem, law(desync_problem, "-k*xdot0", k=0.03)) == (
        "k", "gamma", "c", "c1", "delta_omega"
    )
    assert parameter_names(desync_problem, law(desync_problem, "-0.5*xdot0"))[0] == "gamma"
    with pytest.raises(ConfigError, match="cannot continue in 'q'"):
        continuation_parameter(desync_problem, law(desync_problem, "-k*xdot0", k=0.03), "q")


def test_gain_on_a_law_without_constants_ends_where_the_damping_cancels_alpha(desync_problem):
    # u = −0.05 ẋ0 with c = 0: γ·0.05 = α at γ = 2 (the pitchfork of R0).
    problem = apply_overrides(desync_problem, {"c": 0.0})
    result = continue_law(problem, law(problem, "-0.05*xdot0"), "gamma", (0.5, 3.0))
    births = [p for p in result.special_points if p.end_reason is EndReason.ZERO_AMPLITUDE and p.value > 1.5]
    assert births and births[0].value == pytest.approx(2.0, abs=1e-8)


def test_iterator_yields_the_start_first_and_marks_the_end(desync_problem):
    system = average(desync_problem, law(desync_problem, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "k", (0.0, 0.2))
    (value, state), *_ = [s for s in start_points(problem, ContinuationSettings(start_values=1))]
    points = list(iterate_branch(problem, state, value, direction=1))
    assert points[0].value == value and np.allclose(points[0].state, state)
    assert all(p.end is None for p in points[:-1]) and points[-1].end is not None
    for p in points:
        assert np.max(np.abs(problem.field(p.state, p.value))) < 1e-10


def test_streaming_form_returns_the_same_result_and_every_start_lies_on_a_branch(desync_problem):
    system = average(desync_problem, law(desync_problem, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "k", (0.0, 0.2))
    settings = ContinuationSettings(start_values=5)
    iterator = iterate_continuation(problem, settings)
    streamed = []
    while True:
        try:
            streamed.append(next(iterator))
        except StopIteration as stop:
            result = stop.value
            break
    assert sum(len(b) for b in result.branches) <= len(streamed)
    assert {p.branch for p in streamed} == set(range(len(result.branches)))
    # Deduplication: giving every start twice changes nothing.
    starts = start_points(problem, settings)
    again = continuation(problem, settings, starts=starts + starts)
    assert len(again.branches) == len(result.branches)
    # Every equilibrium from the multi-start search is on one of the branches.
    from analysis.continuation import on_branch

    for value, state in starts:
        hits = sum(on_branch(problem, b.values, b.states, value, state, settings) for b in result.branches)
        assert hits == 1


def test_json_contract(desync_problem):
    result = continue_law(desync_problem, law(desync_problem, "-k*xdot0", k=0.03), "k", (0.0, 0.2))
    data = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert data["parameter"] == "k" and data["bounds"] == [0.0, 0.2] and data["state_names"] == ["R0", "R1", "psi1"]
    for branch in data["branches"]:
        n = len(branch["param"])
        assert len(branch["states"]) == len(branch["stable"]) == len(branch["unstable_count"]) == n
        assert all(isinstance(s, bool) for s in branch["stable"])
    kinds = {p["kind"] for p in data["special_points"]}
    assert kinds <= {"fold", "hopf", "branch", "endpoint"} and {"fold", "hopf", "endpoint"} <= kinds
    for point in data["special_points"]:
        assert isinstance(point["located"], bool) and len(point["state"]) == 3 and point["meaning"]
    values = [p["param"] for p in data["special_points"]]
    assert values == sorted(values)


def test_step_budget_ends_a_branch_with_max_steps(desync_problem):
    system = average(desync_problem, law(desync_problem, "-k*xdot0", k=0.0))
    problem = ContinuationProblem.of(system, "k", (0.0, 0.2))
    settings = ContinuationSettings(max_steps=3, start_values=1)
    result = continuation(problem, settings, starts=start_points(problem, settings)[:1])
    (branch,) = result.branches
    assert EndReason.MAX_STEPS in branch.ends and len(branch) <= 2 * 3 + 1
    ends = [p for p in branch.special_points if p.end_reason is EndReason.MAX_STEPS]
    assert ends and not ends[0].located and "increase max_steps" in ends[0].meaning
