"""The package's layers (crop_marl.gridworld < rl < experiments < cli): what importing them
loads, and the public names they keep. The import contracts themselves are checked by ``lint-
imports``."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "stable_baselines3", "supersuit", "matplotlib", "scipy")


def _heavy_modules_after(code: str) -> list[str]:
    """The top-level packages of HEAVY that a fresh interpreter has loaded after ``code``."""
    report = f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r}))"
    probe = f"{code}\nimport sys\n{report}"
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True
    )
    return ast.literal_eval(out.stdout.strip().splitlines()[-1])


def test_import_crop_marl_loads_no_training_or_plotting_package():
    assert _heavy_modules_after("import crop_marl") == []


@pytest.mark.parametrize("command", [["--help"], ["envs"]])
def test_the_cli_loads_torch_only_for_the_commands_that_train(command):
    code = (
        "import contextlib, io\nfrom crop_marl.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        f"    main({command!r})"
    )
    assert _heavy_modules_after(code) == []


def test_crop_marl_env_is_the_aec_factory_and_the_gridworld_layer_is_another_name():
    """``crop_marl.env`` is PettingZoo's ``env()`` factory (the public API); the env layer is the
    subpackage ``crop_marl.gridworld``, which nothing shadows."""
    import crop_marl
    from crop_marl.gridworld import grid
    from crop_marl.gridworld.parallel_env import env, parallel_env

    assert crop_marl.env is env
    assert crop_marl.parallel_env is parallel_env
    assert grid.__name__ == "crop_marl.gridworld.grid"
    assert importlib.import_module("crop_marl.gridworld.grid") is grid
    assert callable(crop_marl.env) and not hasattr(crop_marl.env, "__path__")
    aec = crop_marl.env("HoleyGrid_2a", observation="radius")
    aec.reset(seed=0)
    assert aec.agents == ["agent_0", "agent_1"]


def test_every_public_name_of_the_package_resolves():
    import crop_marl

    missing = [name for name in crop_marl.__all__ if not hasattr(crop_marl, name)]
    assert missing == []


def _import_cycles(package: str) -> list[list[str]]:
    """The package's import circles: strongly connected components of more than one module in
    grimp's import graph (function-level imports included, ``if TYPE_CHECKING`` ones not)."""
    grimp = pytest.importorskip("grimp")
    graph = grimp.build_graph(package, exclude_type_checking_imports=True)
    edges = {
        m: {d for d in graph.find_modules_directly_imported_by(m) if d.startswith(package)}
        for m in graph.modules
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(module: str) -> None:  # Tarjan's algorithm
        index[module] = low[module] = len(index)
        stack.append(module)
        for dep in edges[module]:
            if dep not in index:
                visit(dep)
                low[module] = min(low[module], low[dep])
            elif dep in stack:
                low[module] = min(low[module], index[dep])
        if low[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for module in sorted(edges):
        if module not in index:
            visit(module)
    return cycles


def test_the_package_has_no_import_circle():
    """Shared parts live below their users (the run's config in rl/config.py, the observation
    base in gridworld/observation_type.py), so no two modules import each other, even lazily."""
    assert _import_cycles("crop_marl") == []


RUN_FILES = ("config.json", "metrics.csv", "summary.json", "model.zip", "error.txt")


def test_only_the_run_directory_reader_spells_a_run_files_name():
    """Run files are named once, in ``RunDir`` (rl/rundir.py); ``results`` reads them through
    it. Any other module's string literal (docstrings aside) naming one is a second reader."""
    spelled = []
    for path in sorted((ROOT / "crop_marl").rglob("*.py")):
        if path.name in ("rundir.py", "results.py"):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docstrings = {
            id(node.body[0].value)
            for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and node.body
            and isinstance(node.body[0], ast.Expr)
            and isinstance(node.body[0].value, ast.Constant)
        }
        spelled += [
            f"{path.relative_to(ROOT)}:{node.lineno}: {name}"
            for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            if id(node) not in docstrings
            for name in RUN_FILES
            if name in node.value
        ]
    assert spelled == []
