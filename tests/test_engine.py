"""crop_marl.gridworld.engine: the step rules, and the multi-agent collision rules seen through
the env.

Collision layouts use the small open room of conftest.ROOM (rows 1-3, cols 1-5, goal at (3, 5))::

    #######
    #A    #
    #     #
    #    G#
    #######
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOM, spec_from_text

import crop_marl
from crop_marl.gridworld.engine import (
    BLOCKED_BY_AGENT,
    BUMPED_WALL,
    FELL_IN_HOLE,
    MOVED,
    REACHED_GOAL,
    GridWorld,
)
from crop_marl.gridworld.grid import AGENT, GOAL, OTHER, parse_layout

UP, RIGHT, DOWN, LEFT = range(4)


def _room(starts, **options):
    env = crop_marl.parallel_env(spec_from_text(ROOM, "room"), n_agents=len(starts), **options)
    env.reset(seed=0, options={"starts": starts})
    return env


def _positions(env):
    return [tuple(p) for p in env.core.world.positions]


def _step(env, *actions):
    return env.step({f"agent_{i}": a for i, a in enumerate(actions)})


# ---------------------------------------------------------------- GridWorld on its own


def test_one_agent_world_step_rules():
    layout = parse_layout("#######\n#A HG #\n#     #\n#######")
    world = GridWorld(1, max_steps=10)
    world.reset(layout, layout.starts)
    assert world.canvas[1, 1] == AGENT and world.single
    rewards, terms, trunc = world.step([UP])  # wall
    assert (rewards, terms, trunc) == ([-1.0], [False], False)
    assert world.positions == [(1, 1)] and world.events == [BUMPED_WALL]
    rewards, terms, trunc = world.step([RIGHT])
    assert (rewards, terms, trunc) == ([-1.0], [False], False)
    assert world.positions == [(1, 2)] and world.events == [MOVED]
    assert world.canvas[1, 1] == 1 and world.canvas[1, 2] == AGENT
    rewards, terms, trunc = world.step([RIGHT])  # into the hole
    assert (rewards, terms, trunc) == ([-51.0], [True], False)
    assert world.events == [FELL_IN_HOLE] and world.done
    # a gone agent gets nothing more
    assert world.step([RIGHT]) == ([0.0], [False], False)
    assert world.t == 3


def test_world_truncates_at_max_steps():
    layout = parse_layout("#####\n#A G#\n#####")
    world = GridWorld(1, max_steps=3)
    world.reset(layout, layout.starts)
    assert world.step([UP])[2] is False
    assert world.step([UP])[2] is False
    assert world.step([UP])[2] is True


def test_world_goal_on_the_last_step_terminates_not_truncates():
    layout = parse_layout("#####\n#A G#\n#####")
    world = GridWorld(1, max_steps=2)
    world.reset(layout, layout.starts)
    world.step([RIGHT])
    rewards, terms, trunc = world.step([RIGHT])
    assert (rewards, terms, trunc) == ([49.0], [True], False)
    assert world.events == [REACHED_GOAL]


def test_multi_agent_world_canvas_and_views():
    layout = parse_layout(ROOM).with_starts([[1, 1], [2, 3]])
    world = GridWorld(2, max_steps=10)
    world.reset(layout, layout.starts)
    assert world.canvas[1, 1] == OTHER and world.canvas[2, 3] == OTHER
    obs0 = world.full_observation(0)
    assert obs0[1, 1] == AGENT and obs0[2, 3] == OTHER
    obs1 = world.full_observation(1)
    assert obs1[1, 1] == OTHER and obs1[2, 3] == AGENT
    # reading a view leaves the canvas as it was
    assert world.canvas[1, 1] == OTHER and world.canvas[2, 3] == OTHER


# ---------------------------------------------------------------- collision rules


def test_two_agents_into_one_cell_neither_moves():
    env = _room([[1, 1], [1, 3]])
    _, rew, term, trunc, infos = _step(env, RIGHT, LEFT)
    assert _positions(env) == [(1, 1), (1, 3)]
    assert rew == {"agent_0": -1, "agent_1": -1}
    assert not any(term.values()) and not any(trunc.values())
    assert infos["agent_0"]["blocked"] and infos["agent_1"]["blocked"]
    assert env.core.world.events == [BLOCKED_BY_AGENT, BLOCKED_BY_AGENT]


def test_three_agents_into_one_cell_none_moves():
    env = _room([[1, 1], [1, 3], [2, 2]])
    _step(env, RIGHT, LEFT, UP)
    assert _positions(env) == [(1, 1), (1, 3), (2, 2)]


def test_move_into_a_staying_agent_is_cancelled():
    env = _room([[1, 1], [1, 2]])
    _, _, _, _, infos = _step(env, RIGHT, UP)  # agent_1 bumps the wall and stays
    assert _positions(env) == [(1, 1), (1, 2)]
    assert infos["agent_0"]["blocked"] and not infos["agent_1"]["blocked"]
    assert env.core.world.events == [BLOCKED_BY_AGENT, BUMPED_WALL]


def test_swap_is_cancelled():
    env = _room([[1, 1], [1, 2]])
    _step(env, RIGHT, LEFT)
    assert _positions(env) == [(1, 1), (1, 2)]
    # a vertical swap too
    env = _room([[1, 1], [2, 1]])
    _step(env, DOWN, UP)
    assert _positions(env) == [(1, 1), (2, 1)]


def test_move_into_a_cell_being_left_goes_ahead_train_of_agents():
    env = _room([[1, 1], [1, 2], [1, 3]])
    _, rew, _, _, infos = _step(env, RIGHT, RIGHT, RIGHT)
    assert _positions(env) == [(1, 2), (1, 3), (1, 4)]
    assert all(r == -1 for r in rew.values())
    assert not any(i["blocked"] for i in infos.values())
    # a follower into the cell of a leader that turns away
    env = _room([[1, 1], [1, 2]])
    _step(env, RIGHT, DOWN)
    assert _positions(env) == [(1, 2), (2, 2)]


def test_chain_cancellation_when_the_head_stays():
    env = _room([[1, 1], [1, 2], [1, 3]])
    _step(env, RIGHT, RIGHT, UP)  # the head bumps the wall
    assert _positions(env) == [(1, 1), (1, 2), (1, 3)]
    assert env.core.world.events == [BLOCKED_BY_AGENT, BLOCKED_BY_AGENT, BUMPED_WALL]


def test_chain_cancellation_when_the_head_is_contested():
    # agent_1 and agent_2 both want (1, 3); neither gets it, so agent_0 cannot follow agent_1
    env = _room([[1, 1], [1, 2], [2, 3]])
    _step(env, RIGHT, RIGHT, UP)
    assert _positions(env) == [(1, 1), (1, 2), (2, 3)]
    assert env.core.world.events == [BLOCKED_BY_AGENT] * 3


def test_long_chain_cancels_back_to_the_tail():
    env = _room([[1, 1], [1, 2], [1, 3], [1, 4], [1, 5]])
    _step(env, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT)  # agent_4 bumps the east wall
    assert _positions(env) == [(1, 1), (1, 2), (1, 3), (1, 4), (1, 5)]


def test_rotation_of_four_goes_ahead():
    # every move enters a cell its agent is leaving and no two agents swap
    env = _room([[1, 1], [1, 2], [2, 1], [2, 2]])
    _step(env, RIGHT, DOWN, UP, LEFT)
    assert _positions(env) == [(1, 2), (2, 2), (1, 1), (2, 1)]


def test_independent_agents_move_freely():
    env = _room([[1, 1], [3, 1]])
    _step(env, RIGHT, RIGHT)
    assert _positions(env) == [(1, 2), (3, 2)]


def test_terminated_agent_leaves_the_grid_at_once():
    env = _room([[3, 3], [3, 4]])
    obs, rew, term, trunc, infos = _step(env, RIGHT, RIGHT)  # agent_1 reaches the goal
    assert _positions(env) == [(3, 4), (3, 5)]
    assert rew == {"agent_0": -1, "agent_1": 49}
    assert term == {"agent_0": False, "agent_1": True}
    assert infos["agent_1"]["is_success"] and not infos["agent_1"]["fell_in_hole"]
    assert env.agents == ["agent_0"]
    # agent_0's view holds no other agent; the goal shows as goal
    full = env.core.world.full_observation(0)
    assert (full == OTHER).sum() == 0 and full[3, 5] == GOAL
    # the shared goal is not consumed: agent_0 reaches it too
    obs, rew, term, _, infos = env.step({"agent_0": RIGHT})
    assert rew == {"agent_0": 49} and term == {"agent_0": True}
    assert infos["agent_0"]["is_success"]
    assert env.agents == []


def test_an_agent_leaving_for_the_goal_vacates_its_cell_the_same_step():
    env = _room([[2, 5], [1, 5]])
    _step(env, DOWN, DOWN)  # agent_0 enters the goal, agent_1 follows into (2, 5)
    assert _positions(env)[1] == (2, 5)
    assert env.agents == ["agent_1"]


def test_two_agents_into_the_goal_at_once_neither_moves():
    env = _room([[3, 4], [2, 5]])
    _, rew, term, _, _ = _step(env, RIGHT, DOWN)
    assert _positions(env) == [(3, 4), (2, 5)]
    assert rew == {"agent_0": -1, "agent_1": -1} and not any(term.values())


def test_hole_cell_of_a_fallen_agent_can_be_entered_again():
    text = "#######\n#A H  #\n#    G#\n#######"
    env = crop_marl.parallel_env(spec_from_text(text), n_agents=2)
    env.reset(seed=0, options={"starts": [[1, 2], [2, 3]]})
    _, rew, term, _, infos = env.step({"agent_0": RIGHT, "agent_1": DOWN})
    assert rew["agent_0"] == -51 and term["agent_0"] and infos["agent_0"]["fell_in_hole"]
    assert env.agents == ["agent_1"]
    _, rew, term, _, _ = env.step({"agent_1": UP})
    assert env.core.world.positions[1] == (1, 3)  # the hole is free: agent_1 falls in too
    assert rew["agent_1"] == -51 and term["agent_1"]


def test_stepping_ignores_actions_of_gone_agents():
    env = _room([[3, 4], [1, 1]])
    _step(env, RIGHT, RIGHT)
    assert env.agents == ["agent_1"]
    _, rew, *_ = env.step({"agent_0": LEFT, "agent_1": DOWN})
    assert list(rew) == ["agent_1"]
    assert _positions(env)[1] == (2, 2)


@pytest.mark.parametrize("n", [2, 4])
def test_per_agent_full_observations_self_2_others_5(n):
    env = crop_marl.parallel_env(f"HoleyGrid_{n}a")
    obs, _ = env.reset(seed=0)
    starts = [(r, 1) for r in range(1, n + 1)]
    for i, agent in enumerate(env.agents):
        full = obs[agent]
        assert full[starts[i]] == AGENT and (full == AGENT).sum() == 1
        assert (full == OTHER).sum() == n - 1
        for j, cell in enumerate(starts):
            if j != i:
                assert full[cell] == OTHER
        # apart from the agents, the grid is the layout
        grid = np.array(env.core.layout.grid)
        mask = np.ones_like(full, dtype=bool)
        for cell in starts:
            mask[cell] = False
        np.testing.assert_array_equal(full[mask], grid[mask])


def test_step_limit_terminate_ends_every_agent_on_the_grid_as_a_termination():
    layout = parse_layout("#####\n#A G#\n#####")
    world = GridWorld(1, max_steps=2, step_limit="terminate")
    world.reset(layout, layout.starts)
    assert world.step([UP]) == ([-1.0], [False], False)
    assert world.step([UP]) == ([-1.0], [True], False)  # the limit: terminated, not truncated
    # several agents: the one that reached the goal earlier stays as it was, the others end
    room = parse_layout(ROOM).with_starts([[1, 1], [2, 3]])
    world = GridWorld(2, max_steps=1, step_limit="terminate")
    world.reset(room, room.starts)
    rewards, terms, trunc = world.step([UP, UP])
    assert terms == [True, True] and trunc is False
    truncating = GridWorld(2, max_steps=1)
    truncating.reset(room, room.starts)
    assert truncating.step([UP, UP])[1:] == ([False, False], True)


def test_step_limit_must_be_known():
    with pytest.raises(ValueError, match="step_limit must be one of"):
        GridWorld(1, max_steps=2, step_limit="stop")
