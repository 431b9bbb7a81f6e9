"""The package's structure: imports run one way through the layers, and only under `formation`."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("protocol", "agents", "world", "analysis", "deploy")
SCENARIO_MODEL = {"formation.deploy.scenario", "formation.deploy.generate"}
"""deploy/ holds the scenario model (below analysis) and the commands and processes (the top)."""
LAYERS = {"protocol": 0, "agents": 1, "world": 1, "scenario": 2, "analysis": 3, "top": 4}
INDEPENDENT = {frozenset(("agents", "world"))}
"""Layers on the same level that must not import each other: the robot never needs the world's code."""


def layer(module: str) -> str:
    if module in SCENARIO_MODEL:
        return "scenario"
    package = module.split(".")[1]
    return "top" if package == "deploy" else package


def modules() -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(("formation", *parts)).removesuffix(".__init__")
            found[name] = path
    return found


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth (function-level imports count too), and of
    every importlib.import_module("...") call; a relative import is reported as "<relative>"."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, (node.module or "") if node.level == 0 else "<relative>"))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            found.append((node.lineno, str(node.args[0].value)))
    return found


def test_no_module_imports_relatively() -> None:
    """Every import names its layer in full, so that the layer test below sees it."""
    relative = [f"{path}:{line}" for path in modules().values() for line, name in imports(path) if name == "<relative>"]
    assert relative == []


def test_every_module_imports_the_project_only_as_formation() -> None:
    bare = [
        f"{path.relative_to(ROOT)}:{line} imports {name}"
        for path in [*modules().values(), *ROOT.joinpath("tests").rglob("*.py"), *ROOT.joinpath("bench").rglob("*.py")]
        for line, name in imports(path)
        if name.split(".")[0] in PACKAGES
    ]
    assert bare == []


@pytest.mark.parametrize("module", sorted(modules()))
def test_no_import_runs_back_up_the_layers(module: str) -> None:
    own = layer(module)
    wrong = []
    for line, name in imports(modules()[module]):
        if not name.startswith("formation."):
            continue
        target = layer(name)
        if LAYERS[target] > LAYERS[own] or frozenset((own, target)) in INDEPENDENT:
            wrong.append(f"line {line}: {module} ({own}) imports {name} ({target})")
    assert wrong == []


def test_the_layers_cover_every_module() -> None:
    assert {layer(m) for m in modules()} == set(LAYERS)
