"""PettingZoo's and Gymnasium's conventions: ``max_cycles``, the advertised render modes, a pool's
``layout_index`` in the reset infos, ``action_meanings``, read-only access to the layout and the
agents' cells, and observations inside their declared spaces on every registered env."""

from __future__ import annotations

import functools
import types

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import max_cycles_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

import crop_marl
from crop_marl.gridworld import parallel_env as parallel_module
from crop_marl.gridworld.registry import names

pytestmark = pytest.mark.filterwarnings(
    "ignore:The observation contains negative numbers:UserWarning",
)
MEANINGS = ("up", "right", "down", "left")


def _module(name: str, **options) -> types.SimpleNamespace:
    """What ``max_cycles_test`` takes: a module-like object with ``parallel_env`` and ``env``."""
    return types.SimpleNamespace(
        parallel_env=functools.partial(crop_marl.parallel_env, name, **options),
        env=functools.partial(crop_marl.env, name, **options),
    )


# ---------------------------------------------------------------- max_cycles


@pytest.mark.parametrize(
    ("name", "options"),
    # layouts where no agent can reach a goal or a hole in 4 random steps (the test needs every
    # agent to act max_cycles times)
    [("Maze11", {}), ("Maze15", {}), ("Maze15", {"n_agents": 3, "observation": "radius"})],
)
def test_pettingzoo_max_cycles_test(name, options):
    max_cycles_test(_module(name, **options))


def test_max_cycles_is_max_steps():
    env = crop_marl.parallel_env("HoleyGrid", max_cycles=7)
    assert env.core.max_steps == 7
    assert crop_marl.parallel_env("HoleyGrid", max_cycles=7, max_steps=7).core.max_steps == 7
    aec = crop_marl.env("Maze7", max_cycles=3)
    assert aec.unwrapped.core.max_steps == 3
    with pytest.raises(ValueError, match=r"max_cycles=7 and max_steps=9: they are one step limit"):
        crop_marl.parallel_env("HoleyGrid", max_cycles=7, max_steps=9)
    with pytest.raises(ValueError, match=r"max_steps must be an integer in \[1, "):
        crop_marl.parallel_env("HoleyGrid", max_cycles=0)


def test_max_cycles_survives_pickling():
    import pickle

    env = pickle.loads(pickle.dumps(crop_marl.parallel_env("Maze7", max_cycles=5)))
    assert env.core.max_steps == 5


# ---------------------------------------------------------------- render modes


def test_human_is_advertised_exactly_where_pygame_is_installed():
    import importlib.util

    has_pygame = importlib.util.find_spec("pygame") is not None
    modes = crop_marl.parallel_env("HoleyGrid").metadata["render_modes"]
    assert modes[:2] == ["ansi", "rgb_array"]
    assert ("human" in modes) == has_pygame
    assert crop_marl.GridEnv("HoleyGrid").metadata["render_modes"] == modes
    assert parallel_module.available_render_modes() == modes


def test_without_pygame_human_is_not_advertised_and_names_the_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "pygame" else real(n, *a)
    )
    assert parallel_module.available_render_modes() == ["ansi", "rgb_array"]


@pytest.mark.parametrize("name", ["HoleyGrid_2a", "Mazes7"])
def test_render_test_on_the_parallel_and_aec_envs_with_the_advertised_modes(name, monkeypatch):
    # the modes without "human", as on the base install (human is tested in test_play.py)
    monkeypatch.setattr(
        parallel_module.GridParallelEnv,
        "metadata",
        {**parallel_module.GridParallelEnv.metadata, "render_modes": ["ansi", "rgb_array"]},
    )
    render_test(lambda render_mode=None: crop_marl.env(name, render_mode=render_mode))
    render_test(
        lambda render_mode=None: parallel_to_aec(
            crop_marl.parallel_env(name, render_mode=render_mode)
        )
    )


def test_check_env_tries_every_advertised_mode(monkeypatch):
    from crop_marl.gridworld.gym_env import GridEnv

    monkeypatch.setattr(GridEnv, "metadata", {**GridEnv.metadata, "render_modes": ["ansi"]})
    check_env(gymnasium.make("crop_marl/Mazes7-v0").unwrapped)


# ---------------------------------------------------------------- reset infos, read-only access


def test_a_pools_reset_infos_say_which_layout_it_drew():
    env = crop_marl.parallel_env("Mazes9")
    for seed in range(5):
        _, infos = env.reset(seed=seed)
        (info,) = infos.values()
        index = info["layout_index"]
        assert env.layout_index == index
        assert env.layout is env.spec.layouts[index]
    _, infos = env.reset(options={"layout_index": 17})
    assert infos == {"agent_0": {"layout_index": 17}}


