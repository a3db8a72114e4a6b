"""Equilibria and stability against analytic solutions (pitchfork, Adler locking)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis import EquilibriumSettings, Stability, average, find_equilibria, is_synchronised
from analysis.equilibria import classify, normalise

from .conftest import law, single_oscillator


@pytest.mark.parametrize("k", [0.0, 0.03, 0.07, 0.099])
def test_pitchfork_branch_below_k_equal_alpha(k):
    alpha, beta = 0.1, 2.0
    problem = single_oscillator(alpha=alpha, beta=beta)
    system = average(problem, law(problem, "-k*xdot0", k=k))
    search = find_equilibria(system, np.array([2 / math.sqrt(beta)]))
    trivial, *others = search.equilibria
    assert trivial.trivial and trivial.stability is Stability.UNSTABLE
    # Cartesian linearisation at zero: a double eigenvalue (α − k)/2.
    np.testing.assert_allclose([v.real for v in trivial.eigenvalues], [(alpha - k) / 2] * 2, atol=1e-15)
    assert len(others) == 1
    (branch,) = others
    radius = 2 * math.sqrt((alpha - k) / (alpha * beta))  # analytic: R² = 4(α − k)/(αβ)
    assert branch.state[0] == pytest.approx(radius, rel=1e-10)
    assert branch.eigenvalues[0].real == pytest.approx(-(alpha - k), rel=1e-9)  # d/dR of the normal form
    assert branch.stable and is_synchronised(search)
    if k == 0.0:
        assert branch.state[0] == pytest.approx(2 / math.sqrt(beta), rel=1e-12)


@pytest.mark.parametrize("k", [0.101, 0.2, 1.0])
def test_no_nontrivial_solution_beyond_k_equal_alpha(k):
    problem = single_oscillator(alpha=0.1, beta=1.0)
    system = average(problem, law(problem, "-k*xdot0", k=k))
    search = find_equilibria(system, np.array([2.0]))
    (trivial,) = search.equilibria
    assert trivial.trivial and trivial.stable
    assert not is_synchronised(search)


def _adler_locked_state(problem):
    """The symmetric locked state of two identical-gain diffusively coupled oscillators, by hand.

    R0 = R1 = R: ψ̇ = Δν − c sin ψ with Δν = (ω1² − ω0²)/(2ω), so sin ψ* = Δν / c (the
    stable root has cos ψ* > 0), and Ṙ = 0 gives R² = 4(α − c + c cos ψ*)/(αβ).
    """
    net = problem.network
    w = np.mean(net.omega)
    nu = (net.omega[1] ** 2 - net.omega[0] ** 2) / (2 * w)
    c, alpha, beta = net.c2, net.alpha[0], net.beta[0]
    psi = math.asin(nu / c)
    radius = 2 * math.sqrt((alpha - c + c * math.cos(psi)) / (alpha * beta))
    return radius, psi, nu


def test_desync_preset_locks_at_the_adler_solution(desync_problem):
    system = average(desync_problem, law(desync_problem, "0"))
    search = find_equilibria(system, np.array([2.0, 2.0]))
    radius, psi, _ = _adler_locked_state(desync_problem)
    stable = [e for e in search.equilibria if e.stable]
    assert len(stable) == 1
    (locked,) = stable
    np.testing.assert_allclose(locked.state, [radius, radius, psi], rtol=1e-9)
    assert is_synchronised(search)
    # the common frequency: ω_ref + θ̇0 lies between ω0 and ω1
    assert desync_problem.network.omega[0] < locked.frequency < desync_problem.network.omega[1]


def test_sync_preset_uncontrolled_has_no_locked_state(sync_problem):
    # Δν/c > 1: the Adler equation has no fixed point (the paper's "detuning 0.04 > c").
    net = sync_problem.network
    nu = (net.omega[1] ** 2 - net.omega[0] ** 2) / (2 * np.mean(net.omega))
    assert nu > net.c2
    system = average(sync_problem, law(sync_problem, "0"))
    search = find_equilibria(system, np.array([2.0, 2.0]), integration_starts=(np.array([1.0, 1.0, 0.0]),))
    assert not is_synchronised(search)
    assert any("still moving" in note for note in search.notes)
    assert all(not e.stable for e in search.equilibria)


def test_quenching_is_reported(sync_problem):
    # c = 0 and strong damping of oscillator 0: R0 → 0, its phase is undefined.
    from analysis import apply_overrides

    problem = apply_overrides(sync_problem, {"c": 0.0})
    system = average(problem, law(problem, "-k*xdot0", k=0.5))
    search = find_equilibria(system, np.array([2.0, 2.0]), integration_starts=(np.array([1.0, 1.0, 0.0]),))
    assert any("R0 decays to zero" in note and "quenched" in note for note in search.notes)


def test_classification_and_normalisation():
    assert classify(np.array([-1.0, -1e-3 + 2j]), 1e-9) is Stability.STABLE
    assert classify(np.array([-1.0, 1e-3]), 1e-9) is Stability.UNSTABLE
    assert classify(np.array([-1.0, 0.0]), 1e-9) is Stability.NEUTRAL
    np.testing.assert_allclose(normalise(np.array([-1.0, 2.0, 0.5]), 2), [1.0, 2.0, 0.5 - math.pi])
    np.testing.assert_allclose(normalise(np.array([1.0, -2.0, 0.5]), 2), [1.0, 2.0, 0.5 + math.pi - 2 * math.pi])


def test_settings_validate():
    with pytest.raises(ValueError, match="tolerance"):
        EquilibriumSettings(tolerance=0.0)
    with pytest.raises(ValueError, match="amplitude_scales"):
        EquilibriumSettings(amplitude_scales=())


def test_an_integration_whose_step_size_collapses_is_given_up_after_its_step_budget(sync_problem):
    """``xdot0*exp(-xdot1)`` from the uncontrolled limit cycle: LSODA's step collapses near t = 0.1 and
    ``crystalbox analyze`` ran for more than 15 minutes; now the integration stops at its step budget."""
    import time

    from analysis.equilibria import integrate_to_rest

    system = average(sync_problem, law(sync_problem, "xdot0*exp(-xdot1)"))
    settings = EquilibriumSettings(integration_max_steps=2000)
    started = time.perf_counter()
    end, note = integrate_to_rest(system, np.array([2.0, 2.0, 0.0]), settings)
    assert time.perf_counter() - started < 30.0
    assert note is not None and "given up after 2000 steps" in note and "no stationary state reached" in note
    assert end.shape == (3,) and np.all(np.isfinite(end))
    # find_equilibria reports it among its notes and goes on with the Newton starts.
    search = find_equilibria(system, np.array([2.0, 2.0]), integration_starts=(np.array([2.0, 2.0, 0.0]),),
                             settings=settings)
    assert any("given up after 2000 steps" in n for n in search.notes) and search.newton_runs > 0
    with pytest.raises(ValueError, match="integration_max_steps"):
        EquilibriumSettings(integration_max_steps=0)
