"""AUTO-07p as a second engine: its folds and Hopf points are the native engine's.

The comparison runs both engines on the paper's case (desync preset, u = −k·ẋ0, k over
[0, 0.2], c = 0.022 as in the preset, and the uncoupled c = 0 whose branch ends at
k = α = 0.1). AUTO is started on every branch the native engine found (one interior
point each), so both trace the same branches; the points are then located by two
independent methods (AUTO's secant location on its test functions versus the native
bisection + Newton on the minimally augmented system).

The generated Fortran is checked on its own: FUNC compiled with gfortran into a small
driver must give the crystalbox vector field, its Jacobian, and the parameter derivative
(against central differences) to rounding.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess

import numpy as np
import pytest

from analysis import average
from analysis.auto07p import (
    Auto07pError,
    AutoEngine,
    AutoSettings,
    auto07p_available,
    equation_file,
    fortran_float,
    parse_diagnostics,
    parse_diagram,
)
from analysis.branches import EndReason, PointKind
from analysis.arclength import ContinuationProblem
from analysis.continuation import CRYSTALBOX, continuation
from analysis.engine import Engine, continue_equilibria, continue_law
from analysis.parameters import continuation_parameter

from .conftest import law, single_oscillator

AVAILABLE, REASON = auto07p_available()


@pytest.fixture
def auto() -> None:
    """Skip (with the reason printed by -ra) where AUTO-07p cannot run."""
    if not AVAILABLE:
        pytest.skip(f"auto-07p not installed: {REASON}")


@pytest.fixture(scope="module")
def paper_system(desync_problem):
    return average(desync_problem, law(desync_problem, "-k*xdot0", k=0.0))


def _phase_gap(a, b, size: int) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    amplitudes = np.max(np.abs(a[:size] - b[:size]))
    phases = np.remainder(a[size:] - b[size:] + math.pi, 2 * math.pi) - math.pi
    return float(max(amplitudes, np.max(np.abs(phases), initial=0.0)))


def _compare_engines(native, automatic, size: int) -> list[tuple[str, float, float]]:
    """Every native fold/Hopf has an AUTO twin and vice versa; returns (kind, native, auto)."""
    pairs = []
    for kind in (PointKind.FOLD, PointKind.HOPF, PointKind.BRANCH):
        ours = [p for p in native.special_points if p.kind is kind]
        theirs = [p for p in automatic.special_points if p.kind is kind]
        assert len(ours) == len(theirs), (kind, [p.value for p in ours], [p.value for p in theirs])
        remaining = list(theirs)
        for p in ours:
            twin = min(remaining, key=lambda q: abs(q.value - p.value) + _phase_gap(q.state, p.state, size))
            remaining.remove(twin)
            assert twin.value == pytest.approx(p.value, abs=1e-5), (kind, p.value, twin.value)
            assert _phase_gap(twin.state, p.state, size) < 1e-4, (kind, p.state, twin.state)
            assert twin.located and twin.engine == "auto07p"
            assert twin.residual < 1e-9  # AUTO's point, checked with crystalbox's own vector field
            pairs.append((str(kind), p.value, twin.value))
    return pairs


def _compare_ends(native, automatic) -> None:
    """The same zero-amplitude and parameter-bound ends at the same parameter values.

    States are not compared: at a zero amplitude the phase of that oscillator is
    undefined (the engines may differ by π there).
    """
    for reason in (EndReason.ZERO_AMPLITUDE, EndReason.PARAMETER_BOUND):
        ours = sorted(p.value for p in native.special_points if p.end_reason is reason)
        theirs = sorted(p.value for p in automatic.special_points if p.end_reason is reason)
        np.testing.assert_allclose(theirs, ours, atol=1e-5, err_msg=str(reason))


def _starts_on(native):
    """One interior point of every native branch, as ``(value, state)``."""
    return [(float(b.values[len(b) // 2]), b.states[len(b) // 2]) for b in native.branches]


def _auto(system, parameter, starts, bounds, *, fixed=None, settings=AutoSettings()):
    """AUTO-07p through the one continuation call of the engine seam."""
    problem = ContinuationProblem.of(system, parameter, bounds, fixed)
    return continue_equilibria(problem, engine=AutoEngine(settings), starts=starts)


def test_paper_case_folds_and_hopf_points_agree(auto, paper_system):
    native = continuation(ContinuationProblem.of(paper_system, "k", (0.0, 0.2)))
    automatic = _auto(paper_system, "k", _starts_on(native), (0.0, 0.2))
    assert automatic.engine == "auto07p" and automatic.parameter == "k"
    pairs = _compare_engines(native, automatic, paper_system.size)
    _compare_ends(native, automatic)
    kinds = sorted(kind for kind, _, _ in pairs)
    # Where the synchronised state is lost (fold) and where a locked state regains
    # stability (Hopf): both engines must see at least these.
    assert "fold" in kinds and "hopf" in kinds
    # The meanings follow the unstable counts AUTO's eigenvalues give on either side.
    meanings = [p.meaning for p in automatic.special_points]
    assert any(re.match(r"fold at k = [0-9.]+: a stable and an unstable", m) for m in meanings), meanings
    assert any(re.match(r"Hopf point at k = [0-9.]+: the locked state regains stability", m) for m in meanings)
    for branch in automatic.branches:
        assert len(branch) >= 2
        assert branch.values.min() >= -1e-8 and branch.values.max() <= 0.2 + 1e-8
        assert branch.eigenvalues.shape == branch.states.shape
        # AUTO's stability flag (sign of its point number) agrees with its eigenvalues
        # away from the special points, where a real part is near zero.
        clear = np.all(np.abs(branch.eigenvalues.real) > 1e-4, axis=1)
        np.testing.assert_array_equal(branch.stable[clear], branch.unstable_count[clear] == 0)


def test_uncoupled_branch_ends_at_k_equal_alpha(auto, paper_system):
    fixed = {"c2": 0.0}
    native = continuation(ContinuationProblem.of(paper_system, "k", (0.0, 0.2), fixed))
    automatic = _auto(paper_system, "k", _starts_on(native), (0.0, 0.2), fixed=fixed)
    _compare_engines(native, automatic, paper_system.size)  # the folds of the isola
    _compare_ends(native, automatic)
    alpha = paper_system.parameters["alpha0"]
    ends = [
        p for p in automatic.special_points
        if p.end_reason is EndReason.ZERO_AMPLITUDE and abs(p.value - alpha) < 1e-3
    ]
    assert len(ends) == 1, [(p.kind, p.value) for p in automatic.special_points]
    (end,) = ends
    assert end.kind is PointKind.ENDPOINT and end.located
    assert end.value == pytest.approx(alpha, abs=1e-6)  # the pitchfork of the damped oscillator 0
    assert max(abs(end.state[0]), abs(end.state[1])) < 1e-7
    assert EndReason.CLOSED in {e for b in automatic.branches for e in b.ends}  # the isola


def test_single_oscillator_branch_is_the_analytic_pitchfork(auto):
    alpha, beta = 0.1, 2.0
    problem = single_oscillator(alpha=alpha, beta=beta)
    system = average(problem, law(problem, "-k*xdot0", k=0.0))
    result = _auto(system, "k", [(0.0, [2 / math.sqrt(beta)])], (0.0, 0.2))
    (branch,) = result.branches
    analytic = 2 * np.sqrt(np.clip(alpha - branch.values, 0.0, None) / (alpha * beta))  # R² = 4(α − k)/(αβ)
    np.testing.assert_allclose(branch.states[:, 0], analytic, atol=1e-7)
    assert branch.ends == (EndReason.PARAMETER_BOUND, EndReason.ZERO_AMPLITUDE)
    end = branch.special_points[-1]
    assert end.value == pytest.approx(alpha, abs=1e-9) and end.located
    # The eigenvalue −(α − k) is negative before the end, where it reaches 0.
    assert np.all(branch.stable[:-1]) and np.all(branch.unstable_count[:-1] == 0)


def _driver(problem) -> str:
    return f"""PROGRAM driver
  IMPLICIT NONE
  INTEGER, PARAMETER :: NDIM = {problem.dimension}, NPAR = {problem.npar}
  DOUBLE PRECISION :: U(NDIM), PAR(NPAR), F(NDIM), DFDU(NDIM, NDIM), DFDP(NDIM, NPAR)
  INTEGER :: ICP(1), i, j, ios
  ICP(1) = 1
  PAR = 0.0d0
  CALL STPNT(NDIM, U, PAR, 0.0d0)
  DO
    READ (*, *, IOSTAT=ios) PAR(1), U
    IF (ios /= 0) EXIT
    CALL FUNC(NDIM, U, ICP, PAR, 2, F, DFDU, DFDP)
    WRITE (*, '(*(ES26.17E3))') F, ((DFDU(i, j), j = 1, NDIM), i = 1, NDIM), DFDP(:, 1)
  END DO
