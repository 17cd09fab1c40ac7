"""The PettingZoo and Gymnasium views: third-party API checkers, docs/rules.md seen through
the envs, determinism, pickling, pools, the registry, bad input and rendering."""

from __future__ import annotations

import copy
import functools
import pickle
import re
import warnings

import gymnasium
import numpy as np
import pytest
from conftest import OPTIMAL_RETURNS, bfs_actions, spec_from_text
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, render_test, seed_test
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import crop_marl
from crop_marl.gridworld import render
from crop_marl.gridworld.crop import Action, Object, Radius
from crop_marl.gridworld.grid import AGENT, FIELD, optimal_return
from crop_marl.gridworld.registry import get_spec
from crop_marl.gridworld.wrappers import KeepEndedAgents

UP, RIGHT, DOWN, LEFT = range(4)
PZ_ENVS = ["HoleyGrid", "HoleyGrid_2a", "HoleyGrid_4a", "Maze7", "Mazes7"]
OBS_TYPES = ["full", "radius", "action", "object", "rad", "radius+object"]

# PettingZoo warns about Object's negative offsets in a 2-D array ("graphical observation");
# SB3 recommends flattening 2-D observations. Both are advice, not failures.
pytestmark = pytest.mark.filterwarnings(
    "ignore:The observation contains negative numbers:UserWarning",
    "ignore:Your observation .* has an unconventional shape:UserWarning",
)


def _render_env_fn(name, obs):
    """render_test builds an env for every mode of metadata["render_modes"]; "human" would open a
    pygame window (tested in test_play.py with SDL's dummy driver), so here it gets a render-less
    env, whose render() gives None as a human mode's does. The other modes pass unchanged."""

    def make(render_mode=None):
        mode = None if render_mode == "human" else render_mode
        return crop_marl.env(name, observation=obs, render_mode=mode)

    return make


# ---------------------------------------------------------------- PettingZoo's own tests


@pytest.mark.parametrize("obs", OBS_TYPES)
@pytest.mark.parametrize("name", PZ_ENVS)
def test_pettingzoo_api_test(name, obs):
    api_test(crop_marl.env(name, observation=obs), num_cycles=1000)


@pytest.mark.parametrize("obs", OBS_TYPES)
@pytest.mark.parametrize("name", PZ_ENVS)
def test_pettingzoo_parallel_api_test(name, obs):
    parallel_api_test(crop_marl.parallel_env(name, observation=obs), num_cycles=1000)


@pytest.mark.parametrize("obs", OBS_TYPES)
@pytest.mark.parametrize("name", PZ_ENVS)
def test_pettingzoo_seed_tests(name, obs):
    seed_test(functools.partial(crop_marl.env, name, observation=obs), num_cycles=500)
    parallel_seed_test(functools.partial(crop_marl.parallel_env, name, observation=obs))


@pytest.mark.parametrize("obs", OBS_TYPES)
@pytest.mark.parametrize("name", PZ_ENVS)
def test_pettingzoo_render_test(name, obs):
    render_test(_render_env_fn(name, obs))


def test_pettingzoo_api_test_with_random_starts_and_agent_count():
    api_test(crop_marl.env("Mazes9", n_agents=3, random_start=True, observation="action"))
    parallel_api_test(crop_marl.parallel_env("HoleyGridShift", n_agents=2, random_start=True))


def test_spaces_are_cached_objects():
    env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius")
    assert env.observation_space("agent_0") is env.observation_space("agent_0")
    assert env.observation_space("agent_0") is env.observation_space("agent_1")
    assert env.action_space("agent_0") is env.action_space("agent_1")
    assert env.action_space("agent_0") == gymnasium.spaces.Discrete(4)


def test_metadata_name_carries_a_version():
    assert crop_marl.parallel_env("HoleyGridShift2_2a").metadata["name"] == (
        "holey_grid_shift2_2a_v0"
    )
    assert crop_marl.parallel_env("Maze7").metadata["name"] == "maze7_v0"


# ---------------------------------------------------------------- Gymnasium and SB3 checkers


