"""The engine seam and the layout behind it: one continuation call whatever the engine, an
acyclic import graph inside ``analysis`` with no function-level imports, and the one
convention for non-finite numbers in every ``to_json`` of the analysis."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest

from analysis.arclength import ContinuationProblem
from analysis.branches import Branch, ContinuationResult, EndReason, PointKind, SpecialPoint
from analysis.arclength import ContinuationSettings
from analysis.continuation import CRYSTALBOX, Crystalbox, continuation
from analysis.engine import Engine, continue_law, with_criticality
from analysis.floquet import FloquetResult, FloquetStatus
from analysis.parameters import continuation_parameter
from crystalbox.records import number_from_json

from .conftest import law

ANALYSIS = Path(__file__).resolve().parents[2] / "analysis"


def _module_name(path: Path) -> str:
    parts = path.relative_to(ANALYSIS.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> list[str]:
    """The analysis modules a relative ``from ... import ...`` names (a module or a name in one)."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level > 1:
        base = base[: -(node.level - 1)]
    target = ".".join(base + ([node.module] if node.module else []))
    return [target] if node.module else [f"{target}.{alias.name}" for alias in node.names]


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    modules = {_module_name(p): p for p in ANALYSIS.rglob("*.py")}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    nested: list[str] = []
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                nested += [f"{module}.{node.name}" for inner in ast.walk(node)
                           if isinstance(inner, ast.ImportFrom) and (inner.level or "analysis" in (inner.module or ""))]
        for node in tree.body:  # module level, including `if TYPE_CHECKING:` blocks
            for inner in ast.walk(node):
                if isinstance(inner, ast.ImportFrom) and inner.level:
                    for target in _resolve(module, path.name == "__init__.py", inner):
                        while target and target not in modules:
                            target = target.rpartition(".")[0]
                        if target and target != module:
                            edges[module].add(target)
    return edges, nested


def test_the_analysis_import_graph_is_acyclic_without_function_level_imports():
    edges, nested = _graph()
    assert not nested, f"function-level imports of analysis modules: {nested}"
    # The seam as designed: the shared types below the engines, the facade above them.
    assert "analysis.continuation" not in edges["analysis.bifurcation"]
    assert "analysis.continuation" not in edges["analysis.arclength"]
    auto = {m for m in edges if m.startswith("analysis.auto07p")}
    assert not any(t in {"analysis.continuation", "analysis.engine", "analysis.bifurcation"}
                   for m in auto for t in edges[m])
    assert "analysis.continuation" in edges["analysis.engine"]
    state: dict[str, int] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(edges[module]):
            if target == "analysis" or target.startswith("analysis.") and target not in edges:
                continue
            if state.get(target) == 1:
                pytest.fail(f"import cycle: {' -> '.join(path + [module, target])}")
            if target not in state:
                visit(target, path + [module])
        state[module] = 2

    for module in sorted(edges):
        if module != "analysis" and module not in state:
            visit(module, [])


def test_the_native_engine_is_the_function_behind_it(desync_problem):
    """continue_law with an engine object gives the same branches as the engine's own function."""
    control = law(desync_problem, "-k*xdot0", k=0.03)
    settings = ContinuationSettings(start_values=3)
    engine = Crystalbox(settings)
    assert isinstance(engine, Engine) and isinstance(CRYSTALBOX, Engine)
    seam = continue_law(desync_problem, control, "k", (0.0, 0.2), engine=engine)
    system, continued = continuation_parameter(desync_problem, control, "k")
    continued_problem = ContinuationProblem(system=system, parameter=continued, bounds=(0.0, 0.2))
    direct = continuation(continued_problem, settings)
    assert seam.engine == direct.engine == "crystalbox"
    # The seam adds what every engine's Hopf points get: l1 and the criticality.
    assert json.dumps(seam.to_json()) == json.dumps(with_criticality(continued_problem, direct).to_json())
    (hopf,) = [p for p in seam.special_points if p.kind is PointKind.HOPF]
    assert hopf.criticality == "super" and hopf.lyapunov < 0 and "supercritical" in hopf.meaning
    folds = [p.value for p in seam.special_points if p.kind is PointKind.FOLD]
    assert folds and folds[0] == pytest.approx(0.0163216, abs=1e-6)  # the paper case's fold (docs/continuation.md)


def test_non_finite_numbers_are_lossless_strings_in_every_to_json():
    point = SpecialPoint(kind=PointKind.ENDPOINT, parameter="k", value=0.1, state=(0.0, math.nan),
                         located=False, bracket=(0.09, 0.1), residual=math.inf,
                         eigenvalues=(complex(-math.inf, 0.0),), branch=0, meaning="m",
                         end_reason=EndReason.ZERO_AMPLITUDE)
    branch = Branch(parameter="k", values=np.array([0.0, 0.1]), states=np.array([[1.0, math.nan], [0.0, 0.5]]),
                    eigenvalues=np.zeros((2, 2), dtype=complex), stable=np.array([True, False]),
                    unstable_count=np.array([0, 1]), special_points=(point,),
                    ends=(EndReason.PARAMETER_BOUND, EndReason.ZERO_AMPLITUDE))
    result = ContinuationResult(parameter="k", bounds=(0.0, 0.1), state_names=("R0", "psi1"),
                                fixed={"c2": math.nan}, branches=(branch,))
    payload = json.loads(json.dumps(result.to_json(), allow_nan=False))
    (special,) = payload["special_points"]
    assert special["residual"] == "inf" and special["state"] == [0.0, "nan"]
    assert special["eigenvalues"] == [["-inf", 0.0]]
    assert payload["branches"][0]["states"][0] == [1.0, "nan"] and payload["fixed"] == {"c2": "nan"}
    assert math.isinf(number_from_json(special["residual"], "residual"))
    shooting = FloquetResult(status=FloquetStatus.NOT_PERIODIC, message="no return", period=math.nan,
                             frequency=math.nan, multipliers=(), trivial_index=0, trivial_error=math.inf,
                             stability=None, orbit_start=(math.nan,), orbit_amplitudes=(), monodromy=None, section=0,
                             closure=math.inf, residual=math.nan, newton_iterations=0)
    floquet = json.loads(json.dumps(shooting.to_json(), allow_nan=False))
    assert floquet["period"] == "nan" and floquet["trivial_error"] == "inf" and floquet["orbit_start"] == ["nan"]