END PROGRAM driver
"""


def _run_func(problem, points, directory) -> np.ndarray:
    compiler = shutil.which("gfortran")
    if compiler is None:
        pytest.skip("auto-07p not installed: gfortran missing (apt-get install gfortran)")
    (directory / "eq.f90").write_text(problem.source)
    (directory / "driver.f90").write_text(_driver(problem))
    subprocess.run(
        [compiler, "-ffree-line-length-none", "eq.f90", "driver.f90", "-o", "driver"],
        cwd=directory, check=True, capture_output=True, timeout=60,
    )
    text = "\n".join(" ".join(repr(float(v)) for v in (value, *state)) for value, state in points) + "\n"
    done = subprocess.run(["./driver"], cwd=directory, input=text, capture_output=True, text=True, check=True,
                          timeout=60)
    return np.array([[fortran_float(t) for t in line.split()] for line in done.stdout.splitlines()])


@pytest.mark.parametrize(
    ("formula", "parameter"),
    [("-k*xdot0", "k"), ("-k*sin(xdot0)", "k"), ("-k*xdot0 + 0.3*xdot1*xdot1*xdot1", "delta_omega")],
    ids=["polynomial", "trigonometric", "affine-detuning"],
)
def test_generated_func_is_the_vector_field(desync_problem, formula, parameter, rng, tmp_path):
    control = law(desync_problem, formula, k=0.03)
    system, continued = continuation_parameter(desync_problem, control, parameter)
    problem = equation_file(system, continued)
    n = system.dimension
    points = [
        (continued.value + rng.uniform(-0.01, 0.01),
         np.concatenate((rng.uniform(0.3, 2.2, system.size), rng.uniform(-3.0, 3.0, n - system.size))))
        for _ in range(5)
    ]
    out = _run_func(problem, points, tmp_path)
    assert out.shape == (len(points), n + n * n + n)
    for (value, state), row in zip(points, out):
        at = continued.overrides(value)
        np.testing.assert_allclose(row[:n], system.vector_field(state, at), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(row[n:n + n * n], system.jacobian(state, at).ravel(), rtol=1e-12, atol=1e-14)
        h = 1e-6
        difference = (system.vector_field(state, continued.overrides(value + h))
                      - system.vector_field(state, continued.overrides(value - h))) / (2 * h)
        np.testing.assert_allclose(row[n + n * n:], difference, rtol=1e-6, atol=1e-9)


def test_fortran_numbers_are_read_as_written():
    assert fortran_float("1.9400358444E+000") == 1.9400358444
    assert fortran_float("-9.1710171652E-013") == -9.1710171652e-13
    assert fortran_float("1.5D-03") == 1.5e-3
    assert fortran_float("-1.7976+308") == -1.7976e308  # three-digit exponent without the letter
    assert math.isnan(fortran_float("NaN"))


# Rows as AUTO-07p 0.9.2 wrote them for the paper's case (ICP = [1, 12, 13, 14]).
_FORT7 = """\
   0    PT  TY  LAB    PAR(1)             L2-NORM              U(1)               U(2)               U(3)               PAR(12)            PAR(13)            PAR(14)
   1    -1   9    1  0.0000000000E+000  2.8443533679E+000  1.9400358444E+000  1.9400358444E+000  7.5024524399E-001  1.9400358444E+000  1.9400358444E+000  7.5024524399E-001
   1  -119   2    2  1.6321585677E-002  2.8836412345E+000  1.5295102756E+000  1.7592839647E+000  1.6973290396E+000  1.5295102756E+000  1.7592839647E+000  1.6973290396E+000
   1   120   0    0  1.6320000000E-002  2.8840000000E+000  1.5280000000E+000  1.7590000000E+000  1.7000000000E+000  1.5280000000E+000  1.7590000000E+000  1.7000000000E+000
