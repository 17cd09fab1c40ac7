"""All runs' env copies stepped as one batch (crop_marl.rl.multivec) give what each run's own
native vec env gives, step for step: observations, rewards, dones and infos."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_fastvec import assert_same_info

from crop_marl.rl.multivec import MultiRunVecEnv
from crop_marl.rl.vec import make_vec_env


def _venvs(
    options: list[dict[str, Any]], n_envs: int, seeds: list[int], critic: str = "observation"
) -> list[Any]:
    return [
        make_vec_env(o, n_envs, seed, backend="native", critic=critic)
        for o, seed in zip(options, seeds, strict=True)
    ]


def run_batch(
    options: list[dict[str, Any]],
    steps: int,
    n_envs: int = 3,
    arrays: bool | None = True,
    critic: str = "observation",
) -> dict[str, int]:
    """Step S runs' vec envs one by one and as one batch with the same random actions, checking
    every slot (and the critic inputs); returns counts of what was seen (so a test can tell it
    covered ends)."""
    seeds = [11 * i + 3 for i in range(len(options))]
    refs = _venvs(options, n_envs, seeds, critic)
    mine = _venvs(options, n_envs, seeds, critic)
    ref_obs = np.stack([v.reset() for v in refs])
    batch = MultiRunVecEnv(mine, np.stack([v.reset() for v in mine]))
    if arrays is not None:
        assert batch.arrays is arrays
    assert np.array_equal(batch.obs, ref_obs)
    assert np.array_equal(batch.critic_obs, np.stack([v.venv.critic_obs for v in refs]))
    rng = np.random.default_rng(0)
    seen = {"dones": 0, "truncated": 0, "success": 0}
    S, slots = batch.S, batch.slots
    for t in range(steps):
        actions = rng.integers(0, 4, size=(S, slots))
        full = t % 2 == 0  # both forms of the infos
        obs, rewards, dones, infos = batch.step(actions, full_infos=full)
        for s, ref in enumerate(refs):
            o, r, d, ref_infos = ref.step(actions[s])
            where = f"{options[s]} step {t} run {s}"
            assert obs.dtype == o.dtype and np.array_equal(obs[s], o), where
            assert rewards.dtype == np.float32 and np.array_equal(rewards[s], r), where
            assert np.array_equal(dones[s], d), where
            critic_obs = ref.venv.critic_obs
            assert batch.critic_obs.dtype == critic_obs.dtype, where
            assert np.array_equal(batch.critic_obs[s], critic_obs), where
            if full:
                assert len(infos[s]) == len(ref_infos), where
                for i, (a, b) in enumerate(zip(infos[s], ref_infos, strict=True)):
                    assert_same_info(a, b, f"{where} slot {i}")
            else:
                ended, ended_infos = infos[s]
                assert ended == np.flatnonzero(d).tolist(), where
                for i, info in zip(ended, ended_infos, strict=True):
                    assert_same_info(info, ref_infos[i], f"{where} slot {i}")
            seen["dones"] += int(d.sum())
            seen["truncated"] += sum(bool(i.get("TimeLimit.truncated")) for i in ref_infos)
            seen["success"] += sum(bool(i.get("is_success")) for i in ref_infos)
    return seen


@pytest.mark.parametrize("obs", ["full", "radius", "action", "object", "radius+action"])
@pytest.mark.parametrize("env", ["HoleyGrid", "Mazes7", "Maze11"])
def test_same_as_each_runs_vec_env(env: str, obs: str) -> None:
    seen = run_batch([{"env": env, "observation": obs}] * 3, steps=250)
    assert seen["dones"] > 10


@pytest.mark.parametrize("critic", ["state", "full"])
@pytest.mark.parametrize(
    "options",
    [
        {"env": "HoleyGrid", "observation": "radius"},
        {"env": "HoleyGrid", "observation": "object", "max_steps": 8},
        {"env": "Mazes7", "observation": "action", "random_start": True},
        {"env": "Maze9", "observation": "full", "max_steps": 6, "step_limit": "terminate"},
    ],
)
def test_critic_inputs_on_the_array_path(options: dict[str, Any], critic: str) -> None:
    """A critic input of its own (MAPPO's state, the asymmetric critic's Full) is stepped as
    arrays too, with the same inputs and terminal inputs as each run's vec env."""
    seen = run_batch([options] * 3, steps=250, critic=critic)
    assert seen["dones"] > 10


def test_runs_with_other_critic_inputs_do_not_share_a_batch() -> None:
    options = [
        {"env": "HoleyGrid", "observation": "radius"},
        {"env": "Maze11", "observation": "radius"},
    ]
    venvs = [make_vec_env(o, 2, 0, backend="native", critic="state") for o in options]
    obs = np.stack([v.reset() for v in venvs])
    with pytest.raises(ValueError, match="share their critic input"):
        MultiRunVecEnv(venvs, obs)


