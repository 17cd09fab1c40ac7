"""The batched evaluator (crop_marl.rl.evaluate.run_episodes) against hand-worked episodes.

HoleyGrid (agent_0 at (1, 1); HoleyGrid_2a adds agent_1 at (2, 1)), rows and columns from 0::

    #########
    #A HHH G#      goal at (1, 7)
    #       #
    #       #
    #       #
    #  HHH  #
    #########
"""

from __future__ import annotations

import zlib
from collections.abc import Callable

import numpy as np
import pytest
import torch
from conftest import bfs_actions

import crop_marl.rl.evaluate as evaluate
from crop_marl.gridworld.parallel_env import GridParallelEnv
from crop_marl.gridworld.registry import Protocol, get_spec
from crop_marl.rl.evaluate import EvalResult, run_episodes, sb3_policy

UP, RIGHT, DOWN, LEFT = range(4)
AGENT = 2
FULL = {"env": "HoleyGrid", "observation": "full"}


def by_cell(rule: Callable[[int, int], int]) -> evaluate.Policy:
    """A policy on Full observations: ``rule(row, col)`` of the observing agent's cell."""

    def act(batch: np.ndarray, deterministic: bool) -> np.ndarray:
        cells = [np.argwhere(obs == AGENT)[0] for obs in batch]
        return np.array([rule(int(r), int(c)) for r, c in cells])

    return act


def constant(action: int) -> evaluate.Policy:
    return lambda batch, deterministic: np.full(len(batch), action)


def down_right_up(row: int, col: int) -> int:
    """Down to row 2, Right along it to column 7, then Up into the goal: 8 steps from (1, 1)."""
    if row < 2:
        return DOWN
    return RIGHT if col < 7 else UP


def scripted(joint_actions: list[list[int]]) -> evaluate.Policy:
    """Plays one episode's joint actions in order (one call per step, live agents only)."""
    steps = iter(joint_actions)
    return lambda batch, deterministic: np.array(next(steps))


def test_always_right_falls_in_the_first_hole() -> None:
    result = run_episodes(constant(RIGHT), FULL, episodes=1, deterministic=True)
    assert result.returns.tolist() == [[-2 - 50]]
    assert result.lengths.tolist() == [2]
    assert result.holes.tolist() == [[True]] and result.success.tolist() == [[False]]


def test_always_up_bumps_the_wall_until_the_step_limit() -> None:
    result = run_episodes(constant(UP), FULL, episodes=1, deterministic=True)
    assert result.returns.tolist() == [[-100]] and result.lengths.tolist() == [100]
    assert not result.holes.any() and not result.success.any()
    assert run_episodes(constant(UP), {**FULL, "max_steps": 7}, 1, True).returns.tolist() == [[-7]]


def test_down_right_up_takes_the_shortest_path() -> None:
    result = run_episodes(by_cell(down_right_up), FULL, episodes=1, deterministic=True)
    assert result.returns.tolist() == [[50 - 8]] and result.lengths.tolist() == [8]
    assert result.success_rate == 1.0 and result.hole_rate == 0.0
    assert result.mean_return == get_spec("HoleyGrid").optimal_return


def test_two_agents_follow_each_other_to_the_goal() -> None:
    # step 1: agent_0 moves Down into (2, 1) as agent_1 leaves it to the Right (allowed);
    # then both run along row 2; agent_1 enters the goal at step 7, agent_0 at step 8
    result = run_episodes(
        by_cell(down_right_up), {"env": "HoleyGrid_2a", "observation": "full"}, 1, True
    )
    assert result.returns.tolist() == [[42, 43]]
    assert result.lengths.tolist() == [8] and result.collisions.tolist() == [0]
    assert result.success.all()
    assert result.mean_return == 42.5
    summary = result.summary()
    assert summary["return"] == 42.5
    assert (summary["return_agent0"], summary["return_agent1"]) == (42, 43)


