"""The wheel carries the suite's data (layouts, registry, specs), and a plain ``pip install .`` is
the environment suite alone: no torch, SB3, supersuit or matplotlib."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# The third-party checkers a new user runs first, on the base install (no pygame): Gymnasium's
# check_env on every registered id (no skip flags, every advertised render mode), PettingZoo's
# render_test on the AEC env and on the Parallel env through PettingZoo's own conversion, and
# max_cycles_test on layouts where no agent can end within its 4 random steps.
BASE_CHECKS = """
import functools, types, warnings
import gymnasium
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import max_cycles_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec
import crop_marl

warnings.filterwarnings("ignore", "The observation contains negative numbers")
for env_id in crop_marl.GYM_IDS:
    for observation in ("full", "radius", "object"):
        check_env(gymnasium.make(env_id, observation=observation).unwrapped)
print("check_env", len(crop_marl.GYM_IDS), "ids")
for name in ("HoleyGrid", "HoleyGrid_2a", "HoleyGrid_4a", "Mazes7", "Maze15"):
    render_test(lambda render_mode=None: crop_marl.env(name, render_mode=render_mode))
    render_test(
        lambda render_mode=None: parallel_to_aec(
            crop_marl.parallel_env(name, render_mode=render_mode)
        )
    )
print("render_test", crop_marl.parallel_env("HoleyGrid").metadata["render_modes"])
for name, options in (("Maze11", {}), ("Maze15", {"n_agents": 3})):
    max_cycles_test(types.SimpleNamespace(
        parallel_env=functools.partial(crop_marl.parallel_env, name, **options),
        env=functools.partial(crop_marl.env, name, **options),
    ))
print("max_cycles_test passed")
"""


@pytest.mark.slow
def test_wheel_ships_every_layout_and_the_registry(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("crop_marl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    registry = tomllib.loads((ROOT / "envs" / "registry.toml").read_text())
    layouts = {e["layout"] for e in registry["env"].values() if "layout" in e}
    assert "crop_marl/envs/registry.toml" in names
    missing = {f for f in layouts if f"crop_marl/envs/{f}" not in names}
    assert not missing, f"layout files missing from the wheel: {sorted(missing)}"
    assert "crop_marl/py.typed" in names


@pytest.mark.slow
def test_wheel_ships_the_experiment_specs(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("crop_marl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    specs = {p.name for p in (ROOT / "examples" / "specs").glob("*.toml")}
    assert {"paper.toml", "tiny.toml"} <= specs
    missing = {f for f in specs if f"crop_marl/specs/{f}" not in names}
    assert not missing, f"specs missing from the wheel: {sorted(missing)}"


@pytest.mark.slow
def test_plain_install_is_the_environment_suite_without_torch(tmp_path):
    """A fresh venv, ``pip install .`` (not editable): no torch, SB3, supersuit or matplotlib; the
    env quickstart runs; ``crop-marl envs`` works; a training command names its extra; Gymnasium's
    and PettingZoo's checkers pass (:data:`BASE_CHECKS`)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", str(ROOT)],
        check=True,
        env=env,
        timeout=900,
    )

    def run(*argv: str) -> subprocess.CompletedProcess[str]:
        # from an empty folder, so nothing of the checkout is importable
        return subprocess.run(
            [*argv], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300
        )

    heavy = ("torch", "stable_baselines3", "supersuit", "matplotlib", "rich", "pygame")
    found = run(
        str(python),
        "-c",
        f"import importlib.util as u; print([m for m in {heavy!r} if u.find_spec(m)])",
    )
    assert found.stdout.strip() == "[]", found.stderr
    quickstart = run(str(python), str(ROOT / "examples" / "env_quickstart.py"))
    assert quickstart.returncode == 0, quickstart.stderr
    assert "seed 1 again gives the same one: True" in quickstart.stdout
    imported = run(str(python), "-c", "import crop_marl; print(crop_marl.__file__)")
    assert str(venv) in imported.stdout  # the installed copy, not the checkout
    script = venv / "bin" / "crop-marl"
    envs = run(str(script), "envs")
    assert envs.returncode == 0 and "HoleyGridShift2_4a" in envs.stdout
    train = run(str(script), "train", "--steps", "64")
    assert train.returncode == 1
    assert train.stderr.strip() == (
        "crop-marl train needs the training extra: pip install 'crop-marl[train]'"
    )
    assert run(str(script), "--version").stdout.startswith("crop-marl ")
    checks = run(str(python), "-c", BASE_CHECKS)
    assert checks.returncode == 0, checks.stderr
    assert "check_env 18 ids" in checks.stdout
    assert "render_test ['ansi', 'rgb_array']" in checks.stdout  # no pygame: no "human"
    assert "max_cycles_test passed" in checks.stdout
