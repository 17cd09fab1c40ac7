"""crop_marl.gridworld.crop: the CROP observation functions, checked against arrays worked out by
hand from the layout text, their spaces, the observation spec API and their use as supersuit
transforms.
HoleyGrid, with (row, col) indices::

      012345678
    0 #########
    1 #A HHH G#
    2 #       #
    3 #       #
    4 #       #
    5 #  HHH  #
    6 #########

Maze7::

      0123456
    0 #######
    1 #    G#
    2 # ### #
    3 # #   #
    4 ### # #
    5 #A  # #
    6 #######
"""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest
import supersuit
from gymnasium.spaces import Box

import crop_marl
from crop_marl.gridworld.crop import (
    Action,
    Full,
    Object,
    Radius,
    action,
    full_space,
    object_offsets,
    radius,
)
from crop_marl.gridworld.grid import FIELD, GOAL, HOLE, OTHER, WALL
from crop_marl.gridworld.observation_type import locate_agent
from crop_marl.gridworld.observations import (
    Composed,
    make_observation,
    observation_params,
    parse_observation_arg,
)

pytestmark = pytest.mark.filterwarnings(
    "ignore:The observation contains negative numbers:UserWarning"
)

# HoleyGrid's full observation with the agent at its start (1, 1), written out by hand.
HOLEY_FULL_11 = np.array(
    [
        [0, 0, 0, 0, 0, 0, 0, 0, 0],
        [0, 2, 1, 4, 4, 4, 1, 3, 0],
        [0, 1, 1, 1, 1, 1, 1, 1, 0],
        [0, 1, 1, 1, 1, 1, 1, 1, 0],
        [0, 1, 1, 1, 1, 1, 1, 1, 0],
        [0, 1, 1, 4, 4, 4, 1, 1, 0],
        [0, 0, 0, 0, 0, 0, 0, 0, 0],
    ],
    dtype=np.int8,
)
MAZE7_FULL_51 = np.array(
    [
        [0, 0, 0, 0, 0, 0, 0],
        [0, 1, 1, 1, 1, 3, 0],
        [0, 1, 0, 0, 0, 1, 0],
        [0, 1, 0, 1, 1, 1, 0],
        [0, 0, 0, 1, 0, 1, 0],
        [0, 2, 1, 1, 0, 1, 0],
        [0, 0, 0, 0, 0, 0, 0],
    ],
    dtype=np.int8,
)


def _moved(full, start, to):
    """The same full observation with the agent moved from ``start`` (a Field cell) to ``to``."""
    out = full.copy()
    out[start] = FIELD
    out[to] = 2
    return out