COLLISION_SCRIPT = [
    [RIGHT, LEFT],  # (3, 1) and (3, 3) both into (3, 2): both blocked
    [UP, LEFT],  # to (2, 1) and (3, 2): free
    [RIGHT, UP],  # both into (2, 2): both blocked; the step limit (3) cuts the episode
]
COLLISION_STARTS = [[3, 1], [3, 3]]


def test_collisions_count_blocked_agent_steps() -> None:
    options = {"env": "HoleyGrid_2a", "observation": "full", "max_steps": 3}
    result = run_episodes(
        scripted(COLLISION_SCRIPT), options, 1, True, options=[{"starts": COLLISION_STARTS}]
    )
    assert result.collisions.tolist() == [4]
    assert result.returns.tolist() == [[-3, -3]] and result.lengths.tolist() == [3]
    # the env's own per-agent infos tell the same story
    env = GridParallelEnv(**options)
    env.reset(seed=0, options={"starts": COLLISION_STARTS})
    blocked = []
    for joint in COLLISION_SCRIPT:
        infos = env.step({"agent_0": joint[0], "agent_1": joint[1]})[4]
        blocked.append([infos["agent_0"]["blocked"], infos["agent_1"]["blocked"]])
    assert blocked == [[True, True], [False, False], [True, True]]
    assert result.collisions_per_episode == 4.0


STARTS = {(1, 1): 42, (2, 6): 48, (4, 7): 47}  # start -> return of down_right_up


def test_options_give_each_episode_its_start() -> None:
    starts = list(STARTS)
    options = [{"starts": [list(s)]} for s in starts]
    result = run_episodes(by_cell(down_right_up), FULL, 3, True, options=options)
    assert result.returns[:, 0].tolist() == list(STARTS.values())
    assert result.lengths.tolist() == [8, 2, 3]


def test_more_episodes_than_env_copies(monkeypatch: pytest.MonkeyPatch) -> None:
    # 7 episodes on 2 copies: each copy plays several episodes, each with its own start
    monkeypatch.setattr(evaluate, "MAX_PARALLEL", 2)
    starts = [list(STARTS)[e % 3] for e in range(7)]
    options = [{"starts": [list(s)]} for s in starts]
    result = run_episodes(by_cell(down_right_up), FULL, 7, True, options=options)
    assert result.returns[:, 0].tolist() == [STARTS[s] for s in starts]


def test_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        run_episodes(constant(UP), FULL, 0, True)
    with pytest.raises(ValueError, match="options has 1 entries for 2 episodes"):
        run_episodes(constant(UP), FULL, 2, True, options=[{}])


def test_same_seed_same_episodes() -> None:
    options = {**FULL, "random_start": True}
    a = run_episodes(by_cell(down_right_up), options, 10, True, seed=3)
    b = run_episodes(by_cell(down_right_up), options, 10, True, seed=3)
    c = run_episodes(by_cell(down_right_up), options, 10, True, seed=4)
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.lengths, b.lengths)
    assert not np.array_equal(a.lengths, c.lengths)
    # episode e resets with seed + e
    assert (
        a.returns[2].tolist()
        == run_episodes(by_cell(down_right_up), options, 1, True, 5).returns[0].tolist()
    )


@pytest.fixture(scope="module")
def untrained_ppo():
    from stable_baselines3 import PPO

    from crop_marl.rl.vec import make_vec_env

    venv = make_vec_env({"env": "Maze7", "observation": "radius"}, n_envs=1)
    return PPO("MlpPolicy", venv, seed=0, device="cpu")


def test_sampled_sb3_actions_are_reproducible_for_a_seed(untrained_ppo) -> None:
    # an untrained policy samples nearly uniform actions: every episode is a different walk
    options = {"env": "Maze7", "observation": "radius"}
    policy = sb3_policy(untrained_ppo)
    a = run_episodes(policy, options, 20, deterministic=False, seed=5)
    b = run_episodes(policy, options, 20, deterministic=False, seed=5)
    c = run_episodes(policy, options, 20, deterministic=False, seed=6)
    assert np.array_equal(a.returns, b.returns) and np.array_equal(a.lengths, b.lengths)
    assert not np.array_equal(a.lengths, c.lengths)