@pytest.mark.parametrize("env_id", crop_marl.GYM_IDS)
def test_gymnasium_and_sb3_check_env_full(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's checker must not even warn
        gym_check_env(gymnasium.make(env_id, observation="full").unwrapped)
    sb3_check_env(gymnasium.make(env_id, observation="full"))


@pytest.mark.parametrize("obs", OBS_TYPES)
@pytest.mark.parametrize("env_id", ["crop_marl/HoleyGrid-v0", "crop_marl/Mazes7-v0"])
def test_gymnasium_and_sb3_check_env_observations(env_id, obs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(gymnasium.make(env_id, observation=obs).unwrapped)
    sb3_check_env(gymnasium.make(env_id, observation=obs))


@pytest.mark.parametrize("mode", ["ansi", "rgb_array"])
def test_gymnasium_check_env_renders(mode):
    gym_check_env(gymnasium.make("crop_marl/Maze7-v0", render_mode=mode).unwrapped)


def test_gym_ids_are_every_one_agent_env():
    one_agent = [n for n in crop_marl.names() if get_spec(n).n_agents == 1]
    assert [f"crop_marl/{n}-v0" for n in one_agent] == crop_marl.GYM_IDS
    for n in one_agent:
        spec = gymnasium.spec(f"crop_marl/{n}-v0")
        if n == "Mazes":  # a family: its limit follows its size, its threshold its pool
            assert spec.max_episode_steps is None and spec.reward_threshold is None
            continue
        assert spec.max_episode_steps == get_spec(n).max_steps
        assert spec.reward_threshold == pytest.approx(get_spec(n).optimal_return - 2)
    assert gymnasium.spec("crop_marl/HoleyGrid-v0").reward_threshold == 40


# ---------------------------------------------------------------- rewards and termination


def _at(name, cell, **options):
    env = crop_marl.parallel_env(name, **options)
    env.reset(seed=0, options={"starts": [list(cell)]})
    return env


def test_goal_gives_49_and_terminates():
    env = _at("HoleyGrid", (1, 6))
    obs, rew, term, trunc, infos = env.step({"agent_0": RIGHT})
    assert rew == {"agent_0": 49}
    assert term == {"agent_0": True} and trunc == {"agent_0": False}
    assert infos["agent_0"] == {
        "is_success": True,
        "fell_in_hole": False,
        "TimeLimit.truncated": False,
    }
    assert env.agents == []
    assert obs["agent_0"][1, 7] == AGENT  # the last observation shows where it ended


def test_hole_gives_minus_51_and_terminates():
    env = _at("HoleyGrid", (1, 2))
    _, rew, term, trunc, infos = env.step({"agent_0": RIGHT})
    assert rew == {"agent_0": -51}
    assert term["agent_0"] and not trunc["agent_0"]
    assert infos["agent_0"]["fell_in_hole"] and not infos["agent_0"]["is_success"]
    assert not infos["agent_0"]["TimeLimit.truncated"]


@pytest.mark.parametrize("action", [UP, LEFT])
def test_wall_bump_stays_and_costs_1(action):
    env = _at("HoleyGrid", (1, 1))
    before, _ = env.reset(seed=0)
    obs, rew, term, trunc, infos = env.step({"agent_0": action})
    np.testing.assert_array_equal(obs["agent_0"], before["agent_0"])
    assert env.core.world.positions[0] == (1, 1)
    assert rew == {"agent_0": -1} and not term["agent_0"] and not trunc["agent_0"]
    assert not any(infos["agent_0"].values())


def test_plain_step_costs_1():
    env = _at("HoleyGrid", (1, 1))
    obs, rew, *_ = env.step({"agent_0": DOWN})
    assert rew == {"agent_0": -1} and obs["agent_0"][2, 1] == AGENT and obs["agent_0"][1, 1] == 1


@pytest.mark.parametrize(
    ("name", "limit"),
    [("HoleyGrid", 100), ("HoleyGrid_2a", 100), ("Maze7", 100), ("Maze15", 200), ("Mazes15", 200)],
)
def test_truncation_at_max_steps(name, limit):
    env = crop_marl.parallel_env(name)
    env.reset(seed=0)
    total = dict.fromkeys(env.agents, 0.0)
    for t in range(1, limit + 1):
        _, rew, term, trunc, infos = env.step(dict.fromkeys(env.agents, LEFT))  # col 0 is wall
        for a, r in rew.items():
            total[a] += r
        assert not any(term.values())
        if t < limit:
            assert not any(trunc.values()) and env.agents
            assert not any(i["TimeLimit.truncated"] for i in infos.values())
    assert all(trunc.values()) and len(trunc) == len(total)
    assert all(i["TimeLimit.truncated"] for i in infos.values())
    assert env.agents == []
    assert all(v == -limit for v in total.values())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(dict.fromkeys(env.possible_agents, LEFT))


def test_gym_truncation_at_max_steps_and_info():
    env = gymnasium.make("crop_marl/Maze15-v0")
    env.reset(seed=0)
    for t in range(1, 201):
        _, rew, term, trunc, info = env.step(LEFT)
        assert rew == -1 and not term
        assert trunc == (t == 200)
    assert info["TimeLimit.truncated"] is True
    # a shorter limit through gymnasium.make is Gymnasium's max_episode_steps alone
    env = gymnasium.make("crop_marl/HoleyGrid-v0", max_episode_steps=7)
    env.reset(seed=0)
    ends = [env.step(UP)[3] for _ in range(7)]
    assert ends == [False] * 6 + [True]


def test_max_steps_option_and_goal_on_the_last_step():
    env = _at("HoleyGrid", (1, 6), max_steps=1)
    _, rew, term, trunc, infos = env.step({"agent_0": RIGHT})
    assert rew["agent_0"] == 49 and term["agent_0"] and not trunc["agent_0"]
    assert not infos["agent_0"]["TimeLimit.truncated"]
    # with two agents, the one that finishes on the last step is terminated, the other truncated
    env = crop_marl.parallel_env("HoleyGrid_2a", max_steps=1)
    env.reset(seed=0, options={"starts": [[1, 6], [2, 1]]})
    _, rew, term, trunc, infos = env.step({"agent_0": RIGHT, "agent_1": LEFT})
    assert term == {"agent_0": True, "agent_1": False}
    assert trunc == {"agent_0": False, "agent_1": True}
    assert infos["agent_1"]["TimeLimit.truncated"] and not infos["agent_0"]["TimeLimit.truncated"]


def test_gym_view_rules():
    env = gymnasium.make("crop_marl/HoleyGrid-v0")
    env.reset(seed=0, options={"starts": [[1, 6]]})
    _, rew, term, trunc, info = env.step(RIGHT)
    assert (rew, term, trunc) == (49, True, False) and info["is_success"]
    env.reset(seed=0, options={"starts": [[1, 2]]})
    _, rew, term, trunc, info = env.step(RIGHT)
    assert (rew, term, trunc) == (-51, True, False) and info["fell_in_hole"]
    obs0, _ = env.reset(seed=0)
    obs, rew, term, trunc, _ = env.step(UP)
    assert (rew, term, trunc) == (-1, False, False)
    np.testing.assert_array_equal(obs, obs0)


# ---------------------------------------------------------------- optimal returns by walking


@pytest.mark.parametrize("name", list(OPTIMAL_RETURNS))
def test_optimal_return_by_walking_a_shortest_path(name):
    expected = OPTIMAL_RETURNS[name]
    layout = get_spec(name).layouts[0]
    assert optimal_return(layout) == expected
    actions = bfs_actions(np.array(layout.grid), tuple(int(v) for v in layout.starts[0]))
    assert len(actions) == 50 - expected
    # Parallel view
    env = crop_marl.parallel_env(name)
    env.reset(seed=0)
    total = 0.0
    for k, a in enumerate(actions):
        _, rew, term, trunc, infos = env.step({"agent_0": a})
        total += rew["agent_0"]
        assert term["agent_0"] == (k == len(actions) - 1) and not trunc["agent_0"]
    assert total == expected and infos["agent_0"]["is_success"]
    assert get_spec(name).optimal_return == expected
    # Gymnasium view
    genv = gymnasium.make(f"crop_marl/{name}-v0")
    genv.reset(seed=0)
    returns = [genv.step(a)[1] for a in actions]
    assert sum(returns) == expected


# ---------------------------------------------------------------- determinism and pickling


def _run(env, seed, steps, action_seed, reset_seeds=()):
    """Trajectory of ``steps`` random joint actions, resetting (without a seed unless one of
    ``reset_seeds`` is next) whenever the episode ends."""
    rng = np.random.default_rng(action_seed)
    seeds = list(reset_seeds)
    out = []
    obs, infos = env.reset(seed=seed)
    out.append(("reset", obs, infos))
    for _ in range(steps):
        actions = {a: int(rng.integers(4)) for a in env.agents}
        step = env.step(actions)
        out.append(("step", actions, *step))
        if not env.agents:
            obs, infos = env.reset(seed=seeds.pop(0) if seeds else None)
            out.append(("reset", obs, infos))
    return out


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return type(a) is type(b) and a == b


@pytest.mark.parametrize(
    ("name", "options"),
    [
        ("HoleyGrid", {"observation": "full"}),
        ("HoleyGrid_4a", {"observation": "radius+object"}),
        ("Mazes7", {"observation": "rad"}),
        ("Mazes11", {"observation": "object"}),
        ("Maze7", {"random_start": True, "observation": "action"}),
        ("HoleyGrid_2a", {"random_start": True, "observation": "rad"}),
    ],
)
def test_many_step_same_seed_determinism(name, options):
    a = _run(crop_marl.parallel_env(name, **options), 7, 600, 1, reset_seeds=[3, None, 5])
    b = _run(crop_marl.parallel_env(name, **options), 7, 600, 1, reset_seeds=[3, None, 5])
    assert sum(1 for e in a if e[0] == "reset") >= 3
    assert _same(a, b)
    # and a different seed gives a different run where the env has anything random to draw
    c = _run(crop_marl.parallel_env(name, **options), 8, 600, 1, reset_seeds=[4, None, 6])
    if (
        name in ("Mazes7", "Mazes11")
        or options.get("random_start")
        or options["observation"] == "rad"
    ):
        assert not _same(a, c)


def test_gym_view_many_step_determinism():
    def run(seed):
        env = gymnasium.make("crop_marl/Mazes9-v0", observation="rad", random_start=True)
        rng = np.random.default_rng(0)
        out = [env.reset(seed=seed)]
        for _ in range(600):
            step = env.step(int(rng.integers(4)))
            out.append(step)
            if step[2] or step[3]:
                out.append(env.reset())
        return out

    assert _same(run(1), run(1))
    assert not _same(run(1), run(2))


def test_pickle_round_trip_of_a_parallel_env():
    env = crop_marl.parallel_env("Mazes7", observation="rad", random_start=True)
    env.reset(seed=3)
    for _ in range(5):
        env.step({a: UP for a in env.agents})  # mid-episode: no maze cell is 5 moves up from a goal
    assert env.agents
    mid = pickle.loads(pickle.dumps(env))
    fresh = pickle.loads(
        pickle.dumps(crop_marl.parallel_env("Mazes7", observation="rad", random_start=True))
    )
    deep = copy.deepcopy(env)
    for other in (mid, fresh, deep):
        assert other.possible_agents == env.possible_agents
        assert other.observation_space("agent_0") == env.observation_space("agent_0")
        assert _same(_run(other, 11, 300, 2), _run(env, 11, 300, 2))


def test_pickle_round_trip_of_a_custom_layout_env(room_spec):
    env = crop_marl.parallel_env(room_spec, n_agents=3, observation=crop_marl.Rad(seed=1))
    env.reset(seed=0)
    copy_ = pickle.loads(pickle.dumps(env))
    assert copy_.core.spec == room_spec
    assert _same(_run(copy_, 5, 200, 9), _run(env, 5, 200, 9))


def test_pickled_gym_env_continues_mid_episode():
    env = gymnasium.make("crop_marl/Mazes9-v0", observation="rad", random_start=True).unwrapped
    env.reset(seed=4)
    env.step(RIGHT)
    twin = pickle.loads(pickle.dumps(env))
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = int(rng.integers(4))
        x, y = env.step(a), twin.step(a)
        assert _same(x, y)
        if x[2] or x[3]:
            assert _same(env.reset(), twin.reset())


def test_pickle_round_trip_of_a_multi_agent_env():
    env = crop_marl.parallel_env("HoleyGrid_4a", observation="object")
    env.reset(seed=0)
    env.step({a: DOWN for a in env.agents})
    copy_ = pickle.loads(pickle.dumps(env))
    assert _same(_run(copy_, 5, 200, 9), _run(env, 5, 200, 9))


# ---------------------------------------------------------------- pools


def _draws(env, seed, n=40):
    env.reset(seed=seed)
    seq = [env.core.layout]
    for _ in range(n - 1):
        env.reset()
        seq.append(env.core.layout)
    return seq


def test_pool_draws_follow_the_reset_seed():
    env = crop_marl.parallel_env("Mazes7")
    a = _draws(env, 1)
    assert _draws(env, 1) == a
    assert _draws(crop_marl.parallel_env("Mazes7"), 1) == a
    assert _draws(env, 2) != a
    assert len(set(a)) > 5  # the sequence really wanders over the pool
    pool = set(get_spec("Mazes7").layouts)
    assert set(a) <= pool


def test_pool_draws_ignore_global_random_state():
    env = crop_marl.parallel_env("Mazes9")
    # the legacy global state is touched on purpose: the env must not read it
    np.random.seed(0)  # noqa: NPY002
    a = _draws(env, 4)
    np.random.seed(1)  # noqa: NPY002
    np.random.random(100)  # noqa: NPY002
    assert _draws(env, 4) == a


def test_pool_draw_is_the_first_draw_of_the_seeded_generator():
    layouts = get_spec("Mazes7").layouts
    genv = gymnasium.make("crop_marl/Mazes7-v0").unwrapped
    penv = crop_marl.parallel_env("Mazes7")
    for seed in range(10):
        expected = int(gymnasium.utils.seeding.np_random(seed)[0].integers(len(layouts)))
        genv.reset(seed=seed)
        penv.reset(seed=seed)
        assert genv.core.layout is layouts[expected]
        assert penv.core.layout is layouts[expected]


def test_layout_index_option_picks_the_map():
    env = crop_marl.parallel_env("Mazes7")
    env.reset(seed=0, options={"layout_index": 17})
    assert env.core.layout is get_spec("Mazes7").layouts[17]
    with pytest.raises(ValueError, match=r"layout_index must be an integer in \[0, 99\], got 100"):
        env.reset(options={"layout_index": 100})


@pytest.mark.parametrize("copier", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))])
def test_copies_before_reset_do_not_share_draws(copier):
    env = crop_marl.parallel_env("Mazes11", observation="rad")
    one, two = copier(env), copier(env)
    a, b = _draws(one, 1), _draws(two, 2)
    assert a != b
    # unseeded first resets draw fresh entropy for each copy
    assert _draws(copier(env), None) != _draws(copier(env), None)
    # and copies reset with the same seed agree
    assert _draws(copier(env), 9) == _draws(copier(env), 9)


