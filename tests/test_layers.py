"""The package's layers (crop_marl.env < rl < experiments < cli): what importing them loads, and
the public names they keep. The import contracts themselves are checked by ``lint-imports``."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "stable_baselines3", "supersuit", "matplotlib")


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


def test_crop_marl_env_is_the_aec_factory_and_the_env_layer_imports_by_full_name():
    """``crop_marl.env`` the attribute is PettingZoo's ``env()`` (the public API); the layer's
    modules are reached with ``from crop_marl.env.<module> import ...``."""
    import crop_marl
    from crop_marl.env import grid
    from crop_marl.env.parallel_env import env, parallel_env

    assert crop_marl.env is env
    assert crop_marl.parallel_env is parallel_env
    assert grid.__name__ == "crop_marl.env.grid"
    aec = crop_marl.env("HoleyGrid_2a", observation="radius")
    aec.reset(seed=0)
    assert aec.agents == ["agent_0", "agent_1"]


def test_every_public_name_of_the_package_resolves():
    import crop_marl

    missing = [name for name in crop_marl.__all__ if not hasattr(crop_marl, name)]
    assert missing == []