def test_evaluating_leaves_the_global_torch_generator_alone(untrained_ppo) -> None:
    # otherwise an evaluation would shift the draws of the training run around it
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    run_episodes(sb3_policy(untrained_ppo), {"env": "Maze7", "observation": "radius"}, 5, False)
    assert torch.equal(torch.rand(3), expected)


def test_registry_protocols() -> None:
    # holey grids: one greedy episode; mazes and pools: the mean of 100 sampled ones
    for name in ("HoleyGrid", "HoleyGridShift", "HoleyGrid_4a"):
        assert get_spec(name).protocol == Protocol(episodes=1, deterministic=True)
    for name in ("Maze7", "Mazes7", "Maze11"):
        assert get_spec(name).protocol == Protocol(episodes=100, deterministic=False)


def test_per_agent_metrics_add_up_to_team_metrics() -> None:
    rng = np.random.default_rng(0)

    def random_policy(batch: np.ndarray, deterministic: bool) -> np.ndarray:
        return rng.integers(4, size=len(batch))

    options = {"env": "HoleyGrid_4a", "observation": "radius"}
    result = run_episodes(random_policy, options, 12, deterministic=False, seed=0)
    assert result.returns.shape == result.success.shape == result.holes.shape == (12, 4)
    assert result.lengths.shape == result.collisions.shape == (12,)
    assert result.agent_returns.mean() == pytest.approx(result.mean_return)
    assert result.success.mean(axis=0).mean() == pytest.approx(result.success_rate)
    assert result.holes.mean(axis=0).mean() == pytest.approx(result.hole_rate)
    summary = result.summary()
    per_agent = [summary[f"return_agent{i}"] for i in range(4)]
    assert np.mean(per_agent) == pytest.approx(summary["return"])
    # each agent's return: -1 per step it acted, +50 for a goal, -50 for a hole
    steps_acted = -(result.returns - 50 * result.success + 50 * result.holes)
    assert (steps_acted >= 1).all() and (steps_acted <= result.lengths[:, None]).all()
    assert not (result.success & result.holes).any()
    assert result.holes.any() and result.collisions.sum() > 0  # random walks do both


def test_eval_result_summary_of_one_agent_has_no_per_agent_columns() -> None:
    result = EvalResult(
        returns=np.array([[42.0], [-52.0]]),
        success=np.array([[True], [False]]),
        holes=np.array([[False], [True]]),
        collisions=np.array([0, 0]),
        lengths=np.array([8, 2]),
    )
    assert result.summary() == {
        "return": -5.0,
        "success": 0.5,
        "holes": 0.5,
        "collisions": 0.0,
        "length": 5.0,
    }


# --- the batched evaluator plays the same episodes as the env's own API -------------------------


def hashed(batch: np.ndarray, deterministic: bool) -> np.ndarray:
    """A varied policy that is a pure function of each observation, so batching cannot change it.

    Where it sees a way to a goal (and the agent alone) it mostly walks a shortest path there, so
    episodes end at many lengths; otherwise, and on one step in three, it plays the observation's
    hash.
    """
    actions = []
    for obs in batch:
        h = zlib.crc32(obs.tobytes())  # hash() of bytes changes with PYTHONHASHSEED
        agent = np.argwhere(obs == AGENT)
        action = h % 4
        if obs.ndim == 2 and len(agent) == 1 and h % 3:
            try:
                grid = np.where(obs == AGENT, 1, obs)
                action = bfs_actions(grid, tuple(int(v) for v in agent[0]))[0]
            except AssertionError:  # no goal in sight
                pass
        actions.append(action)
    return np.array(actions)