# Hand-worked CROPs: (layout, position) -> expected arrays.
# Object types are holey (wall, field, goal, hole) and maze (wall, field, goal).
CASES = {
    ("holey", (1, 1)): {
        "radius": [
            [0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0],
            [0, 0, 2, 1, 4],
            [0, 0, 1, 1, 1],
            [0, 0, 1, 1, 1],
        ],
        "action": [0, 1, 1, 0],
        "object1": [[-1, 0], [0, 1], [0, 6], [0, 2]],
        # eta=2: walls (0,1),(1,0); fields (1,2),(2,1); one goal repeated; holes (1,3),(1,4)
        "object2": [[-1, 0], [0, -1], [0, 1], [1, 0], [0, 6], [0, 6], [0, 2], [0, 3]],
    },
    ("holey", (2, 4)): {  # just below the middle hole of the top row
        "radius": [
            [0, 0, 0, 0, 0],
            [1, 4, 4, 4, 1],
            [1, 1, 2, 1, 1],
            [1, 1, 1, 1, 1],
            [1, 1, 1, 1, 1],
        ],
        "action": [4, 1, 1, 1],
        "object1": [[-2, 0], [0, -1], [-1, 3], [-1, 0]],
        # walls (0,4) d²=4 then (0,3) d²=5 (before (0,5) in reading order);
        # fields (2,3),(2,5) tie at 1 in reading order; holes (1,4) then (1,3) d²=2
        "object2": [[-2, 0], [-2, -1], [0, -1], [0, 1], [-1, 3], [-1, 3], [-1, 0], [-1, -1]],
    },
    ("holey", (2, 7)): {  # just below the goal, against the east wall
        "radius": [
            [0, 0, 0, 0, 0],
            [4, 1, 3, 0, 0],
            [1, 1, 2, 0, 0],
            [1, 1, 1, 0, 0],
            [1, 1, 1, 0, 0],
        ],
        "action": [3, 0, 1, 1],
        "object1": [[0, 1], [0, -1], [-1, 0], [-1, -2]],
        # walls: (1,8),(2,8)... d²: (2,8)=1, then (1,8),(3,8)=2 -> (1,8) first in reading order
        "object2": [[0, 1], [-1, 1], [0, -1], [1, 0], [-1, 0], [-1, 0], [-1, -2], [-1, -3]],
    },
    ("maze", (5, 1)): {
        "radius": [
            [0, 0, 1, 0, 1],
            [0, 0, 0, 0, 1],
            [0, 0, 2, 1, 1],
            [0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0],
        ],
        "action": [0, 1, 0, 0],
        "object1": [[-1, 0], [0, 1], [-4, 4]],
        # walls (4,1),(5,0) at d²=1; fields (5,2) then (3,1) at d²=4 before (5,3)
        "object2": [[-1, 0], [0, -1], [0, 1], [-2, 0], [-4, 4], [-4, 4]],
    },
    ("maze", (3, 4)): {
        "radius": [
            [1, 1, 1, 3, 0],
            [0, 0, 0, 1, 0],
            [0, 1, 2, 1, 0],
            [0, 1, 0, 1, 0],
            [1, 1, 0, 1, 0],
        ],
        "action": [0, 1, 0, 1],
        "object1": [[-1, 0], [0, -1], [-2, 1]],
        # walls (2,4),(4,4) at d²=1; fields (3,3),(3,5) at d²=1; one goal repeated
        "object2": [[-1, 0], [1, 0], [0, -1], [0, 1], [-2, 1], [-2, 1]],
    },
}

BASE = {"holey": (HOLEY_FULL_11, (1, 1), "HoleyGrid"), "maze": (MAZE7_FULL_51, (5, 1), "Maze7")}
MAZE_TYPES = (WALL, FIELD, GOAL)
HOLEY_TYPES = (WALL, FIELD, GOAL, HOLE)


def _full(family, pos):
    full, start, _ = BASE[family]
    return full if pos == start else _moved(full, start, pos)


def test_hand_written_full_observations_match_the_env():
    obs, _ = crop_marl.parallel_env("HoleyGrid").reset(seed=0)
    np.testing.assert_array_equal(obs["agent_0"], HOLEY_FULL_11)
    assert obs["agent_0"].dtype == np.int8
    obs, _ = crop_marl.parallel_env("Maze7").reset(seed=0)
    np.testing.assert_array_equal(obs["agent_0"], MAZE7_FULL_51)


@pytest.mark.parametrize(("family", "pos"), list(CASES))
def test_pure_functions_on_hand_worked_cases(family, pos):
    full = _full(family, pos)
    want = CASES[(family, pos)]
    types = HOLEY_TYPES if family == "holey" else MAZE_TYPES
    assert locate_agent(full) == pos
    out = radius(full, (2, 2))
    np.testing.assert_array_equal(out, np.array(want["radius"], dtype=np.int8))
    assert out.dtype == np.int8
    np.testing.assert_array_equal(action(full), want["action"])
    np.testing.assert_array_equal(object_offsets(full, types, 1), want["object1"])
    np.testing.assert_array_equal(object_offsets(full, types, 2), want["object2"])
    # given the position, the functions skip the search and agree
    np.testing.assert_array_equal(radius(full, (2, 2), pos), want["radius"])
    np.testing.assert_array_equal(object_offsets(full, types, 2, pos), want["object2"])


@pytest.mark.parametrize(("family", "pos"), list(CASES))
def test_env_path_on_hand_worked_cases(family, pos):
    want = CASES[(family, pos)]
    name = BASE[family][2]
    specs = [
        ("full", _full(family, pos)),
        ("radius", want["radius"]),
        ("action", want["action"]),
        ("object", want["object1"]),
        ({"type": "object", "eta": 2}, want["object2"]),
    ]
    for spec, expected in specs:
        env = crop_marl.parallel_env(name, observation=spec)
        obs, _ = env.reset(seed=0, options={"starts": [list(pos)]})
        got = obs["agent_0"]
        np.testing.assert_array_equal(got, np.array(expected, dtype=np.int8), err_msg=str(spec))
        assert env.observation_space("agent_0").contains(got)
        genv = gymnasium.make(f"crop_marl/{name}-v0", observation=spec)
        gobs, _ = genv.reset(seed=0, options={"starts": [list(pos)]})
        np.testing.assert_array_equal(gobs, got)