def test_gym_pool_draws_follow_the_seed():
    def draws(seed):
        env = gymnasium.make("crop_marl/DistinctMazes7-v0")
        env.reset(seed=seed)
        seq = [env.unwrapped.core.layout]
        for _ in range(30):
            env.reset()
            seq.append(env.unwrapped.core.layout)
        return seq

    assert draws(0) == draws(0)
    assert draws(0) != draws(1)


# ---------------------------------------------------------------- registry, names and agents


@pytest.mark.parametrize("name", crop_marl.names())
def test_every_registered_env_loads_and_steps(name):
    spec = get_spec(name)
    assert spec.family in ("holey", "maze")
    assert spec.max_steps in (100, 200)
    for other in spec.evaluate_on:
        assert other in crop_marl.names()
        assert get_spec(other).layouts[0].shape == spec.layouts[0].shape
    env = crop_marl.parallel_env(name, observation="radius")
    obs, infos = env.reset(seed=0)
    assert env.agents == [f"agent_{i}" for i in range(spec.n_agents)]
    _, rew, *_ = env.step(dict.fromkeys(env.agents, DOWN))
    assert set(rew) == set(env.possible_agents)
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())


def test_registry_family_protocols():
    assert get_spec("HoleyGrid").protocol.episodes == 1
    assert get_spec("HoleyGrid").protocol.deterministic is True
    assert get_spec("Mazes7").protocol.episodes == 100
    assert get_spec("Mazes7").protocol.deterministic is False
    assert get_spec("HoleyGrid").evaluate_on == ("HoleyGridShift", "HoleyGridTarget")
    assert get_spec("HoleyGrid").paper == "Train"