def test_step_limit_truncates_and_bootstraps() -> None:
    seen = run_batch([{"env": "HoleyGrid", "observation": "radius", "max_steps": 6}] * 2, 200)
    assert seen["truncated"] > 10


def test_step_limit_terminate() -> None:
    options = {
        "env": "HoleyGrid",
        "observation": "radius",
        "max_steps": 6,
        "step_limit": "terminate",
    }
    seen = run_batch([options] * 2, 200)
    assert seen["dones"] > 10 and seen["truncated"] == 0


def test_random_starts_fresh_mazes_and_rho() -> None:
    run_batch([{"env": "HoleyGrid", "observation": "radius", "random_start": True}] * 2, 200)
    fresh = {"env": "Mazes", "size": 7, "pool_size": 0, "observation": "object"}
    run_batch([fresh, {**fresh, "observation": "object"}], 200)
    run_batch([{"env": "Maze11", "observation": {"type": "radius", "rho": [3, 1]}}] * 2, 200)


def test_runs_of_different_envs_share_a_batch() -> None:
    """One batch may hold runs on grids of different sizes (same observation size)."""
    seen = run_batch(
        [
            {"env": "HoleyGrid", "observation": "radius"},
            {"env": "Mazes11", "observation": "radius"},
        ],
        steps=300,
    )
    assert seen["dones"] > 10


@pytest.mark.parametrize("critic", ["observation", "state"])
def test_per_copy_path(critic: str) -> None:
    """Several agents: each run's vec env, stepped as before."""
    options = {"env": "HoleyGrid_2a", "observation": "radius"}
    seen = run_batch([options] * 2, steps=200, arrays=False, critic=critic)
    assert seen["dones"] > 5


@pytest.mark.parametrize(
    "options",
    [
        {"env": "HoleyGrid", "observation": "rad"},
        {"env": "HoleyGrid", "observation": "rad", "random_start": True},
        {"env": "Mazes7", "observation": "rad"},
        {"env": "Maze11", "observation": {"type": "rad", "crop": 0.5, "cutout": [0.1, 0.5]}},
        {"env": "Mazes", "size": 7, "pool_size": 0, "observation": "rad"},
        {"env": "HoleyGrid", "observation": {"type": "rad", "augment": False}},
    ],
)
@pytest.mark.parametrize("critic", ["observation", "state"])
def test_rad_on_the_array_path(options: dict[str, Any], critic: str) -> None:
    """RAD steps as arrays: every copy's augmentations are drawn from its own generator in the
    order its env draws them (last observations and resets included), so the same bits."""
    seen = run_batch([options] * 2, steps=300, arrays=True, critic=critic)
    assert seen["dones"] > 5


def test_rad_and_other_types_are_not_one_canvas() -> None:
    """RAD's draws cannot share a batch's arrays with other observation types of its size (Full):
    such a batch steps each run's vec env."""
    options = [
        {"env": "HoleyGrid", "observation": "rad"},
        {"env": "HoleyGrid", "observation": "full"},
    ]
    run_batch(options, steps=100, arrays=False)


def test_keep_drops_runs() -> None:
    options = {"env": "Mazes7", "observation": "radius"}
    seeds = [1, 2, 3]
    refs, mine = _venvs([options] * 3, 2, seeds), _venvs([options] * 3, 2, seeds)
    for v in refs:
        v.reset()
    batch = MultiRunVecEnv(mine, np.stack([v.reset() for v in mine]))
    rng = np.random.default_rng(1)
    for t in range(120):
        if t == 40:
            batch.keep([0, 2])
            refs = [refs[0], refs[2]]
        actions = rng.integers(0, 4, size=(batch.S, batch.slots))
        obs, rewards, dones, _ = batch.step(actions)
        for s, ref in enumerate(refs):
            o, r, d, _ = ref.step(actions[s])
            assert np.array_equal(obs[s], o) and np.array_equal(rewards[s], r), t


def test_bad_arguments() -> None:
    venvs = _venvs([{"env": "HoleyGrid", "observation": "radius"}], 2, [0])
    obs = np.stack([v.reset() for v in venvs])
    with pytest.raises(ValueError, match="at least one"):
        MultiRunVecEnv([], obs)
    with pytest.raises(ValueError, match="obs must have shape"):
        MultiRunVecEnv(venvs, obs[0])
    batch = MultiRunVecEnv(venvs, obs)
    with pytest.raises(ValueError, match="actions must have shape"):
        batch.step(np.zeros(2, dtype=np.int64))
    other = _venvs([{"env": "HoleyGrid", "observation": "full"}], 2, [0])
    with pytest.raises(ValueError, match="share slots and observation shape"):
        MultiRunVecEnv([*venvs, *other], obs)
