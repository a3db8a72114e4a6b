"""The reference evaluator reproduces the paper's result tables on its two presets.

Each law is a full 2000-period reference simulation (seconds each), so the laws are
separate tests that pytest-xdist spreads over the cores.
"""

from __future__ import annotations

import math

import pytest

from crystalbox import FrequencyMeasure, evaluate, parse_infix
from crystalbox.corpus import DESYNC_TABLE, SYNC_TABLE_LAWS
from crystalbox.evaluation import with_measure

pytestmark = pytest.mark.slow


def _gamma(config, formula: str) -> float:
    problem = config.problem
    return evaluate(problem, parse_infix(formula, problem.primitives), flag_quenching=False).costs[0]


def test_uncontrolled_sync_preset_beats_at_the_adler_frequency(sync_config):
    net = sync_config.problem.network
    detuning, c = net.omega[1] - net.omega[0], net.c2
    assert detuning > c  # outside the Arnold tongue, whose half-width is about c
    # Adler's equation dψ/dt = Δω − c sin ψ drifts at the beat frequency sqrt(Δω² − c²) ≈ 0.0334
    assert _gamma(sync_config, "0") == pytest.approx(math.sqrt(detuning**2 - c**2), abs=1e-3)


def test_uncontrolled_desync_preset_is_locked(desync_config):
    net = desync_config.problem.network
    assert net.omega[1] - net.omega[0] < net.c2  # inside the tongue
    # exp(-|ΔΩ|) = 1 up to one zero crossing of counting resolution (π / T ≈ 3.5e-4)
    span = desync_config.problem.simulation.t_end
    assert -math.log(_gamma(desync_config, "0")) <= math.pi / span + 1e-12


@pytest.mark.parametrize("formula", SYNC_TABLE_LAWS)
def test_sync_table(sync_config, formula):
    assert _gamma(sync_config, formula) == 0.0


@pytest.mark.parametrize(("formula", "expected"), DESYNC_TABLE)
def test_desync_table(desync_config, formula, expected):
    assert _gamma(desync_config, formula) == pytest.approx(expected, abs=0.002)


def test_best_desync_law_works_by_quenching_oscillator_zero(desync_config):
    problem = with_measure(desync_config.problem, FrequencyMeasure.ROBUST)
    result = evaluate(problem, parse_infix("-26*xdot0", problem.primitives))
    assert "quenched:0" in result.flags and "quenched:1" not in result.flags
    # quenched to about 1e-3 against an uncontrolled amplitude of about 2
    assert result.amplitude[0] < 0.01 < 1.0 < result.amplitude[1]
    assert result.penalty is None