def test_agent_names_in_reading_order():
    env = crop_marl.parallel_env("HoleyGrid_4a")
    env.reset(seed=0)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]
    assert env.core.world.positions == [(1, 1), (2, 1), (3, 1), (4, 1)]
    env = crop_marl.parallel_env("HoleyGrid", n_agents=3)
    env.reset(seed=0)
    assert env.core.world.positions == [(1, 1), (2, 1), (3, 1)]
    env = crop_marl.parallel_env("HoleyGrid_4a", n_agents=2)
    env.reset(seed=0)
    assert env.core.world.positions == [(1, 1), (2, 1)]


def test_random_starts_are_distinct_free_cells_in_reading_order():
    env = crop_marl.parallel_env("Mazes9", n_agents=3, random_start=True)
    seen = set()
    for seed in range(30):
        env.reset(seed=seed)
        cells = env.core.world.positions
        assert len(set(cells)) == 3 and cells == sorted(cells)
        assert all(env.core.layout.grid[c] == FIELD for c in cells)
        seen.update(cells)
    assert len(seen) > 10


# ---------------------------------------------------------------- bad input


def test_unknown_env_name_lists_known_names():
    with pytest.raises(ValueError, match=r"unknown environment 'HoleyGird'.*HoleyGrid.*Maze7"):
        crop_marl.parallel_env("HoleyGird")
    with pytest.raises(ValueError, match=r"unknown environment 'Nope'.*Mazes11"):
        crop_marl.env("Nope")
    with pytest.raises(ValueError, match=r"unknown environment"):
        crop_marl.GridEnv("Nope")


