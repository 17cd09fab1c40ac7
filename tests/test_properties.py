"""Property tests (hypothesis): random valid layouts and action sequences keep the rules, and the
CROP functions keep their definitions on random grids and positions."""

from __future__ import annotations

from collections import deque

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import crop_marl
from crop_marl.gridworld.crop import (
    TIE_RULES,
    Action,
    Object,
    Radius,
    action,
    full_space,
    object_offsets,
    radius,
)
from crop_marl.gridworld.grid import (
    AGENT,
    FIELD,
    GOAL,
    HOLE,
    OTHER,
    WALL,
    LayoutError,
    parse_layout,
)
from crop_marl.gridworld.observations import make_observation
from crop_marl.gridworld.registry import EnvSpec

SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])

OBS_SPECS = [
    "full",
    "radius",
    "action",
    "object",
    "rad",
    "radius+object",
    {"type": "radius", "rho": 1},
    {"type": "object", "eta": 2},
    {"type": "rad", "augment": False},
]
CHAR = {WALL: "#", FIELD: " ", GOAL: "G", HOLE: "H"}


def _reachable_from_goals(grid):
    """Field cells from which a goal can be reached (this suite's own BFS)."""
    rows, cols = grid.shape
    seen = {tuple(c) for c in np.argwhere(grid == GOAL)}
    queue = deque(seen)
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (0, 1), (1, 0), (0, -1)):
            nxt = (r + dr, c + dc)
            inside = 0 <= nxt[0] < rows and 0 <= nxt[1] < cols
            if inside and nxt not in seen and grid[nxt] == FIELD:
                seen.add(nxt)
                queue.append(nxt)
    return sorted(c for c in seen if grid[c] == FIELD)


@st.composite
def layouts(draw, max_side=9, max_agents=4):
    """(text, starts): a random rectangular walled map with holes, goals and agent starts,
    constructed so that every agent can reach a goal."""
    rows = draw(st.integers(3, max_side))
    cols = draw(st.integers(4 if rows == 3 else 3, max_side))
    inner = (rows - 2) * (cols - 2)
    cells = draw(
        st.lists(
            st.sampled_from([FIELD] * 6 + [WALL] * 2 + [HOLE] * 2 + [GOAL]),
            min_size=inner,
            max_size=inner,
        )
    )
    grid = np.full((rows, cols), WALL, dtype=np.int8)
    grid[1:-1, 1:-1] = np.array(cells, dtype=np.int8).reshape(rows - 2, cols - 2)
    goal = (draw(st.integers(1, rows - 2)), draw(st.integers(1, cols - 2)))
    grid[goal] = GOAL
    reachable = _reachable_from_goals(grid)
    if not reachable:  # open a neighbour of the goal
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nxt = (goal[0] + dr, goal[1] + dc)
            if 0 < nxt[0] < rows - 1 and 0 < nxt[1] < cols - 1:
                grid[nxt] = FIELD
                break
        reachable = _reachable_from_goals(grid)
    k = draw(st.integers(1, min(max_agents, len(reachable))))
    picks = draw(st.lists(st.sampled_from(reachable), min_size=k, max_size=k, unique=True))
    chars = np.vectorize(CHAR.__getitem__)(grid)
    for r, c in picks:
        chars[r, c] = "A"
    text = "\n".join("".join(row) for row in chars)
    return text, sorted(picks)


@SETTINGS
@given(layouts())
def test_constructed_layouts_are_accepted_and_round_trip(case):
    text, starts = case
    layout = parse_layout(text)
    assert layout.to_text() == text
    np.testing.assert_array_equal(layout.starts, np.array(starts).reshape(-1, 2))


@SETTINGS
@given(
    st.lists(st.text(alphabet="#  AGHx.", min_size=0, max_size=8), min_size=0, max_size=7).map(
        "\n".join
    )
)
def test_any_text_is_accepted_or_rejected_with_a_layout_error(text):
    try:
        layout = parse_layout(text, "random.txt")
    except LayoutError as err:
        assert str(err).startswith("random.txt")
        return
    assert len(layout.starts) >= 1 and (layout.grid == GOAL).any()
    assert (layout.grid[0] == WALL).all() and (layout.grid[:, -1] == WALL).all()


