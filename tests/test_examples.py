"""The worked examples with other libraries: their env adapters, and training that learns.

Each is skipped where its library is absent; CI installs them (``crop-marl[examples]``, in
``make setup``). The training tests run the examples as scripts in a fresh interpreter, as a user
runs them, on a shorter budget than their default, for a seed whose curve the report measured
(examples/reports/marl_libraries/; seeded runs repeat their curve), and assert that the last
line's return rose above 0: random play gives about -60, and a run in the report's "-100 trap"
(agents that walk into walls until the step limit) about -100.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

import crop_marl

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NUMBER = r"(-?\d+\.\d+)"
FINAL = re.compile(rf"final return: {NUMBER}\s*$")
RIGHT, DOWN = 1, 2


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


def run_example(name: str, *args: str, timeout: int = 1200) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def final_return(out: str) -> float:
    """The ``final return: X`` that every training example prints last."""
    match = FINAL.search(out)
    assert match, out[-2000:]
    return float(match.group(1))


def example_module(name: str):
    """An example script imported as a module (its folder on the path, as when it runs)."""
    sys.path.insert(0, str(EXAMPLES))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(EXAMPLES))


def test_env_quickstart_needs_only_the_environment_suite():
    out = run_example("env_quickstart.py")
    assert "the critic's state() is (3, 7, 9)" in out
    assert "seed 1 again gives the same one: True" in out


@needs("torchrl")
def test_torchrl_wrapper_keeps_the_episode_until_every_agent_has_ended():
    """agent_0 steps into the hole beside it on the second step; TorchRL's default would end the
    episode there. The example's wrapper plays on: agent_0 masked, with reward 0 and done."""
    import torch

    wrapper = example_module("torchrl_ppo").GridPettingZooWrapper
    env = wrapper(crop_marl.parallel_env("HoleyGrid_2a", observation="radius"))
    td = env.reset(seed=0)
    assert td["agent", "observation"].shape == (2, 5, 5) and td["state"].shape == (3, 7, 9)
    rewards, root_done = [], []
    for step in range(4):
        td["agent", "action"] = torch.tensor([RIGHT, RIGHT] if step < 2 else [DOWN, RIGHT])
        td = env.step(td)["next"]
        rewards.append(td["agent", "reward"].squeeze(-1).tolist())
        root_done.append(bool(td["done"]))
    assert rewards[1][0] == -51 and [r[0] for r in rewards[2:]] == [0, 0]
    assert [r[1] for r in rewards] == [-1, -1, -1, -1]  # agent_1 plays on
    assert root_done == [False, False, False, False]
    assert td["agent", "mask"].tolist() == [False, True]
    assert td["agent", "done"].squeeze(-1).tolist() == [True, False]
    assert not td["agent", "observation"][0].any()


@needs("ray.rllib", "tree", "lz4")  # ray alone lacks RLlib's own dependencies
def test_rllib_wrapper_ends_an_episode_that_ends_in_a_hole_and_the_step_limit_at_once():
    """With a step limit of 2, agent_0 falls into the hole on the step that truncates agent_1:
    RLlib's own wrapper ends the episode neither as terminated nor as truncated."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    ours = example_module("rllib_ppo").GridParallelPettingZooEnv
    for wrapper, ended in ((ParallelPettingZooEnv, False), (ours, True)):
        env = wrapper(crop_marl.parallel_env("HoleyGrid_2a", max_steps=2))
        env.reset(seed=0)
        env.step({"agent_0": RIGHT, "agent_1": RIGHT})
        _, _, terminated, truncated, _ = env.step({"agent_0": RIGHT, "agent_1": RIGHT})
        assert terminated == {"agent_0": True, "agent_1": False, "__all__": False}
        assert truncated["agent_1"] and truncated["__all__"] is ended


@pytest.mark.slow
@needs("torchrl")
def test_torchrl_ppo_learns():
    # seed 0 measured: 21.8 at 35,000 frames (33.6 at the example's 50,000)
    out = run_example("torchrl_ppo.py", "--frames", "35000", "--seed", "0")
    assert final_return(out) > 0


@pytest.mark.slow
@needs("benchmarl")
@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_benchmarl_learns_on_holeygrid_2a(algorithm: str):
    # seed 0 measured at 40,000 frames: MAPPO 21.7, IPPO 18.2 (34.6, 35.2 at the default 50,000)
    out = run_example("benchmarl_mappo.py", "--algorithm", algorithm, "--frames", "40000")
    # MAPPO's critic reads the flattened state(): 3 planes of 7x9; IPPO's the agent's observation
    assert ("critic reads the global state: (189,) torch.float32" in out) == (algorithm == "mappo")
    assert final_return(out) > 0


@pytest.mark.slow
@needs("ray.rllib", "tree", "lz4")
def test_rllib_ppo_with_one_policy_per_agent_learns():
    # seed 2 measured: 21.4 at 40,000 frames (32.1 at the example's 50,000)
    out = run_example("rllib_ppo.py", "--frames", "40000", "--seed", "2")
    assert final_return(out) > 0


@pytest.mark.slow
@needs("tianshou")
def test_tianshou_ppo_learns_the_one_agent_grid():
    # seed 0 measured: 29.5 at 49,152 env steps (six rollouts of 4 x 2,048), 39.3 at 81,920
    out = run_example("tianshou_ppo.py", "--steps", "49152", "--seed", "0")
    assert re.search(rf"crop_marl/HoleyGridShift-v0: greedy return {NUMBER}", out)
    assert final_return(out) > 0


@pytest.mark.slow
@needs("stable_baselines3")
def test_gymnasium_sb3_tutorial_script():
    out = run_example("gymnasium_sb3.py", "--steps", "512", "--n-steps", "128")
    for env_id in ("crop_marl/HoleyGrid-v0", "crop_marl/HoleyGridShift-v0"):
        match = re.search(rf"{env_id}: greedy return {NUMBER}", out)
        assert match and -150 <= float(match.group(1)) <= 49  # one episode of at most 100 steps


@pytest.mark.slow
@needs("stable_baselines3", "supersuit")
def test_pettingzoo_supersuit_tutorial_script():
    out = run_example("pettingzoo_supersuit.py", "--steps", "512", "--n-steps", "64")
    assert "supersuit + Radius: agent_0 observes (5, 5) int8" in out
    match = re.search(rf"HoleyGrid_2a, shared PPO policy: returns .*, mean {NUMBER}", out)
    assert match and -150 <= float(match.group(1)) <= 49
