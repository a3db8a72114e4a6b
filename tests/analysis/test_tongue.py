"""The simulated Arnold tongue of the uncontrolled pair against Adler's phase equation."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from analysis.figures import draw_arnold_tongue, save
from analysis.tongue import arnold_tongue
from crystalbox import ControlLaw, Evaluation, Problem
from workers.fast import FastEvaluator


class FastUnflagged:
    """An Evaluator on the compiled kernel that does not flag quenching (the tongue is uncontrolled)."""

    def evaluate(self, problem, laws, *, timeout=None):
        return FastEvaluator(problem, flag_quenching=False).evaluate_many(list(laws))


def test_tongue_matches_adler_outside_a_margin(sync_problem, tmp_path):
    problem = sync_problem
    detunings = np.array([-0.06, -0.035, -0.01, 0.0, 0.01, 0.035, 0.06])
    couplings = np.array([0.005, 0.022, 0.045])
    tongue = arnold_tongue(problem, FastUnflagged(), detunings, couplings)
    assert tongue.frequency_difference.shape == (3, 7)
    checked = 0
    for i, c in enumerate(couplings):
        for j, d in enumerate(detunings):
            measured = tongue.frequency_difference[i, j]
            if abs(abs(d) - c) < 0.008:
                continue  # near the boundary the beat period exceeds the window
            checked += 1
            # Adler: dψ/dt = Δω − c sin ψ locks for |Δω| < c and beats at sqrt(Δω² − c²) outside.
            expected = math.sqrt(d * d - c * c) if abs(d) > c else 0.0
            assert measured == pytest.approx(expected, abs=2.5e-3), (c, d)
    assert checked >= 15
    assert tongue.locked(1e-3)[1, 3] and not tongue.locked(1e-3)[0, 0]
    figure = draw_arnold_tongue(tongue, title="uncontrolled", threshold=1e-3)
    (ax, _colourbar) = figure.axes
    assert "detuning" in ax.get_xlabel() and "coupling" in ax.get_ylabel()
    assert "Adler" in " ".join(t.get_text() for t in ax.get_legend().get_texts())
    path = save(figure, tmp_path / "tongue.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_tongue_rejects_an_empty_grid(sync_problem):
    problem = sync_problem
    with pytest.raises(ValueError, match="empty"):
        arnold_tongue(problem, FastUnflagged(), [], [0.01])
