"""The entry point of ``crystalbox analyze``: its JSON contract and text report."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from analysis import analyze
from crystalbox import ConfigError

from .conftest import law


def test_json_contract_on_the_desync_preset(desync_problem):
    result = analyze(desync_problem, law(desync_problem, "0"))
    data = json.loads(json.dumps(result.to_json()))  # plain JSON all the way down
    assert set(data) == {"law", "simplified", "equations", "state_names", "equilibria", "synchronised", "warnings",
                         "notes", "explanations"}
    assert data["warnings"] == []  # u = 0 leaves first-order averaging valid
    assert data["law"] == "0.0" and data["simplified"] == "0"
    assert data["state_names"] == ["R0", "R1", "psi1"]
    assert len(data["equations"]) == 3 and all(e.startswith(r"\dot{") for e in data["equations"])
    assert data["synchronised"] is True
    trivial, *rest = data["equilibria"]
    assert trivial["state"] == {"R0": 0.0, "R1": 0.0, "psi1": None}
    assert trivial["stable"] is False and len(trivial["eigenvalues"]) == 4
    for equilibrium in rest:
        assert set(equilibrium) == {"state", "eigenvalues", "stable"}
        assert set(equilibrium["state"]) == {"R0", "R1", "psi1"}
        assert len(equilibrium["eigenvalues"]) == 3
        assert all(len(v) == 2 and all(math.isfinite(x) for x in v) for v in equilibrium["eigenvalues"])
    assert sum(e["stable"] for e in rest) == 1


def test_overrides_change_the_verdict(sync_problem):
    assert analyze(sync_problem, law(sync_problem, "0")).synchronised is False
    # c = 0.05 exceeds the detuning Δν ≈ 0.04: Adler locking.
    locked = analyze(sync_problem, law(sync_problem, "0"), {"c": 0.05})
    assert locked.synchronised is True and locked.problem.network.c2 == 0.05


def test_text_report_explains_the_paper_law(desync_problem):
    result = analyze(desync_problem, law(desync_problem, "-xdot0*exp(exp(k)+cos(k))", k=1.0))
    text = result.format_text()
    assert "linear velocity feedback on oscillator 0 with gain 26.01" in text
    assert "dR0/dt = " in text and "dpsi1/dt = " in text
    assert "prediction" in text and "qualitative" in text  # gain 26 ≫ ω: averaging out of its depth
    assert result.to_json()["simplified"].endswith("*xdot0")
    (warning,) = result.to_json()["warnings"]  # the JSON says what the text says
    assert "g_v = -26.0" in warning and "qualitative" in warning


def test_validity_is_judged_on_the_predicted_orbit(sync_problem):
    """cos ẋ1 has no gradient at the origin but a second-order effect; the warning says so."""
    (warning,) = analyze(sync_problem, law(sync_problem, "cos(xdot1)")).warnings
    assert "second order" in warning and "harmonic-balance" in warning
    assert analyze(sync_problem, law(sync_problem, "-k*xdot0", k=0.03)).warnings == ()


def test_numerically_averaged_law_has_no_equations_but_equilibria(sync_problem):
    result = analyze(sync_problem, law(sync_problem, "cos(exp(xdot1 + cos(cos(xdot0))))"))
    data = result.to_json()
    assert data["equations"] == []
    assert len(data["equilibria"]) >= 2
    for equilibrium in data["equilibria"][1:]:
        # every reported equilibrium is a root of the averaged field
        state = np.array([equilibrium["state"][n] for n in data["state_names"]])
        assert np.max(np.abs(result.system.vector_field(state))) < 1e-9
    assert "numerical" in result.format_text()


def test_unknown_override_is_a_config_error(sync_problem):
    with pytest.raises(ConfigError, match="'gamma'"):
        analyze(sync_problem, law(sync_problem, "0"), {"gamma": 1.0})