def reference_episode(env_options: dict, seed: int, options: dict | None) -> tuple:
    """One episode through GridParallelEnv's public API.

    Returns: (returns, success, holes) per agent, collisions and length of the episode.
    """
    env = GridParallelEnv(**env_options)
    obs, _ = env.reset(seed=seed, options=options)
    n = len(env.possible_agents)
    returns, success, holes = [0.0] * n, [False] * n, [False] * n
    collisions = length = 0
    while env.agents:
        acting = list(env.agents)
        actions = hashed(np.stack([obs[a] for a in acting]), True)
        obs, rewards, _, _, infos = env.step(dict(zip(acting, actions.tolist(), strict=True)))
        length += 1
        for a in acting:
            i = env.agent_index[a]
            returns[i] += rewards[a]
            success[i] |= infos[a]["is_success"]
            holes[i] |= infos[a]["fell_in_hole"]
            collisions += infos[a].get("blocked", False)
    return returns, success, holes, collisions, length


@pytest.mark.parametrize(
    "env_options",
    [
        {"env": "HoleyGrid", "observation": "radius", "random_start": True},
        {"env": "Mazes7", "observation": "full", "random_start": True},
        {"env": "HoleyGrid", "observation": "rad"},  # stochastic: the generator's order matters
        {"env": "HoleyGrid_4a", "observation": "rad"},
        {"env": "HoleyGrid_4a", "observation": "object", "random_start": True},
        {"env": "HoleyGrid", "observation": "action", "n_agents": 3, "random_start": True},
        {"env": "Mazes7", "observation": "full", "n_agents": 2, "max_steps": 30},
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()),
)
def test_batched_episodes_equal_the_envs_own_episodes(
    env_options: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluate, "MAX_PARALLEL", 5)  # copies are reused for later episodes
    episodes, seed = 12, 40
    result = run_episodes(hashed, env_options, episodes, deterministic=True, seed=seed)
    for e in range(episodes):
        returns, success, holes, collisions, length = reference_episode(env_options, seed + e, None)
        assert result.returns[e].tolist() == returns, e
        assert result.success[e].tolist() == success and result.holes[e].tolist() == holes, e
        assert (result.collisions[e], result.lengths[e]) == (collisions, length), e
    outcomes = {
        (*r, n) for r, n in zip(result.returns.tolist(), result.lengths.tolist(), strict=True)
    }
    assert len(outcomes) > 1  # the episodes differ


def test_sb3_policy_draws_the_same_actions_as_predict(untrained_ppo) -> None:
    env = GridParallelEnv("Maze7", observation="radius", random_start=True)
    batch = np.stack([env.reset(seed=s)[0]["agent_0"] for s in range(64)])
    for deterministic in (True, False):
        torch.manual_seed(3)
        expected, _ = untrained_ppo.predict(batch, deterministic=deterministic)
        torch.manual_seed(3)
        assert sb3_policy(untrained_ppo)(batch, deterministic).tolist() == expected.tolist()


@pytest.mark.parametrize(
    ("algo", "observation", "net_arch"),
    [
        ("ppo", "full", None),
        ("a2c", "radius", None),
        ("ppo", "object", [32]),
        ("ppo", "radius", "relu"),
    ],
)
def test_the_lean_actor_draws_what_get_distribution_draws(algo, observation, net_arch) -> None:
    """sb3_policy's own pass through an MLP actor gives predict's actions bit for bit, greedy and
    sampled, on peaked and flat action distributions and batches of many sizes; a policy of
    another architecture (ReLU) acts through get_distribution itself."""
    from stable_baselines3 import A2C, PPO

    from crop_marl.rl.vec import make_vec_env

    venv = make_vec_env({"env": "Mazes7", "observation": observation}, n_envs=1)
    kwargs: dict = {}
    if net_arch == "relu":
        kwargs["policy_kwargs"] = {"activation_fn": torch.nn.ReLU}
    elif net_arch is not None:
        kwargs["policy_kwargs"] = {"net_arch": net_arch}
    model = (PPO if algo == "ppo" else A2C)("MlpPolicy", venv, seed=1, device="cpu", **kwargs)
    lean = evaluate._mlp_actor(model.policy)
    assert (lean is None) == (net_arch == "relu")
    with (
        torch.no_grad()
    ):  # peaked distributions: the draws depend on every bit of the probabilities
        for p in model.policy.parameters():
            p.mul_(4.0)
    env = GridParallelEnv("Mazes7", observation=observation, random_start=True)
    obs = np.stack([env.reset(seed=s)[0]["agent_0"] for s in range(300)])
    act = sb3_policy(model)
    for size in (1, 7, 64, 300):
        for deterministic in (True, False):
            torch.manual_seed(size)
            expected, _ = model.predict(obs[:size], deterministic=deterministic)
            torch.manual_seed(size)
            assert act(obs[:size], deterministic).tolist() == expected.tolist(), (
                size,
                deterministic,
            )


