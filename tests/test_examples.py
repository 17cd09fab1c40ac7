"""The worked examples with other libraries run for real, each a short budget, and print a return.

Each is skipped where its library is absent; CI installs them (``crop-marl[examples]``, in
``make setup``). They run as scripts in a fresh interpreter, as a user runs them.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBER = r"(-?\d+\.\d+)"


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # its parent package is missing
        return False


def needs(*modules: str) -> pytest.MarkDecorator:
    missing = [m for m in modules if not _installed(m)]
    return pytest.mark.skipif(
        bool(missing),
        reason=f"{', '.join(missing)} not installed (pip install 'crop-marl[examples]')",
    )


def run_example(name: str, *args: str, timeout: int = 600) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_env_quickstart_needs_only_the_environment_suite():
    out = run_example("env_quickstart.py")
    assert "the critic's state() is (3, 7, 9)" in out
    assert "seed 1 again gives the same one: True" in out


@needs("torchrl")
def test_torchrl_pettingzoo_wrapper_rollout():
    out = run_example("torchrl_rollout.py")
    assert "observation (2, 5, 5), state (3, 7, 9)" in out
    assert re.search(rf"mean return {NUMBER}", out)


@pytest.mark.slow
@needs("benchmarl")
@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_benchmarl_trains_on_holeygrid_2a(algorithm: str):
    out = run_example("benchmarl_mappo.py", "--algorithm", algorithm, "--frames", "2000")
    match = re.search(rf"BenchMARL {algorithm.upper()} on HoleyGrid_2a: mean return {NUMBER}", out)
    assert match and -200 <= float(match.group(1)) <= 49
    # MAPPO's critic reads the flattened state(): 3 planes of 7x9
    assert ("critic reads the global state: (189,) torch.float32" in out) == (algorithm == "mappo")


@pytest.mark.slow
@needs("ray.rllib", "tree", "lz4")  # ray alone lacks RLlib's own dependencies
def test_rllib_multi_agent_ppo_with_one_policy_per_agent():
    out = run_example("rllib_ppo.py", "--iterations", "2")
    match = re.search(rf"one policy per agent\) on HoleyGrid_2a: episode return {NUMBER}", out)
    assert match and -400 <= float(match.group(1)) <= 98  # the sum over the two agents