@SETTINGS
@given(
    case=layouts(),
    obs=st.sampled_from(OBS_SPECS),
    max_steps=st.integers(1, 40),
    actions=st.lists(st.lists(st.integers(0, 3), min_size=4, max_size=4), max_size=60),
    seed=st.integers(0, 2**16),
)
def test_random_play_keeps_the_rules(case, obs, max_steps, actions, seed):
    text, starts = case
    spec = EnvSpec("random", (parse_layout(text),), max_steps=max_steps)
    env = crop_marl.parallel_env(spec, observation=obs)
    n = len(starts)
    grid = np.array(spec.layouts[0].grid)
    returns = dict.fromkeys(env.possible_agents, 0.0)
    observations, _ = env.reset(seed=seed)
    for joint in actions:
        space = env.observation_space(env.possible_agents[0])
        for o in observations.values():
            assert space.contains(o)
        if not env.agents:
            returns = dict.fromkeys(env.possible_agents, 0.0)
            observations, _ = env.reset()
            continue
        observations, rew, term, trunc, _ = env.step(
            {a: joint[i % 4] for i, a in enumerate(env.possible_agents) if a in env.agents}
        )
        for a, r in rew.items():
            returns[a] += r
            assert -(max_steps + 50) <= returns[a] <= 49
        world = env.core.world
        living = [world.positions[i] for i in range(n) if world.alive[i]]
        assert len(set(living)) == len(living)  # never two agents on one cell
        for i in range(n):
            cell = world.positions[i]
            assert grid[cell] != WALL
            assert (grid[cell] in (GOAL, HOLE)) != world.alive[i]
        if n > 1 or obs == "full":
            for i in range(n):
                full = world.full_observation(i)
                assert full[world.positions[i]] == AGENT and (full == AGENT).sum() == 1
                assert (full == OTHER).sum() == len(living) - world.alive[i]
        assert world.t <= max_steps


def full_observations(max_side=12):
    """Any grid of codes 0-5 (but 2) with the agent (2) on one cell, border or not."""

    @st.composite
    def build(draw):
        rows = draw(st.integers(1, max_side))
        cols = draw(st.integers(1, max_side))
        codes = draw(
            st.lists(
                st.sampled_from([WALL, FIELD, FIELD, GOAL, HOLE, OTHER]),
                min_size=rows * cols,
                max_size=rows * cols,
            )
        )
        grid = np.array(codes, dtype=np.int8).reshape(rows, cols)
        pos = (draw(st.integers(0, rows - 1)), draw(st.integers(0, cols - 1)))
        grid[pos] = AGENT
        return grid, pos

    return build()


def _padded_window(full, pos, rho):
    """An independent Radius: pad with Wall, then slice."""
    pr, pc = rho
    padded = np.pad(full, ((pr, pr), (pc, pc)), constant_values=WALL)
    return padded[pos[0] : pos[0] + 2 * pr + 1, pos[1] : pos[1] + 2 * pc + 1]


@SETTINGS
@given(full_observations(), st.integers(0, 4), st.integers(0, 4))
def test_radius_is_the_padded_window_centred_on_the_agent(case, pr, pc):
    full, pos = case
    out = radius(full, (pr, pc))
    assert out.shape == (2 * pr + 1, 2 * pc + 1) and out.dtype == np.int8
    assert out[pr, pc] == AGENT
    np.testing.assert_array_equal(out, _padded_window(full, pos, (pr, pc)))
    assert Radius((pr, pc)).space(full_space(full.shape)).contains(out)
    np.testing.assert_array_equal(Radius((pr, pc))(full), out)