def test_layout_index_per_agent_of_a_multi_agent_pool_env():
    env = crop_marl.parallel_env("Mazes11", n_agents=3)
    _, infos = env.reset(seed=3)
    assert sorted(infos) == env.possible_agents
    assert len({i["layout_index"] for i in infos.values()}) == 1
    infos["agent_0"]["layout_index"] = -1  # each agent's info is its own dict
    assert infos["agent_1"]["layout_index"] == env.layout_index


def test_single_layouts_and_fresh_mazes_have_no_layout_index_info():
    assert crop_marl.parallel_env("HoleyGrid").reset(seed=0)[1] == {"agent_0": {}}
    fresh = crop_marl.parallel_env("Mazes", pool_size=0)
    assert fresh.reset(seed=0)[1] == {"agent_0": {}} and fresh.layout_index is None


def test_gym_reset_info_has_the_layout_index():
    env = gymnasium.make("crop_marl/Mazes7-v0")
    _, info = env.reset(seed=4)
    assert info == {"layout_index": env.unwrapped.layout_index}
    assert env.unwrapped.layout is env.unwrapped.core.spec.layouts[info["layout_index"]]
    assert gymnasium.make("crop_marl/HoleyGrid-v0").reset(seed=0)[1] == {}


def test_action_meanings_on_every_view():
    assert crop_marl.parallel_env("HoleyGrid_2a").action_meanings == MEANINGS
    assert crop_marl.env("HoleyGrid_2a").unwrapped.action_meanings == MEANINGS
    env = gymnasium.make("crop_marl/HoleyGrid-v0")
    assert env.unwrapped.action_meanings == MEANINGS
    assert env.get_wrapper_attr("action_meanings") == MEANINGS
    # the meanings are the moves: "right" (1) from the start of HoleyGrid goes one column right
    par = crop_marl.parallel_env("HoleyGrid")
    par.reset(seed=0)
    (r, c) = par.agent_positions["agent_0"]
    par.step({"agent_0": MEANINGS.index("down")})
    assert par.agent_positions["agent_0"] == (r + 1, c)


def test_layout_and_positions_are_read_only_and_follow_the_episode():
    env = crop_marl.parallel_env("HoleyGrid_2a")
    assert env.agent_positions == {}
    env.reset(seed=0)
    assert not env.layout.grid.flags.writeable and not env.layout.starts.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        env.layout.grid[0, 0] = 1
    with pytest.raises(AttributeError):
        env.layout = None  # a property without a setter
    starts = env.layout.starts.tolist()
    start = {a: tuple(rc) for a, rc in zip(env.agents, starts, strict=True)}
    assert env.agent_positions == start
    positions = env.agent_positions
    positions["agent_0"] = (0, 0)  # a copy: the env is untouched
    assert env.agent_positions == start
    # agent_0 of HoleyGrid_2a walks right into the hole at (1, 3) and leaves the grid
    env.step({"agent_0": 1, "agent_1": 3})
    _, _, term, _, _ = env.step({"agent_0": 1, "agent_1": 3})
    assert term["agent_0"] and "agent_0" not in env.agent_positions


def test_gym_agent_position():
    env = crop_marl.GridEnv("HoleyGrid")
    assert env.agent_position is None
    env.reset(seed=0)
    assert env.agent_position == (1, 1)
    env.step(1)
    assert env.agent_position == (1, 2)
    _, _, terminated, _, _ = env.step(1)  # the hole at (1, 3)
    assert terminated and env.agent_position is None


# ---------------------------------------------------------------- declared bounds


OBSERVATIONS = ["full", "radius", "action", "object", "rad", {"type": "object", "eta": 3}]


def _emitted(name: str, observation, episodes: int = 3, steps: int = 40):
    """Observations of random walks with random starts (every agent), with their space."""
    env = crop_marl.parallel_env(name, observation=observation, random_start=True)
    space = env.observation_space("agent_0")
    rng = np.random.default_rng(0)
    seen = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        seen += obs.values()
        for _ in range(steps):
            if not env.agents:
                break
            obs, *_ = env.step({a: int(rng.integers(4)) for a in env.agents})
            seen += obs.values()
    return space, seen


@pytest.mark.parametrize("observation", OBSERVATIONS, ids=str)
def test_every_registered_env_emits_only_what_its_space_declares(observation):
    lows, highs = [], []
    for name in names():
        space, seen = _emitted(name, observation)
        for obs in seen:
            assert obs.dtype == space.dtype and obs.shape == space.shape, name
            assert space.contains(obs), f"{name}: {obs} outside {space}"
        lows.append(min(int(o.min()) for o in seen))
        highs.append(max(int(o.max()) for o in seen))
    if observation in ("full", "radius", "action", "rad"):
        # the code bounds are tight: across the suite every declared code is emitted
        space = crop_marl.parallel_env("HoleyGrid_2a", observation=observation).observation_space(
            "agent_0"
        )
        assert min(lows) == int(space.low.min()) and max(highs) == int(space.high.max())
