"""The averaged prediction against the full reference simulation (slow: DOP853 runs).

Ten parameter points at α = 0.1, including both paper presets uncontrolled, on both
sides of the locking boundary and away from it. 400 periods suffice: the slow time
scale at α = 0.1 is 2/α = 20, about 5 periods.
"""

from __future__ import annotations

import pytest

from analysis import validate

from .conftest import law

# (preset, formula, k, overrides, synchronised?) — the expected verdicts are not taken from
# the averaging: the presets' are the paper's, the others follow from Adler's condition
# (u = 0) or were read off the full simulation's observed frequencies.
POINTS = [
    ("sync", "0", 1.0, {}, False),  # detuning 0.04 > c = 0.022
    ("desync", "0", 1.0, {}, True),  # detuning 0.015 < c
    ("sync", "0", 1.0, {"c": 0.05}, True),
    ("sync", "0", 1.0, {"c": 0.01}, False),
    ("sync", "0", 1.0, {"c": 0.0}, False),
    ("desync", "0", 1.0, {"omega1": 1.3862943611198906}, True),
    ("desync", "-k*xdot0", 0.02, {}, False),
    ("desync", "-k*xdot0", 0.05, {}, True),
    ("sync", "-k*xdot0", 0.03, {"c": 0.06}, True),
    ("desync", "-k*xdot0", 0.04, {"c": 0.03}, True),
]


@pytest.fixture(scope="module")
def comparisons(sync_problem, desync_problem):
    problems = {"sync": sync_problem, "desync": desync_problem}
    results = []
    for preset, formula, k, overrides, expected in POINTS:
        problem = problems[preset]
        report = validate(problem, law(problem, formula, k=k), [overrides])
        (comparison,) = report.comparisons
        results.append((preset, formula, k, overrides, expected, comparison))
    return results


@pytest.mark.slow
def test_amplitudes_agree_within_five_percent(comparisons):
    assert len(comparisons) >= 10
    for preset, formula, k, overrides, _, c in comparisons:
        assert c.status == "success"
        assert c.amplitude_error < 0.05, (preset, formula, k, overrides, c)
        if c.stationary_amplitudes is not None:
            # locked: the stationary R_j themselves are what the simulation shows
            for r, a in zip(c.stationary_amplitudes, c.simulated_amplitudes):
                assert r == pytest.approx(a, rel=0.05)


@pytest.mark.slow
def test_sync_predictions_agree_with_the_simulation(comparisons):
    for preset, formula, k, overrides, expected, c in comparisons:
        assert c.simulated_synchronised is expected, (preset, formula, k, overrides, c.simulated_frequencies)
        assert c.predicted_synchronised is expected, (preset, formula, k, overrides)
        assert c.agrees
    verdicts = {c.predicted_synchronised for *_, c in comparisons}
    assert verdicts == {True, False}