def test_env_path_after_a_step():
    env = crop_marl.parallel_env("HoleyGrid", observation="action")
    env.reset(seed=0, options={"starts": [[3, 4]]})
    obs, *_ = env.step({"agent_0": 0})  # up to (2, 4): a hole above
    np.testing.assert_array_equal(obs["agent_0"], [4, 1, 1, 1])


# ---------------------------------------------------------------- two agents

# HoleyGrid_2a: agent_0 at (1, 1), agent_1 at (2, 1).
TWO_AGENT = {
    "agent_0": {
        "radius": [
            [0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0],
            [0, 0, 2, 1, 4],
            [0, 0, 5, 1, 1],
            [0, 0, 1, 1, 1],
        ],
        "action": [0, 1, 5, 0],
        # wall, field, goal, hole, other
        "object": [[-1, 0], [0, 1], [0, 6], [0, 2], [1, 0]],
    },
    "agent_1": {
        "radius": [
            [0, 0, 0, 0, 0],
            [0, 0, 5, 1, 4],
            [0, 0, 2, 1, 1],
            [0, 0, 1, 1, 1],
            [0, 0, 1, 1, 1],
        ],
        "action": [5, 1, 1, 0],
        # nearest: (1,1) is the other agent, (2,0) wall, (2,2) field
        "object": [[0, -1], [0, 1], [-1, 6], [-1, 2], [-1, 0]],
    },
}


@pytest.mark.parametrize("obs_type", ["radius", "action", "object"])
def test_two_agent_crops(obs_type):
    env = crop_marl.parallel_env("HoleyGrid_2a", observation=obs_type)
    obs, _ = env.reset(seed=0)
    for agent, want in TWO_AGENT.items():
        np.testing.assert_array_equal(obs[agent], np.array(want[obs_type], dtype=np.int8))
    if obs_type == "object":
        assert env.observation_space("agent_0").shape == (5, 2)
        assert env.core.observation.types == (WALL, FIELD, GOAL, HOLE, OTHER)


def test_two_agent_full_observation():
    obs, _ = crop_marl.parallel_env("HoleyGrid_2a").reset(seed=0)
    expected0 = HOLEY_FULL_11.copy()
    expected0[2, 1] = 5
    np.testing.assert_array_equal(obs["agent_0"], expected0)
    expected1 = HOLEY_FULL_11.copy()
    expected1[1, 1], expected1[2, 1] = 5, 2
    np.testing.assert_array_equal(obs["agent_1"], expected1)


def test_default_object_types_and_shapes():
    holey = crop_marl.parallel_env("HoleyGrid", observation="object")
    assert holey.observation_space("agent_0").shape == (4, 2)
    assert holey.core.observation.types == (WALL, FIELD, GOAL, HOLE)
    maze = crop_marl.parallel_env("Mazes11", observation="object")
    assert maze.observation_space("agent_0").shape == (3, 2)
    assert maze.core.observation.types == (WALL, FIELD, GOAL)
    assert crop_marl.parallel_env(
        "Maze7", observation={"type": "object", "eta": 2}
    ).observation_space("agent_0").shape == (6, 2)
    assert crop_marl.parallel_env("HoleyGrid_4a", observation="object").observation_space(
        "agent_0"
    ).shape == (5, 2)
    # explicit types by name, in the order given
    env = crop_marl.parallel_env(
        "HoleyGrid", observation={"type": "object", "objects": ["goal", "hole"]}
    )
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["agent_0"], [[0, 6], [0, 2]])


def test_object_absent_type_gives_zero_offsets():
    full = MAZE7_FULL_51
    np.testing.assert_array_equal(object_offsets(full, (HOLE, GOAL)), [[0, 0], [-4, 4]])
    np.testing.assert_array_equal(object_offsets(full, (HOLE,), eta=3), [[0, 0]] * 3)
    np.testing.assert_array_equal(object_offsets(full, (OTHER, WALL), eta=1), [[0, 0], [-1, 0]])