# --- one agent: the array path plays what the cores play -----------------------------------------


def order_sensitive(batch: np.ndarray, deterministic: bool) -> np.ndarray:
    """:func:`hashed`, with a third of its actions drawn from torch's generator: the draws
    follow the batch's rows, so a batch in another order or of another size changes the
    episodes."""
    actions = hashed(batch, True)
    flip = (torch.rand(len(batch)) < 0.3).numpy()
    actions[flip] = torch.randint(0, 4, (int(flip.sum()),)).numpy()
    return actions


@pytest.mark.parametrize(
    ("env_options", "episodes", "parallel"),
    [
        ({"env": "HoleyGrid", "observation": "radius"}, 12, 5),
        ({"env": "HoleyGridShift", "observation": "action", "random_start": True}, 30, 7),
        ({"env": "Mazes7", "observation": "radius", "random_start": True}, 100, 128),
        ({"env": "Mazes11", "observation": "full"}, 100, 32),
        # RAD: every augmentation drawn from its episode's generator, as the core's steps draw
        ({"env": "Mazes7", "observation": "rad"}, 100, 128),
        ({"env": "HoleyGridShift", "observation": "rad", "random_start": True}, 30, 7),
        (
            {"env": "Maze9", "observation": "rad", "random_start": True, "step_limit": "terminate"},
            20,
            6,
        ),
        # a fresh maze at every reset: a new layout on the canvas each episode
        (
            {"env": "Mazes", "maze_options": {"size": 9, "pool_size": 0}, "observation": "full"},
            30,
            8,
        ),
        (
            {"env": "Maze11", "observation": {"type": "object", "eta": 2}, "random_start": True},
            40,
            9,
        ),
        (
            {
                "env": "Maze9",
                "observation": "radius",
                "random_start": True,
                "step_limit": "terminate",
                "max_steps": 12,
            },
            20,
            6,
        ),
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()) if isinstance(o, dict) else str(o),
)
def test_the_array_path_plays_the_cores_episodes(
    env_options: dict, episodes: int, parallel: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(evaluate, "MAX_PARALLEL", parallel)
    # a recorder keeps run_episodes on the cores (the path the array path must equal)
    on_cores = run_episodes(
        order_sensitive, env_options, episodes, False, 5, record=lambda *_: None
    )
    calls = []
    real = evaluate._play_arrays
    monkeypatch.setattr(evaluate, "_play_arrays", lambda *a: calls.append(1) or real(*a))
    as_arrays = run_episodes(order_sensitive, env_options, episodes, False, 5)
    assert calls, "one agent and a deterministic observation or RAD take the array path"
    for field in ("returns", "success", "holes", "collisions", "lengths"):
        mine, ref = getattr(as_arrays, field), getattr(on_cores, field)
        assert mine.dtype == ref.dtype and np.array_equal(mine, ref), field
    ends = on_cores.success | on_cores.holes  # episodes of many lengths, some ended on a cell
    assert len(set(on_cores.lengths.tolist())) > 1 and ends.any()


def test_the_array_path_is_not_taken_where_it_cannot_play(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(evaluate, "_play_arrays", lambda *a: pytest.fail("array path taken"))
    run_episodes(hashed, {"env": "HoleyGrid_2a", "observation": "radius"}, 3, True)
    run_episodes(
        hashed, {"env": "HoleyGrid", "observation": "radius"}, 3, True, record=lambda *_: None
    )
