"""The layers of docs/architecture.md, enforced: who may import whom.

Every import statement of the tree is read with ``ast`` (the ones inside functions too:
a lazy import is still a dependency) and resolved to an absolute module name; then each
layer's rule is checked. A second test imports the core in a fresh interpreter and looks
at ``sys.modules``, which also catches a heavy library pulled in indirectly.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("coordinator", "workers", "analysis")
#: Never needed by the science: the bus, the compiled kernel, the log format, the figures.
HEAVY = ("zenoh", "numba", "mcap", "zstandard", "matplotlib", "rich")


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, root: Path = ROOT) -> set[str]:
    """Absolute names of every module ``path`` imports, relative imports resolved."""
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # `from crystalbox import io` imports the module crystalbox.io
            found.update(f"{target}.{alias.name}" for alias in node.names)
    return found


def _sources(*packages: str, root: Path = ROOT) -> list[Path]:
    return sorted(p for package in packages for p in (root / package).rglob("*.py"))


def _layer(module: str) -> str:
    top = module.split(".")[0]
    if top in SERVICES:
        return top
    if module.startswith("crystalbox.cli"):
        return "cli"
    if module.startswith("crystalbox.io"):
        return "io"
    if top == "crystalbox":
        return "core"
    return "external"


def _is(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


#: What each layer may import from the project (besides itself and the standard library).
ALLOWED = {
    "core": {"core"},
    "io": {"core", "io"},
    "coordinator": {"core", "io"},
    "workers": {"core", "io"},
    "analysis": {"core", "io"},
    "cli": {"core", "io", "cli", *SERVICES},
}


def _violations(root: Path = ROOT) -> list[str]:
    found = []
    for path in _sources("crystalbox", *SERVICES, root=root):
        module = _module_name(path, root)
        layer = _layer(module)
        for imported in sorted(_imports(path, root)):
            target = _layer(imported)
            if target == "external":
                if layer == "core" and any(_is(imported, heavy) for heavy in HEAVY):
                    found.append(f"{module} ({layer}) imports {imported}: the core must not need it")
                continue
            if imported in ("crystalbox", "crystalbox.__init__"):
                target = "core"
            if target != layer and target not in ALLOWED[layer]:
                found.append(f"{module} ({layer}) imports {imported} ({target})")
    return found


def test_the_tree_has_the_layers_the_rules_speak_of():
    layers = {_layer(_module_name(p)) for p in _sources("crystalbox", *SERVICES)}
    assert layers == {"core", "io", "cli", *SERVICES}


def test_each_layer_imports_only_what_it_may():
    assert _violations() == []


def test_the_rules_catch_a_forbidden_import(tmp_path):
    # The checker itself must be able to fail, on a tree built here with one import of each forbidden kind.
    files = {
        "crystalbox/__init__.py": "",
        "crystalbox/model.py": "from .io import bus\nimport numba\n",
        "crystalbox/io/__init__.py": "",
        "crystalbox/io/bus.py": "def f():\n    from coordinator import run\n",
        "crystalbox/cli/__init__.py": "import analysis\n",
        "coordinator/__init__.py": "from workers.fast import FastEvaluator\n",
        "workers/__init__.py": "from crystalbox.cli import main\n",
        "analysis/__init__.py": "from crystalbox.io import runlog\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text, encoding="utf-8")
    assert _violations(tmp_path) == [
        "coordinator (coordinator) imports workers.fast (workers)",
        "coordinator (coordinator) imports workers.fast.FastEvaluator (workers)",
        "crystalbox.io.bus (io) imports coordinator (coordinator)",
        "crystalbox.io.bus (io) imports coordinator.run (coordinator)",
        "crystalbox.model (core) imports crystalbox.io (io)",
        "crystalbox.model (core) imports crystalbox.io.bus (io)",
        "crystalbox.model (core) imports numba: the core must not need it",
        "workers (workers) imports crystalbox.cli (cli)",
        "workers (workers) imports crystalbox.cli.main (cli)",
    ]


def test_nothing_but_the_tests_imports_the_command_line():
    for path in _sources("crystalbox", *SERVICES):
        module = _module_name(path)
        if _layer(module) != "cli":
            assert not any(_is(i, "crystalbox.cli") for i in _imports(path)), module


@pytest.mark.slow
def test_the_science_core_loads_none_of_the_heavy_libraries():
    core = [_module_name(p) for p in _sources("crystalbox") if _layer(_module_name(p)) == "core"]
    probe = (
        "import importlib, json, sys\n"
        f"for name in {core!r}: importlib.import_module(name)\n"
        "import crystalbox\n"
        "crystalbox.Problem, crystalbox.simulate, crystalbox.load_config\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    loaded = json.loads(subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True,
                                       text=True, cwd=ROOT).stdout)
    heavy = sorted(m for m in loaded if any(_is(m, h) for h in HEAVY))
    assert heavy == []
    assert "crystalbox.io" not in loaded and "crystalbox.cli" not in loaded


def test_the_command_line_starts_without_the_services():
    probe = (
        "import json, sys\n"
        "from crystalbox.cli import build_parser\n"
        "build_parser()\n"
        "print(json.dumps(sorted(sys.modules)))\n"
    )
    loaded = json.loads(subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True,
                                       text=True, cwd=ROOT).stdout)
    assert [m for m in loaded if m.split(".")[0] in (*SERVICES, *HEAVY, "numpy", "scipy", "sympy", "deap")] == []