def test_locate_agent_without_an_agent_fails_clearly():
    with pytest.raises(ValueError, match=r"no agent \(code 2\)"):
        locate_agent(np.ones((3, 3), dtype=np.int8))
    with pytest.raises(ValueError, match=r"no agent"):
        Radius()(np.ones((5, 5), dtype=np.int8))


# ---------------------------------------------------------------- spaces and size independence


def test_spaces_are_exact():
    full = full_space((7, 9))
    assert full == Box(0, 5, (7, 9), np.int8)
    assert Full().space(full) == full
    assert Radius(2).space(full) == Box(0, 5, (5, 5), np.int8)
    assert Radius((1, 3)).space(full) == Box(0, 5, (3, 7), np.int8)
    assert Action().space(full) == Box(0, 5, (4,), np.int8)
    assert Object().space(full) == Box(-100, 100, (4, 2), np.int8)
    assert Object(2).space(full) == Box(-100, 100, (8, 2), np.int8)
    composed = make_observation("radius+object").space(full)
    assert composed.shape == (25 + 8,) and composed.dtype == np.int8
    np.testing.assert_array_equal(composed.low, [0] * 25 + [-100] * 8)
    np.testing.assert_array_equal(composed.high, [5] * 25 + [100] * 8)


@pytest.mark.parametrize("obs", ["radius", "action", "object", "radius+object", "radius+action"])
def test_crops_are_size_independent(obs):
    small = crop_marl.parallel_env("Maze7", observation=obs)
    large = crop_marl.parallel_env("Maze11", observation=obs)
    space7, space11 = small.observation_space("agent_0"), large.observation_space("agent_0")
    assert space7 == space11
    assert make_observation(obs).size_independent
    # a linear "policy" fitted to Maze7's space runs unchanged on Maze11
    weights = np.random.default_rng(0).normal(size=(gymnasium.spaces.flatdim(space7), 4))

    def policy(x):
        return int(np.argmax(np.asarray(x, dtype=np.float64).ravel() @ weights))

    obs7, _ = small.reset(seed=0)
    obs11, _ = large.reset(seed=0)
    for _ in range(20):
        assert space7.contains(obs11["agent_0"])
        obs11, *_ = large.step({"agent_0": policy(obs11["agent_0"])})
        if not large.agents:
            obs11, _ = large.reset()
    assert policy(obs7["agent_0"]) in range(4)


def test_full_is_not_size_independent():
    small = crop_marl.parallel_env("Maze7").observation_space("agent_0")
    large = crop_marl.parallel_env("Maze11").observation_space("agent_0")
    assert small.shape == (7, 7) and large.shape == (11, 11) and small != large
    assert not Full.size_independent
    assert not make_observation("rad").size_independent
    assert not make_observation("radius+full").size_independent


# ---------------------------------------------------------------- the observation spec API


def test_make_observation_accepts_every_form():
    assert make_observation(None) == Full()
    assert make_observation("radius") == Radius((2, 2))
    assert make_observation("Radius") == Radius()
    assert make_observation({"type": "radius", "rho": 3}).rho == (3, 3)
    assert make_observation({"type": "radius", "rho": [1, 2]}).rho == (1, 2)
    assert make_observation({"type": "object", "eta": 2}) == Object(eta=2)
    inst = Radius(1)
    assert make_observation(inst) is inst
    composed = make_observation(["radius", {"type": "action"}])
    assert isinstance(composed, Composed) and composed.parts == (Radius(), Action())
    assert make_observation("radius+action") == composed
    assert make_observation("fo") == Full()
    assert make_observation("r") == Radius()
    assert make_observation("o") == Object()
    moves = make_observation({"type": "action", "moves": [[-1, 0], [1, 0]]})
    assert moves.moves == ((-1, 0), (1, 0))
    assert make_observation("rad").describe().startswith("rad(")
    assert make_observation("radius+action").describe() == "radius(rho=2,2)+action"


@pytest.mark.parametrize(
    "spec",
    [
        "full",
        "radius:rho=3",
        "action:moves=(1,0),(0,1)",
        "object:eta=2",
        "object:objects=wall,goal",
        "rad:crop=0.9;augment=false",
        "radius+object",
    ],
)
def test_observation_params_are_json_that_make_observation_turns_back(spec):
    obs = make_observation(parse_observation_arg(spec)).for_env(frozenset({WALL, FIELD, GOAL}))
    params = observation_params(obs)
    assert make_observation(json.loads(json.dumps(params))) == obs
    parts = params if isinstance(params, list) else [params]
    assert [p["type"] for p in parts] == spec.split(":")[0].split("+")