@pytest.mark.parametrize(
    ("options", "pattern"),
    [
        ({"n_agents": 0}, r"n_agents must be an integer in \[1, 28\], got 0"),
        ({"n_agents": 29}, r"n_agents must be an integer in \[1, 28\], got 29"),
        ({"n_agents": 2.0}, r"n_agents .* got 2\.0"),
        ({"n_agents": True}, r"n_agents .* got True"),
        ({"max_steps": 0}, r"max_steps must be an integer in \[1, 100000\], got 0"),
        ({"max_steps": -5}, r"max_steps .* got -5"),
        ({"random_start": "yes"}, r"random_start must be True or False, got 'yes'"),
        ({"render_mode": "humane"}, r"render_mode must be one of \['ansi', 'rgb_array', 'human'\]"),
    ],
)
def test_invalid_options(options, pattern):
    with pytest.raises(ValueError, match=pattern):
        crop_marl.parallel_env("HoleyGrid", **options)


@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")
def test_invalid_gym_options():
    # (gymnasium.make itself turns "human" into rgb_array + its HumanRendering wrapper)
    with pytest.raises(ValueError, match=r"render_mode .*'bogus'"):
        crop_marl.GridEnv("HoleyGrid", render_mode="bogus")
    with pytest.raises(ValueError, match=r"render_mode .*'bogus'"):
        gymnasium.make("crop_marl/HoleyGrid-v0", render_mode="bogus")
    with pytest.raises(ValueError, match=r"max_steps .* got 0"):
        crop_marl.GridEnv("HoleyGrid", max_steps=0)
    # through gymnasium.make the one step limit is max_episode_steps: max_steps is refused
    with pytest.raises(ValueError, match=r"max_steps=150: .* max_episode_steps=150"):
        gymnasium.make("crop_marl/HoleyGrid-v0", max_steps=150)


def test_too_many_agents_for_a_small_layout():
    spec = spec_from_text("#####\n#A G#\n#####", "tiny")
    assert crop_marl.parallel_env(spec, n_agents=2).core.n_agents == 2
    with pytest.raises(ValueError, match=r"n_agents must be an integer in \[1, 2\], got 3"):
        crop_marl.parallel_env(spec, n_agents=3)


@pytest.mark.parametrize("bad", [5, -1, "up", 1.0, None, np.array([1]), np.array(1.0), np.int64(4)])
def test_invalid_actions(bad):
    env = crop_marl.parallel_env("HoleyGrid_2a")
    env.reset(seed=0)
    value = re.escape(repr(bad))
    with pytest.raises(ValueError, match=r"action for agent_0 must be an integer in 0\.\.3, got "):
        env.step({"agent_0": bad, "agent_1": 0})
    with pytest.raises(ValueError, match=value):
        env.step({"agent_0": bad, "agent_1": 0})
    genv = crop_marl.GridEnv("HoleyGrid")
    genv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in 0\.\.3, got " + value):
        genv.step(bad)


def test_missing_agent_in_the_action_dict():
    env = crop_marl.parallel_env("HoleyGrid_2a")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"no action for agent_1"):
        env.step({"agent_0": 0})