@SETTINGS
@given(full_observations())
def test_action_is_radius_one_neighbours(case):
    full, _ = case
    window = radius(full, (1, 1))
    out = action(full)
    np.testing.assert_array_equal(out, [window[0, 1], window[1, 2], window[2, 1], window[1, 0]])
    assert Action().space(full_space(full.shape)).contains(out)


@SETTINGS
@given(full_observations(), st.integers(1, 3))
def test_object_offsets_point_at_the_nearest_cells(case, eta):
    full, pos = case
    types = (WALL, FIELD, GOAL, HOLE, OTHER)
    out = object_offsets(full, types, eta)
    assert out.shape == (len(types) * eta, 2)
    assert Object(eta, types).space(full_space(full.shape)).contains(out)
    rows, cols = full.shape
    for k, t in enumerate(types):
        block = out[k * eta : (k + 1) * eta]
        cells = [tuple(c) for c in np.argwhere(full == t)]  # reading order
        if not cells:
            np.testing.assert_array_equal(block, np.zeros((eta, 2)))
            continue
        # the reference order: distance, then reading order
        ranked = sorted(cells, key=lambda c: ((c[0] - pos[0]) ** 2 + (c[1] - pos[1]) ** 2, c))
        for i, (dr, dc) in enumerate(block):
            cell = (pos[0] + int(dr), pos[1] + int(dc))
            assert 0 <= cell[0] < rows and 0 <= cell[1] < cols
            assert full[cell] == t
            # the i-th nearest; with fewer cells than eta the nearest ones repeat
            assert cell == ranked[i % len(ranked)]
        nearest = (pos[0] + int(block[0, 0]), pos[1] + int(block[0, 1]))
        d = (nearest[0] - pos[0]) ** 2 + (nearest[1] - pos[1]) ** 2
        assert all((c[0] - pos[0]) ** 2 + (c[1] - pos[1]) ** 2 >= d for c in cells)
        assert all(c >= nearest for c in cells if (c[0] - pos[0]) ** 2 + (c[1] - pos[1]) ** 2 == d)


@SETTINGS
@given(full_observations(), st.integers(1, 3), st.sampled_from(TIE_RULES))
def test_every_tie_rule_takes_the_eta_nearest_distances(case, eta, ties):
    """Tie rules only reorder equally near cells: the distances are those of reading order (for a
    type with fewer than η cells, "authors" repeats as the paper's code does, so only the type is
    checked there)."""
    full, pos = case
    types = (WALL, FIELD, GOAL, HOLE, OTHER)
    out = object_offsets(full, types, eta, pos, ties)
    reference = object_offsets(full, types, eta, pos, "reading")
    for k, t in enumerate(types):
        rows = slice(k * eta, (k + 1) * eta)
        if (full == t).sum() >= eta:
            np.testing.assert_array_equal((out[rows] ** 2).sum(1), (reference[rows] ** 2).sum(1))
        for dr, dc in out[rows]:
            if (full == t).any():
                assert full[pos[0] + int(dr), pos[1] + int(dc)] == t


@SETTINGS
@given(case=layouts(max_agents=1), obs=st.sampled_from(OBS_SPECS), data=st.data())
def test_every_observation_type_lies_in_its_space_at_any_position(case, obs, data):
    text, _ = case
    layout = parse_layout(text)
    free = [tuple(int(v) for v in c) for c in np.argwhere(layout.grid == FIELD)]
    reachable = set(_reachable_from_goals(np.array(layout.grid)))
    start = data.draw(st.sampled_from(sorted(reachable & set(free))))
    env = crop_marl.parallel_env(EnvSpec("r", (layout,)), observation=obs)
    observations, _ = env.reset(seed=0, options={"starts": [list(start)]})
    space = env.observation_space("agent_0")
    assert space.contains(observations["agent_0"])
    typ = make_observation(obs)
    if typ.size_independent:
        assert (
            space.shape
            == make_observation(obs).for_env(env.core.features).space(full_space((50, 50))).shape
        )