def test_observation_params_name_object_types_and_fill_in_defaults():
    bound = make_observation("object").for_env(frozenset({WALL, FIELD, GOAL, HOLE}))
    assert observation_params(bound) == {
        "type": "object",
        "eta": 1,
        "objects": ["wall", "field", "goal", "hole"],
        "ties": "reading",
    }
    assert observation_params(make_observation("radius")) == {"type": "radius", "rho": [2, 2]}


@pytest.mark.parametrize(
    ("spec", "offending"),
    [
        ("radiu", r"'radiu'"),
        ({"type": "nope"}, r"'nope'"),
        ({"type": "radius", "size": 3}, r"\['size'\]"),
        ({"type": "object", "rho": 2}, r"\['rho'\]"),
        ({"type": "radius", "rho": -1}, r"-1"),
        ({"type": "radius", "rho": [2, -3]}, r"-3"),
        ({"type": "radius", "rho": "big"}, r"'big'"),
        ({"type": "object", "eta": 0}, r"got 0"),
        ({"type": "object", "eta": 1.5}, r"1\.5"),
        ({"type": "object", "objects": ["lava"]}, r"'lava'"),
        ({"type": "action", "moves": [1, 2]}, r"\(1, 2\)"),
        ({"type": "action", "moves": "up"}, r"'up'"),
        ({"type": "action", "moves": [[0, 1, 2]]}, r"\(0, 1, 2\)"),
        ({"type": "rad", "crop": 1.5}, r"1\.5"),
        ({"type": "rad", "crop": 0}, r"got 0"),
        ({"type": "rad", "crop": -0.2}, r"-0\.2"),
        ({"type": "rad", "cutout": [0.3, 0.1]}, r"\[0\.3, 0\.1\]"),
        ({"type": "rad", "cutout": [0.1, 1.0]}, r"\[0\.1, 1\.0\]"),
        ({"type": "rad", "cutout": "small"}, r"'small'"),
        ({"type": "rad", "cutout": ["a", "b"]}, r"\['a', 'b'\]"),
        ({"type": "rad", "augment": "no"}, r"augment must be True or False, got 'no'"),
        (42, r"42"),
        ({"rho": 2}, r"\{'rho': 2\}"),
    ],
)
def test_make_observation_errors_name_the_value_and_list_the_valid_types(spec, offending):
    with pytest.raises(ValueError, match=offending) as info:
        make_observation(spec)
    message = str(info.value)
    # every error lists the valid types with their parameters
    for piece in ("full", "radius (rho:", "action (moves:", "object (eta:", "rad (crop:"):
        assert piece in message, message


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("radius", {"type": "radius"}),
        ("radius:rho=3", {"type": "radius", "rho": 3}),
        ("radius:rho=1,2", {"type": "radius", "rho": [1, 2]}),
        ("object:eta=2", {"type": "object", "eta": 2}),
        (
            "object:eta=2;objects=wall,goal",
            {"type": "object", "eta": 2, "objects": ["wall", "goal"]},
        ),
        ("action:moves=(-1,0),(1,0)", {"type": "action", "moves": [(-1, 0), (1, 0)]}),
        ("radius+action", [{"type": "radius"}, {"type": "action"}]),
        ("radius:rho=1+object:eta=2", [{"type": "radius", "rho": 1}, {"type": "object", "eta": 2}]),
        ("rad:crop=0.9", {"type": "rad", "crop": 0.9}),
        ("rad:cutout=0.1,0.3", {"type": "rad", "cutout": [0.1, 0.3]}),
        ("rad:augment=false", {"type": "rad", "augment": False}),
        ("rad:augment=true;seed=3", {"type": "rad", "augment": True, "seed": 3}),
    ],
)
def test_parse_observation_arg(text, expected):
    parsed = parse_observation_arg(text)
    assert parsed == expected
    make_observation(parsed)  # and every parsed form builds


