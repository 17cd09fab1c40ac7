"""The native vector env (crop_marl.rl.fastvec) gives what the supersuit stack gives, step for
step."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from crop_marl.rl.config import RunConfig
from crop_marl.rl.fastvec import NativeVecEnv
from crop_marl.rl.train import train
from crop_marl.rl.vec import BACKENDS, TeamMonitor, make_vec_env


def assert_same_info(a: dict[str, Any], b: dict[str, Any], where: str) -> None:
    assert a.keys() == b.keys(), where
    for key, value in a.items():
        other = b[key]
        if isinstance(value, np.ndarray):
            assert isinstance(other, np.ndarray), where
            assert value.dtype == other.dtype and np.array_equal(value, other), (where, key)
        elif key == "episode":  # "t" is a wall-clock time
            assert (value["r"], value["l"]) == (other["r"], other["l"]), where
        else:
            assert type(value) is type(other) and value == other, (where, key, value, other)


def assert_same_step(a: tuple, b: tuple, where: str) -> None:
    for name, x, y in zip(("obs", "rewards", "dones"), a[:3], b[:3], strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape, (where, name, x.dtype, y.dtype)
        assert np.array_equal(x, y), (where, name)
    assert len(a[3]) == len(b[3]), where
    for slot, (ia, ib) in enumerate(zip(a[3], b[3], strict=True)):
        assert_same_info(ia, ib, f"{where} slot {slot}")


def run_both(
    env_options: dict[str, Any], steps: int, seed: int = 7, n_envs: int = 3
) -> dict[str, int]:
    """Step both backends with the same random actions; returns what was seen, for coverage."""
    ref = make_vec_env(env_options, n_envs, seed)
    fast = make_vec_env(env_options, n_envs, seed, backend="native")
    assert isinstance(fast, TeamMonitor) and isinstance(fast.venv, NativeVecEnv)
    assert fast.num_envs == ref.num_envs
    assert fast.observation_space == ref.observation_space
    assert fast.action_space == ref.action_space
    obs_ref, obs_fast = ref.reset(), fast.reset()
    assert obs_ref.dtype == obs_fast.dtype and np.array_equal(obs_ref, obs_fast)
    assert ref.reset_infos == fast.reset_infos
    rng = np.random.default_rng(seed)
    seen = {"dones": 0, "truncated": 0, "episodes": 0, "ended_early": 0}
    for t in range(steps):
        actions = rng.integers(0, 4, size=ref.num_envs)
        a, b = ref.step(actions), fast.step(actions)
        assert_same_step(a, b, f"{env_options} step {t}")
        seen["dones"] += int(a[2].sum())
        seen["truncated"] += sum(i["TimeLimit.truncated"] for i in a[3])
        seen["episodes"] += sum("episode" in i for i in a[3])
        seen["ended_early"] += sum(i.keys() == {"TimeLimit.truncated"} for i in a[3])
    ref.close()
    fast.close()
    return seen


@pytest.mark.parametrize(
    "env_options",
    [
        {"env": "HoleyGrid", "observation": "radius"},
        {"env": "HoleyGrid", "observation": "rad"},
        {"env": "HoleyGrid", "observation": "full", "max_steps": 9},
        {"env": "Mazes7", "observation": "radius"},
        {"env": "Mazes7", "observation": "rad"},
        {"env": "HoleyGrid_4a", "observation": "radius"},
        {"env": "HoleyGrid_4a", "observation": "rad"},
        {"env": "HoleyGrid_2a", "observation": "object", "random_start": True, "max_steps": 15},
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()),
)
def test_native_matches_supersuit(env_options: dict[str, Any]) -> None:
    seen = run_both(env_options, steps=1500)
    assert seen["episodes"] > 10
    if "max_steps" in env_options or env_options["env"].startswith("Maze"):
        assert seen["truncated"] > 0  # the step limit was hit: TimeLimit.truncated compared
    if env_options["env"] != "HoleyGrid" and "_" in env_options["env"]:
        assert seen["ended_early"] > 0  # agents that ended before their episode did


def test_native_seeding_matches_supersuit_through_sb3_seed() -> None:
    options = {"env": "Mazes7", "observation": "radius"}
    ref, fast = make_vec_env(options, 4), make_vec_env(options, 4, backend="native")
    assert ref.seed(11) == fast.seed(11) == [11, 12, 13, 14]
    assert np.array_equal(ref.reset(), fast.reset())
    # later resets keep each copy's generator: the same again, step for step
    rng = np.random.default_rng(0)
    for _ in range(300):
        actions = rng.integers(0, 4, size=4)
        assert_same_step(ref.step(actions), fast.step(actions), "after seed()")
    ref.seed(3), fast.seed(3)
    assert np.array_equal(ref.reset(), fast.reset())


def test_native_copies_without_a_seed_differ() -> None:
    venv = NativeVecEnv({"env": "Mazes7", "observation": "full"}, 8)
    obs = venv.reset()
    assert len({o.tobytes() for o in obs}) > 1  # each copy drew its own maze


def test_native_vec_env_interface() -> None:
    venv = NativeVecEnv({"env": "HoleyGrid_2a", "observation": "radius"}, 3)
    assert venv.num_envs == 6 and venv.n_agents == 2
    assert venv.get_attr("render_mode") == [None] * 6
    assert venv.get_attr("possible_agents", [0, 3]) == [["agent_0", "agent_1"]] * 2
    assert venv.env_is_wrapped(object) == [False] * 6
    venv.set_attr("render_mode", "ansi", indices=[2])  # slot 2 is copy 1
    assert venv.get_attr("render_mode") == [None, None, "ansi", "ansi", None, None]
    venv.reset(seed=0)
    frames = venv.env_method("render", indices=[2, 3])
    assert len(frames) == 2 and isinstance(frames[0], str) and frames[0] is frames[1]
    venv.close()


def test_native_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="backend"):
        make_vec_env({"env": "HoleyGrid"}, 2, backend="fast")
    with pytest.raises(ValueError, match="n_envs"):
        NativeVecEnv({"env": "HoleyGrid"}, 0)
    venv = NativeVecEnv({"env": "HoleyGrid"}, 2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        venv.step(np.array([1, 4]))
    assert BACKENDS == ("supersuit", "native")
    with pytest.raises(ValueError, match="vec"):
        RunConfig(vec="fast").validate()


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    for row in rows:  # times differ; everything else must not
        row.pop("wall_time")
        row.pop("eval_seconds")
    return rows


@pytest.mark.parametrize("env, observation", [("HoleyGrid", "radius"), ("HoleyGrid_2a", "rad")])
def test_ppo_gives_identical_metrics_with_both_backends(
    tmp_path: Path, env: str, observation: str
) -> None:
    summaries, rows = {}, {}
    for backend in BACKENDS:
        config = RunConfig(
            env=env,
            observation=observation,
            seed=3,
            steps=1024,
            n_envs=2,
            eval_every=512,
            hyperparams={"n_steps": 128, "batch_size": 64, "n_epochs": 2},
            vec=backend,
        )
        summaries[backend] = train(config, tmp_path / backend)
        rows[backend] = _rows(tmp_path / backend)
    assert len(rows["native"]) >= 3
    assert rows["native"] == rows["supersuit"]
    a, b = summaries["supersuit"], summaries["native"]
    assert a["final"] == b["final"] and a["steps"] == b["steps"]
    first_a, first_b = a["steps_to_threshold"], b["steps_to_threshold"]
    assert first_a == first_b or (first_a != first_a and first_b != first_b)  # or both NaN