@pytest.mark.parametrize(
    "good", [np.int64(2), np.int8(2), np.array(2), np.array(2, dtype=np.int32)]
)
def test_numpy_integer_actions_are_accepted(good):
    # Discrete(4) contains all of these; np.array(2) is what SB3's model.predict(obs) returns
    assert gymnasium.spaces.Discrete(4).contains(good)
    env = crop_marl.parallel_env("HoleyGrid")
    env.reset(seed=0)
    _, rew, *_ = env.step({"agent_0": good})
    assert rew == {"agent_0": -1} and env.core.world.positions == [(2, 1)]
    genv = gymnasium.make("crop_marl/HoleyGrid-v0")
    genv.reset(seed=0)
    _, rew, *_ = genv.step(good)
    assert rew == -1 and genv.unwrapped.core.world.positions == [(2, 1)]


def test_stepping_a_finished_env_asks_for_reset():
    env = crop_marl.parallel_env("HoleyGrid")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"agent_0": 0})  # never reset
    env.reset(seed=0, options={"starts": [[1, 2]]})
    env.step({"agent_0": RIGHT})  # into the hole
    with pytest.raises(RuntimeError, match=r"finished episode.*reset"):
        env.step({"agent_0": RIGHT})
    genv = crop_marl.GridEnv("HoleyGrid")
    with pytest.raises(RuntimeError, match="reset"):
        genv.step(0)
    genv.reset(seed=0, options={"starts": [[1, 6]]})
    genv.step(RIGHT)
    with pytest.raises(RuntimeError, match=r"finished episode.*reset"):
        genv.step(RIGHT)
    # through gymnasium.make's wrappers too
    made = gymnasium.make("crop_marl/HoleyGrid-v0")
    made.reset(seed=0, options={"starts": [[1, 6]]})
    made.step(RIGHT)
    with pytest.raises(RuntimeError, match="reset"):
        made.step(RIGHT)


@pytest.mark.parametrize(
    ("starts", "pattern"),
    [
        ([[0, 0], [2, 1]], r"start \(0, 0\) is not a free cell"),
        ([[1, 3], [2, 1]], r"start \(1, 3\) is not a free cell"),  # a hole
        ([[1, 7], [2, 1]], r"start \(1, 7\) is not a free cell"),  # the goal
        ([[1, 1], [1, 1]], r"starts must be distinct cells"),
        ([[1, 1]], r"starts must be 2 \(row, col\) integer pairs"),
        ([[1, 1], [2, 1], [3, 1]], r"starts must be 2 \(row, col\) integer pairs"),
        ([[1.0, 1.0], [2.0, 1.0]], r"integer pairs"),
        ([[9, 9], [2, 1]], r"start \(9, 9\) is not a free cell"),
    ],
)
def test_bad_reset_starts(starts, pattern):
    env = crop_marl.parallel_env("HoleyGrid_2a")
    with pytest.raises(ValueError, match=pattern):
        env.reset(seed=0, options={"starts": starts})


def test_bad_gym_reset_starts():
    env = gymnasium.make("crop_marl/Maze7-v0")
    with pytest.raises(ValueError, match=r"start \(2, 2\) is not a free cell"):
        env.reset(seed=0, options={"starts": [[2, 2]]})


# ---------------------------------------------------------------- rendering

HOLEY_TEXT = "#########\n#A HHH G#\n#       #\n#       #\n#       #\n#  HHH  #\n#########\n"


def test_ansi_shows_the_map():
    env = crop_marl.parallel_env("HoleyGrid", render_mode="ansi")
    env.reset(seed=0)
    assert env.render() == HOLEY_TEXT
    env.step({"agent_0": DOWN})
    assert env.render() == HOLEY_TEXT.replace("#A HHH", "#  HHH", 1).replace(
        "#       #", "#A      #", 1
    )
    env = crop_marl.parallel_env("HoleyGrid_2a", render_mode="ansi")
    env.reset(seed=0)
    lines = env.render().splitlines()
    assert lines[1] == "#0 HHH G#" and lines[2] == "#1      #"
    genv = gymnasium.make("crop_marl/Maze7-v0", render_mode="ansi")
    genv.reset(seed=0)
    assert (
        genv.render()
        == "\n".join(["#######", "#    G#", "# ### #", "# #   #", "### # #", "#A  # #", "#######"])
        + "\n"
    )


def test_render_none_without_a_mode():
    env = crop_marl.parallel_env("HoleyGrid")
    env.reset(seed=0)
    assert env.render() is None


