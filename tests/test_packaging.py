"""The wheel carries the environment suite's data: a non-editable install finds every layout."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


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
