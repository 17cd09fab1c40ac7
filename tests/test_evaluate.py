"""The batched evaluator (crop_marl.evaluate.run_episodes) against hand-worked episodes.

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

from collections.abc import Callable

import numpy as np
import pytest
import torch

import crop_marl.evaluate as evaluate
from crop_marl.evaluate import EvalResult, run_episodes, sb3_policy
from crop_marl.parallel_env import GridParallelEnv
from crop_marl.registry import Protocol, get_spec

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

    from crop_marl.vec import make_vec_env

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