def test_rgb_array_shape_and_agent_colours():
    env = crop_marl.parallel_env("HoleyGrid_4a", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (7 * 24, 9 * 24, 3) and img.dtype == np.uint8
    # a corner of each agent's square (its index is drawn in the middle)
    centre = [tuple(img[r * 24 + 5, c * 24 + 5]) for r, c in env.core.world.positions]
    assert len(set(centre)) == 4  # one colour per agent
    field = tuple(img[3 * 24 + 12, 5 * 24 + 12])
    wall = tuple(img[12, 12])
    goal = tuple(img[1 * 24 + 12, 7 * 24 + 12])
    hole = tuple(img[1 * 24 + 12, 3 * 24 + 12])
    assert len({field, wall, goal, hole, *centre}) == 8
    genv = gymnasium.make("crop_marl/Maze11-v0", render_mode="rgb_array")
    genv.reset(seed=0)
    assert genv.render().shape == (11 * 24, 11 * 24, 3)


def test_coverage_radius_is_clipped_at_borders():
    full = crop_marl.parallel_env("HoleyGrid").reset(seed=0)[0]["agent_0"]
    mask = render.coverage(Radius(2), full, (1, 1))
    expected = np.zeros((7, 9), dtype=bool)
    expected[0:4, 0:4] = True
    np.testing.assert_array_equal(mask, expected)
    mask = render.coverage(Radius(1), full, (3, 4))
    expected = np.zeros((7, 9), dtype=bool)
    expected[2:5, 3:6] = True
    np.testing.assert_array_equal(mask, expected)


def test_coverage_action_is_the_four_neighbours():
    full = crop_marl.parallel_env("HoleyGrid").reset(seed=0)[0]["agent_0"]
    mask = render.coverage(Action(), full, (1, 1))
    assert sorted(map(tuple, np.argwhere(mask))) == [(0, 1), (1, 0), (1, 2), (2, 1)]


def test_coverage_object_is_the_nearest_cells():
    full = crop_marl.parallel_env("HoleyGrid").reset(seed=0)[0]["agent_0"]
    mask = render.coverage(Object(), full, (1, 1))
    # nearest wall (0, 1), field (1, 2), goal (1, 7), hole (1, 3)
    assert sorted(map(tuple, np.argwhere(mask))) == [(0, 1), (1, 2), (1, 3), (1, 7)]
    maze = crop_marl.parallel_env("Maze7").reset(seed=0)[0]["agent_0"]
    # an absent type (holes in a maze) marks nothing
    mask = render.coverage(Object(), maze, (5, 1))
    assert sorted(map(tuple, np.argwhere(mask))) == [(1, 5), (4, 1), (5, 2)]


def test_coverage_rgb_tints_each_agent():
    env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius")
    env.reset(seed=0)
    img = render.coverage_rgb(env.core.world, Radius(1))
    plain = render.rgb_array(env.core.world)
    assert img.shape == plain.shape and img.dtype == np.uint8
    far = (5 * 24 + 12, 7 * 24 + 12)  # outside both windows
    assert tuple(img[far]) == tuple(plain[far])
    near = (3 * 24 + 12, 2 * 24 + 12)  # inside agent_1's window only
    assert tuple(img[near]) != tuple(plain[near])


# ---------------------------------------------------------------- the global state


@pytest.mark.parametrize("observation", ["full", "radius", "object"])
def test_state_shows_the_grid_and_every_agent_on_its_own_plane(observation):
    env = crop_marl.parallel_env("HoleyGrid_2a", observation=observation)
    with pytest.raises(RuntimeError, match="before reset"):
        env.state()
    env.reset(seed=0)
    state = env.state()
    space = env.state_space
    assert space is env.state_space and space.shape == (3, 7, 9) and space.dtype == np.int8
    assert space.contains(state)
    layout = get_spec("HoleyGrid_2a").layouts[0].grid
    np.testing.assert_array_equal(state[0], layout)  # no agents drawn on plane 0
    assert [tuple(map(int, np.argwhere(plane)[0])) for plane in state[1:]] == [(1, 1), (2, 1)]
    assert state[1:].sum() == 2
    # the same whatever the agents observe: the state is not an observation
    other = crop_marl.parallel_env("HoleyGrid_2a", observation="action")
    other.reset(seed=0)
    np.testing.assert_array_equal(state, other.state())


def test_state_follows_moves_and_clears_an_agents_plane_when_it_leaves():
    env = crop_marl.parallel_env("HoleyGrid_2a")
    env.reset(seed=0, options={"starts": [[1, 2], [3, 3]]})
    env.step({"agent_0": RIGHT, "agent_1": UP})  # agent_0 into the hole at (1, 3)
    state = env.state()
    assert not state[1].any()  # agent_0 has left the grid
    assert tuple(map(int, np.argwhere(state[2])[0])) == (2, 3)
    assert env.state_space.contains(state)


def test_aec_env_has_the_state_through_pettingzoos_conversion():
    aec = crop_marl.env("HoleyGrid_4a")
    aec.reset(seed=0)
    assert aec.state().shape == aec.state_space.shape == (5, 7, 9)


def test_pool_state_shows_the_drawn_maze():
    env = crop_marl.parallel_env("Mazes7")
    env.reset(seed=3)
    np.testing.assert_array_equal(env.state()[0], env.core.layout.grid)


# ---------------------------------------------------------------- one source of the step limit


def _episode_end(env, action=LEFT):
    """(steps, terminated, truncated, info) of an episode of one repeated action."""
    env.reset(seed=0)
    for t in range(1, 10_000):
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return t, terminated, truncated, info
    raise AssertionError("the episode never ended")


@pytest.mark.parametrize(("limit", "expected"), [(None, 100), (150, 150), (7, 7)])
def test_gymnasium_max_episode_steps_alone_sets_the_limit(limit, expected):
    kwargs = {} if limit is None else {"max_episode_steps": limit}
    env = gymnasium.make("crop_marl/HoleyGrid-v0", **kwargs)
    assert env.spec.max_episode_steps == expected
    t, terminated, truncated, info = _episode_end(env)
    assert (t, terminated, truncated) == (expected, False, True)
    assert info["TimeLimit.truncated"] is True


@pytest.mark.parametrize("limit", [None, 150])
def test_step_limit_terminate_through_gymnasium_make(limit):
    kwargs = {} if limit is None else {"max_episode_steps": limit}
    env = gymnasium.make("crop_marl/HoleyGrid-v0", step_limit="terminate", **kwargs)
    t, terminated, truncated, info = _episode_end(env)
    assert (t, terminated, truncated) == (limit or 100, True, False)
    assert info["TimeLimit.truncated"] is False


def test_made_env_steps_as_the_direct_env_with_that_limit():
    made = gymnasium.make("crop_marl/Maze7-v0", max_episode_steps=12, observation="radius")
    direct = crop_marl.GridEnv("Maze7", max_steps=12, observation="radius")
    rng = np.random.default_rng(0)
    for episode in range(3):
        a, _ = made.reset(seed=episode)
        b, _ = direct.reset(seed=episode)
        np.testing.assert_array_equal(a, b)
        done = False
        while not done:
            action = int(rng.integers(4))
            got, want = made.step(action), direct.step(action)
            np.testing.assert_array_equal(got[0], want[0])
            assert got[1:] == want[1:]
            done = got[2] or got[3]


def test_a_goal_on_the_last_step_is_terminated_not_truncated_through_make():
    env = gymnasium.make("crop_marl/HoleyGrid-v0", max_episode_steps=1)
    env.reset(seed=0, options={"starts": [[1, 6]]})
    _, reward, terminated, truncated, info = env.step(RIGHT)
    assert (reward, terminated, truncated) == (49, True, False)
    assert not info["TimeLimit.truncated"]


def test_the_made_envs_spec_recreates_it_with_its_limit():
    env = gymnasium.make("crop_marl/HoleyGrid-v0", max_episode_steps=9, step_limit="terminate")
    again = gymnasium.make(env.spec)
    assert _episode_end(again)[:3] == (9, True, False)


def test_maze_family_limit_follows_the_size_and_max_episode_steps_overrides_it():
    env = gymnasium.make("crop_marl/Mazes-v0", size=21, pool_size=3)
    assert env.unwrapped.core.max_steps == 300 and env.spec.max_episode_steps == 300
    assert gymnasium.make("crop_marl/Mazes-v0", size=9).spec.max_episode_steps == 100
    assert gymnasium.make(env.spec).spec.max_episode_steps == 300  # the spec recreates it
    env = gymnasium.make("crop_marl/Mazes-v0", size=21, pool_size=3, max_episode_steps=40)
    assert _episode_end(env)[:3] == (40, False, True)


def test_keep_ended_agents_holds_an_ended_agent_until_the_episode_ends() -> None:
    """agent_0 falls into the hole beside it at once; agent_1 plays on. Wrapped, agent_0 stays in
    every step's dicts with a zero observation, reward 0 and terminated, and the rewards that
    matter are the env's own."""
    plain = crop_marl.parallel_env("HoleyGrid_2a", observation="radius")
    wrapped = KeepEndedAgents(crop_marl.parallel_env("HoleyGrid_2a", observation="radius"))
    plain.reset(seed=0)
    wrapped.reset(seed=0)
    assert wrapped.state().shape == plain.state().shape == (3, 7, 9)
    # agent_0 at (1, 1): right twice reaches the hole at (1, 3); agent_1 walks right meanwhile
    script = [(1, 1), (1, 1), (0, 1), (0, 1)]
    for t, (a0, a1) in enumerate(script):
        actions = {"agent_0": a0, "agent_1": a1}
        obs_p, rew_p, _, _, _ = plain.step({a: actions[a] for a in plain.agents})
        obs_w, rew_w, term_w, trunc_w, _ = wrapped.step(actions)  # agent_0's is ignored
        assert set(obs_w) == {"agent_0", "agent_1"} == set(wrapped.agents)
        assert rew_w["agent_1"] == rew_p["agent_1"]
        np.testing.assert_array_equal(obs_w["agent_1"], obs_p["agent_1"])
        if t == 1:  # the step into the hole: the env's own last step of agent_0
            assert rew_w["agent_0"] == rew_p["agent_0"] == -51 and term_w["agent_0"]
        if t > 1:
            assert rew_w["agent_0"] == 0 and term_w["agent_0"] and not trunc_w["agent_0"]
            assert not obs_w["agent_0"].any() and obs_w["agent_0"].dtype == np.int8
    assert plain.agents == ["agent_1"]


def test_keep_ended_agents_ends_the_episode_with_its_last_agent() -> None:
    env = KeepEndedAgents(crop_marl.parallel_env("HoleyGrid_2a", max_steps=5))
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, term, trunc, _ = env.step({a: 2 for a in env.agents})  # down: no hole, no goal
        steps += 1
    assert steps == 5 and all(trunc.values()) and not any(term.values())