"""
_FORT9 = """\
   1   119         Fold Function:   1.84359E-11
 ==> Location of special point :  Convergence.   Step size =   5.20540E-10
   1   119         Eigenvalues  :   Stable:   3
   1   119         Eigenvalue  1:  -6.75427E-12   0.00000E+00
   1   119         Eigenvalue  2:  -5.46682E-02   1.00000E-03

  BR    PT  TY  LAB    PAR(1)        L2-NORM         U(1)          U(2)          U(3)
   1  -119  LP    2   1.63216E-02   2.88364E+00   1.52951E+00   1.75928E+00   1.69733E+00
"""


def test_parsers_read_auto_output():
    rows = parse_diagram(_FORT7)
    assert [r.kind for r in rows] == ["EP", "LP", ""]
    assert [r.stable for r in rows] == [True, True, False]
    assert rows[1].columns["PAR(1)"] == 1.6321585677e-2 and rows[1].columns["PAR(14)"] == 1.6973290396
    (step,) = parse_diagnostics(_FORT9)
    assert step.point == -119 and step.located
    assert step.eigenvalues == (complex(-6.75427e-12, 0.0), complex(-5.46682e-2, 1e-3))
    with pytest.raises(Auto07pError, match="header"):
        parse_diagram(_FORT7.split("\n", 1)[1])


def test_missing_auto_is_reported(monkeypatch, tmp_path):
    monkeypatch.setenv("AUTO_DIR", str(tmp_path))
    ok, reason = auto07p_available()
    assert not ok and "apt-get install auto-07p" in reason and str(tmp_path) in reason


def test_compile_failure_is_an_error_with_the_compiler_output(auto, paper_system, monkeypatch, tmp_path):
    monkeypatch.setenv("FC", "false")  # a "compiler" that always fails
    start = (0.0, [1.940035844405264, 1.940035844405264, 0.7502452439865159])
    with pytest.raises(Auto07pError, match="compiling the AUTO equation file failed"):
        _auto(paper_system, "k", [start], (0.0, 0.2), settings=AutoSettings(workdir=tmp_path))


def test_bad_starts_are_rejected_before_running(paper_system):
    with pytest.raises(ValueError, match="outside the bounds"):
        _auto(paper_system, "k", [(0.5, [1.9, 1.9, 0.75])], (0.0, 0.2))
    with pytest.raises(ValueError, match="amplitudes must be positive"):
        _auto(paper_system, "k", [(0.1, [0.0, 1.9, 0.75])], (0.0, 0.2))
    with pytest.raises(ValueError, match="does not depend on"):
        _auto(paper_system, "nope", [(0.1, [1.9, 1.9, 0.75])], (0.0, 0.2))


@pytest.mark.parametrize(
    ("formula", "parameter", "bounds"),
    [("-k*sin(xdot0)", "k", (0.0, 0.2)), ("-k*xdot0", "c", (0.0, 0.1))],
    ids=["trigonometric-k", "coupling-c"],
)
def test_law_entry_point_matches_the_native_engine(auto, desync_problem, formula, parameter, bounds):
    """Both engines from their own starts (the native multi-start Newton), on the law level."""
    control = law(desync_problem, formula, k=0.01)
    native = continue_law(desync_problem, control, parameter, bounds)  # engine=CRYSTALBOX, the default
    automatic = continue_law(desync_problem, control, parameter, bounds, engine=AutoEngine())
    assert type(native) is type(automatic) and native.engine == "crystalbox"
    system, continued = continuation_parameter(desync_problem, control, parameter)
    pairs = _compare_engines(native, automatic, system.size)
    _compare_ends(native, automatic)
    assert pairs, "the case has no fold or Hopf point to compare"
    # Independent of both engines: at a fold the Jacobian is singular, at a Hopf point a
    # complex pair sits on the imaginary axis (numpy's eigenvalues of the analytic
    # Jacobian at AUTO's point).
    for p in automatic.special_points:
        if p.kind not in (PointKind.FOLD, PointKind.HOPF):
            continue
        eigenvalues = np.linalg.eigvals(system.jacobian(np.array(p.state), continued.overrides(p.value)))
        if p.kind is PointKind.FOLD:
            assert np.min(np.abs(eigenvalues)) < 1e-7
        else:
            pair = eigenvalues[np.abs(eigenvalues.imag) > 1e-6]
            assert pair.size == 2 and np.max(np.abs(pair.real)) < 1e-7
    payload = automatic.to_json()
    assert payload["engine"] == "auto07p" and payload["parameter"] == parameter
    assert {"param", "states", "stable"} <= set(payload["branches"][0])
    assert all(p["kind"] in {"fold", "hopf", "branch", "endpoint"} for p in payload["special_points"])


def test_both_engines_implement_the_one_contract():
    for engine in (CRYSTALBOX, AutoEngine()):
        assert isinstance(engine, Engine)
    assert (CRYSTALBOX.name, AutoEngine.name) == ("crystalbox", "auto07p")


def test_missing_auto_is_the_engines_error_naming_what_is_missing(desync_problem, monkeypatch, tmp_path):
    """Through the same call as the native engine: a clear error, before any start search or build."""
    monkeypatch.setenv("AUTO_DIR", str(tmp_path))
    control = law(desync_problem, "-k*xdot0", k=0.03)
    with pytest.raises(Auto07pError, match=r"AUTO-07p engine cannot run: AUTO-07p library objects not found in .*"
                                           r"apt-get install auto-07p gfortran"):
        continue_law(desync_problem, control, "k", (0.0, 0.2), engine=AutoEngine())
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "main.o").write_bytes(b"")  # AUTO's objects "found": now the compiler is missing
    monkeypatch.setenv("FC", "no-such-fortran-compiler")
    with pytest.raises(Auto07pError, match="no Fortran compiler .no-such-fortran-compiler."):
        continue_law(desync_problem, control, "k", (0.0, 0.2), engine=AutoEngine())