def test_parsed_observations_build_what_they_say():
    assert make_observation(parse_observation_arg("radius:rho=3")) == Radius(3)
    assert make_observation(parse_observation_arg("object:eta=2")) == Object(eta=2)
    rad = make_observation(parse_observation_arg("rad:crop=0.9;augment=false"))
    assert rad.crop == 0.9 and rad.augment is False
    assert make_observation(parse_observation_arg("object:objects=wall,goal")).objects == (
        WALL,
        GOAL,
    )


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("radius:rho", r"'rho' is not key=value"),
        ("action:moves=1,2,3", r"moves needs pairs of integers, got '1,2,3'"),
        ("radius:rho=-2", r"-2"),
        ("nope:x=1", r"'nope'"),
    ],
)
def test_parse_observation_arg_errors(text, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_observation(parse_observation_arg(text))


def test_direct_constructors_validate_too():
    with pytest.raises(ValueError, match=r"rho must be .* got \(-1, -1\)"):
        Radius(-1)
    with pytest.raises(ValueError, match=r"eta must be an integer >= 1, got 0"):
        Object(0)
    with pytest.raises(ValueError, match=r"objects lists a type twice"):
        Object(objects=("wall", 0))
    with pytest.raises(ValueError, match=r"'agent' is not one of"):
        Object(objects=("agent",))
    with pytest.raises(ValueError, match=r"moves must be a non-empty list"):
        Action(moves=())


# ---------------------------------------------------------------- as supersuit transforms


def _aec_trajectory(env, seed, steps=300):
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for agent in env.agent_iter(steps):
        obs, rew, term, trunc, info = env.last()
        out.append((agent, np.array(obs), rew, term, trunc))
        env.step(None if term or trunc else int(rng.integers(4)))
        if not env.agents:
            env.reset()
    return out


@pytest.mark.parametrize(
    ("name", "crop", "native"),
    [
        ("HoleyGrid", Radius(2), "radius"),
        ("HoleyGrid_2a", Radius(2), "radius"),
        ("Maze7", Action(), "action"),
        ("HoleyGrid_2a", Action(), "action"),
        ("Mazes7", Object(objects=("wall", "field", "goal")), "object"),
        ("HoleyGrid_2a", Object(objects=("wall", "field", "goal", "hole", "other")), "object"),
        ("HoleyGrid", Object(eta=2), {"type": "object", "eta": 2}),
    ],
)
def test_crop_as_supersuit_transform_on_pettingzoo(name, crop, native):
    wrapped = supersuit.observation_lambda_v0(crop_marl.env(name), crop, crop.space)
    reference = crop_marl.env(name, observation=native)
    for agent in reference.possible_agents:
        assert wrapped.observation_space(agent) == reference.observation_space(agent)
    a, b = _aec_trajectory(wrapped, 5), _aec_trajectory(reference, 5)
    assert len(a) == len(b) == 300
    for x, y in zip(a, b, strict=True):
        assert x[0] == y[0] and x[2:] == y[2:]
        np.testing.assert_array_equal(x[1], y[1])


@pytest.mark.parametrize(
    ("crop", "native"),
    [(Radius(2), "radius"), (Radius(1), {"type": "radius", "rho": 1}), (Action(), "action")],
)
@pytest.mark.parametrize("env_id", ["crop_marl/HoleyGrid-v0", "crop_marl/Mazes9-v0"])
def test_crop_as_supersuit_transform_on_gymnasium(env_id, crop, native):
    wrapped = supersuit.observation_lambda_v0(gymnasium.make(env_id), crop, crop.space)
    reference = gymnasium.make(env_id, observation=native)
    assert wrapped.observation_space == reference.observation_space
    rng = np.random.default_rng(0)
    ow, _ = wrapped.reset(seed=3)
    orf, _ = reference.reset(seed=3)
    for _ in range(300):
        np.testing.assert_array_equal(ow, orf)
        assert wrapped.observation_space.contains(ow)
        a = int(rng.integers(4))
        ow, rw, tw, uw, _ = wrapped.step(a)
        orf, rr, tr, ur, _ = reference.step(a)
        assert (rw, tw, uw) == (rr, tr, ur)
        if tw or uw:
            ow, _ = wrapped.reset()
            orf, _ = reference.reset()


def test_object_default_types_as_a_transform_on_a_maze():
    # unbound, Object takes the holey default; its hole offsets are (0, 0) in a maze
    wrapped = supersuit.observation_lambda_v0(
        gymnasium.make("crop_marl/Maze7-v0"), Object(), Object().space
    )
    obs, _ = wrapped.reset(seed=0)
    np.testing.assert_array_equal(obs, [[-1, 0], [0, 1], [-4, 4], [0, 0]])
