"""crop_marl.gridworld.generate: the maze generators, the pools built from them, and the
Procgen-style maze family ``Mazes`` (any size, pool size, seed, generator; a fresh maze at every
reset)."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import deque

import gymnasium
import numpy as np
import pytest

import crop_marl
from crop_marl.gridworld.generate import dfs_maze, maze_pool, paper_maze, wilson_maze
from crop_marl.gridworld.grid import FIELD, GOAL, WALL, optimal_return, parse_layout, shortest_path
from crop_marl.gridworld.registry import declared_threshold, entry, get_spec, maze_max_steps

POOLS = {7: "Mazes7", 9: "Mazes9", 11: "Mazes11", 13: "Mazes13", 15: "Mazes15"}
DISTINCT = {7: "DistinctMazes7", 9: "DistinctMazes9", 11: "DistinctMazes11"}


def _check_perfect_maze(layout, n):
    """Walls everywhere except a spanning tree of the odd cells; agent (n-2, 1), goal (1, n-2)."""
    g = layout.grid
    assert g.shape == (n, n)
    np.testing.assert_array_equal(layout.starts, [[n - 2, 1]])
    assert g[1, n - 2] == GOAL and (g == GOAL).sum() == 1
    assert (g[0] == WALL).all() and (g[-1] == WALL).all()
    assert (g[:, 0] == WALL).all() and (g[:, -1] == WALL).all()
    open_ = g != WALL
    assert set(np.unique(g)) <= {WALL, FIELD, GOAL}
    # every odd cell is carved; even-even cells (pillars) never are
    assert open_[1::2, 1::2].all()
    assert not open_[2:-1:2, 2:-1:2].any()
    k = ((n - 1) // 2) ** 2
    # a tree on k cells has k - 1 passages
    assert open_.sum() == k + (k - 1)
    # connected: BFS over open cells reaches them all
    seen = {(n - 2, 1)}
    queue = deque(seen)
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((-1, 0), (0, 1), (1, 0), (0, -1)):
            nxt = (r + dr, c + dc)
            if open_[nxt] and nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    assert len(seen) == open_.sum()
    assert shortest_path(g, (n - 2, 1)) is not None


@pytest.mark.parametrize("make", [dfs_maze, wilson_maze])
@pytest.mark.parametrize("n", [5, 7, 9, 11, 15])
def test_generated_mazes_are_perfect_and_solvable(make, n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        _check_perfect_maze(make(n, rng), n)


@pytest.mark.parametrize("make", [dfs_maze, wilson_maze])
def test_generators_are_deterministic_given_the_generator(make):
    a = [make(9, np.random.default_rng(3)) for _ in range(3)]
    b = [make(9, np.random.default_rng(3)) for _ in range(3)]
    assert a == b
    rng = np.random.default_rng(3)
    draws = [make(9, rng) for _ in range(10)]
    assert len(set(draws)) > 1


@pytest.mark.parametrize("bad", [4, 3, 6, 7.0, "7"])
def test_bad_maze_sizes(bad):
    with pytest.raises(ValueError, match=re.escape(repr(bad))):
        dfs_maze(bad, np.random.default_rng(0))
    with pytest.raises(ValueError, match="odd integer >= 5"):
        maze_pool(bad)


def test_dfs_7x7_makes_only_14_distinct_mazes_one_of_them_maze7():
    rng = np.random.default_rng(1)
    seen = {dfs_maze(7, rng) for _ in range(3000)}
    assert len(seen) == 14
    assert get_spec("Maze7").layouts[0] in seen


def test_wilson_7x7_reaches_all_192_spanning_trees():
    rng = np.random.default_rng(2)
    seen = {wilson_maze(7, rng) for _ in range(4000)}
    assert len(seen) == 192


@pytest.mark.parametrize("n", list(POOLS))
def test_registered_pools_hold_100_solvable_draws_none_the_single_maze(n):
    spec = get_spec(POOLS[n])
    single = get_spec(f"Maze{n}").layouts[0]
    assert len(spec.layouts) == 100 and spec.is_pool
    assert all(layout != single for layout in spec.layouts)
    for layout in spec.layouts:
        _check_perfect_maze(layout, n)
    assert spec.max_steps == (200 if n == 15 else 100)


def test_pool_is_deterministic_for_a_seed():
    # bypass the cache so both pools really are generated
    a = maze_pool.__wrapped__(9, 100, 0, "dfs")
    b = maze_pool.__wrapped__(9, 100, 0, "dfs")
    assert a == b
    c = maze_pool.__wrapped__(9, 100, 1, "dfs")
    assert a != c
    # the registered pool is exactly the paper's: seed 42 of its generator with Maze9 redrawn
    assert get_spec("Mazes9").layouts == maze_pool.__wrapped__(
        9, 100, 42, "paper", get_spec("Maze9").layouts[0]
    )


def test_pool_is_cached_and_shared():
    assert maze_pool(7, 100, 0, "dfs") is maze_pool(7, 100, 0, "dfs")


def test_mazes7_has_exactly_13_distinct_layouts_and_keeps_duplicates():
    layouts = get_spec("Mazes7").layouts
    assert len(layouts) == 100
    assert len(set(layouts)) == 13


@pytest.mark.parametrize("n", list(DISTINCT))
def test_distinct_pools_hold_100_different_mazes(n):
    spec = get_spec(DISTINCT[n])
    assert len(spec.layouts) == 100
    assert len(set(spec.layouts)) == 100
    assert get_spec(f"Maze{n}").layouts[0] not in spec.layouts
    for layout in spec.layouts:
        _check_perfect_maze(layout, n)


def test_distinct_option_of_maze_pool():
    pool = maze_pool(7, 100, generator="wilson", distinct=True)
    assert len(set(pool)) == 100
    # without distinct, a 7x7 DFS pool repeats itself
    assert len(set(maze_pool(7, 100, generator="dfs"))) <= 14


def test_impossible_distinct_pool_fails_clearly():
    # a 5x5 maze's 2x2 cell grid has only 4 spanning trees
    with pytest.raises(ValueError, match=r"100 distinct 5x5 .*'wilson'.*only 4 "):
        maze_pool(5, 100, distinct=True, generator="wilson")
    assert len(set(maze_pool(5, 4, distinct=True, generator="wilson"))) == 4


def test_bad_pool_arguments():
    with pytest.raises(ValueError, match=r"generator must be one of .*'kruskal'"):
        maze_pool(7, generator="kruskal")
    with pytest.raises(ValueError, match=r"positive integer, got 0"):
        maze_pool(7, count=0)


# The first and the last (100th) maze of the authors' Mazes11 pool, as their code draws it.
PAPER_MAZES11_FIRST = """\
###########
#        G#
# ####### #
#       # #
######### #
#         #
# ####### #
#   # #   #
### # # ###
#A  #     #
###########"""
PAPER_MAZES11_LAST = """\
###########
#        G#
######### #
#     #   #
# ### # ###
# # # #   #
# # # # # #
# #   # # #
# # ##### #
#A#       #
###########"""


def test_paper_pools_equal_the_authors_layout_by_layout():
    mazes7, mazes11 = get_spec("Mazes7").layouts, get_spec("Mazes11").layouts
    assert len(mazes7) == len(mazes11) == 100
    # Mazes7: 13 distinct layouts, mean optimal return 39.36, lowest 34
    returns7 = [optimal_return(m) for m in mazes7]
    assert len(set(mazes7)) == 13
    assert sum(returns7) / 100 == pytest.approx(39.36) and min(returns7) == 34
    # Mazes11: 100 distinct, mean 24.24, lowest 6; first and last as the authors' pool has them
    returns11 = [optimal_return(m) for m in mazes11]
    assert len(set(mazes11)) == 100
    assert sum(returns11) / 100 == pytest.approx(24.24) and min(returns11) == 6
    for layout, text in ((mazes11[0], PAPER_MAZES11_FIRST), (mazes11[-1], PAPER_MAZES11_LAST)):
        expected = parse_layout(text, "authors")
        np.testing.assert_array_equal(layout.grid, expected.grid)
        np.testing.assert_array_equal(layout.starts, expected.starts)


def test_paper_generator_continues_one_legacy_stream():
    # a pool is successive draws from one RandomState(seed), the single maze redrawn in-stream
    rng = np.random.RandomState(42)
    maze11 = get_spec("Maze11").layouts[0]
    draws = []
    while len(draws) < 5:
        maze = paper_maze(11, rng)
        if maze != maze11:
            draws.append(maze)
    assert tuple(draws) == get_spec("Mazes11").layouts[:5]
    _check_perfect_maze(draws[0], 11)


# --- the Procgen-style maze family, "Mazes" ----------------------------------------------------


def test_maze_family_pool_is_the_generators_pool_for_its_arguments():
    env = crop_marl.parallel_env(
        "Mazes", size=21, pool_size=50, pool_seed=7, generator="wilson", distinct=True
    )
    layouts = env.core.layouts
    assert layouts == maze_pool(21, 50, 7, "wilson", None, True)
    assert len(set(layouts)) == 50 and env.core.spec.is_pool
    _check_perfect_maze(layouts[0], 21)
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"].shape == (21, 21)
    assert env.core.max_steps == 300  # 100 · ⌈21² / 200⌉


def test_maze_family_through_gymnasium_make_takes_the_same_arguments():
    options = {"size": 9, "pool_size": 20, "pool_seed": 3, "generator": "dfs"}
    made = gymnasium.make("crop_marl/Mazes-v0", **options)
    par = crop_marl.parallel_env("Mazes", **options)
    assert made.unwrapped.core.layouts == par.core.layouts == maze_pool(9, 20, 3, "dfs")
    for seed in range(5):
        made.reset(seed=seed)
        par.reset(seed=seed)
        assert made.unwrapped.core.layout is par.core.layout


def test_maze_family_defaults_come_from_the_registry():
    spec = get_spec("Mazes")
    assert spec.layouts == maze_pool(7, 100, 0, "dfs") and spec.fresh is None
    assert spec.max_steps == 100 and spec.family == "maze"


@pytest.mark.parametrize("generator", ["dfs", "wilson", "paper"])
def test_pool_size_0_draws_a_fresh_maze_from_the_envs_seeded_generator(generator):
    env = crop_marl.parallel_env("Mazes", size=11, pool_size=0, generator=generator)
    mazes = []
    for seed in (0, 1, 2, 0):
        env.reset(seed=seed)
        mazes.append(env.core.layout)
        _check_perfect_maze(env.core.layout, 11)
    assert mazes[0] == mazes[3]  # the same seed, the same maze
    assert len(set(mazes[:3])) == 3
    # without a new seed every reset continues the generator: new mazes
    again = {env.reset()[0]["agent_0"].tobytes() for _ in range(5)}
    assert len(again) == 5
    assert env.core.spec.is_pool and len(env.core._memos) <= 1  # memo kept for one maze only
    with pytest.raises(ValueError, match="no fixed optimal return"):
        _ = env.core.spec.threshold
    with pytest.raises(ValueError, match="layout_index: Mazes draws a fresh maze"):
        env.reset(seed=0, options={"layout_index": 0})


def test_fresh_mazes_pass_pettingzoos_api_and_seed_tests():
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    parallel_api_test(crop_marl.parallel_env("Mazes", size=9, pool_size=0), num_cycles=200)
    parallel_seed_test(lambda: crop_marl.parallel_env("Mazes", size=9, pool_size=0))


def test_two_agents_in_fresh_mazes():
    env = crop_marl.parallel_env("Mazes", size=9, pool_size=0, n_agents=2)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"agent_0", "agent_1"} and env.state().shape == (3, 9, 9)


@pytest.mark.parametrize(
    ("options", "pattern"),
    [
        ({"size": 8}, r"maze size must be an odd integer >= 5 and <= 101 \(.*\), got 8"),
        ({"pool_size": -1}, r"pool_size must be in \[0, 100000\], got -1"),
        ({"pool_size": 2.5}, r"pool_size must be an integer >= 0, got 2.5"),
        ({"pool_seed": "7"}, r"pool_seed must be an integer >= 0 \(generator 'dfs'\), got '7'"),
        (
            {"generator": "prim"},
            r"generator must be one of \('paper', 'dfs', 'wilson'\), got 'prim'",
        ),
        ({"distinct": 1}, r"distinct must be True or False, got 1"),
    ],
)
def test_bad_maze_family_options_name_the_option(options, pattern):
    with pytest.raises(ValueError, match=pattern):
        crop_marl.parallel_env("Mazes", **options)


def test_maze_options_belong_to_the_maze_family_only():
    with pytest.raises(
        ValueError, match=r"size: options of a maze family \(Mazes\), not of 'Maze7'"
    ):
        crop_marl.parallel_env("Maze7", size=9)


@pytest.mark.parametrize("size", [7, 9, 11, 13, 15])
def test_the_familys_step_limit_rule_gives_the_registrys_limits(size):
    assert maze_max_steps(size) == get_spec(f"Mazes{size}").max_steps


# --- pools are built lazily, never at import --------------------------------------------------


def test_import_builds_no_pool_and_registers_declared_thresholds():
    code = (
        "import crop_marl, gymnasium\n"
        "from crop_marl.gridworld import generate\n"
        "print(generate.maze_pool.cache_info().currsize)\n"
        "print(gymnasium.spec('crop_marl/Mazes7-v0').reward_threshold)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["0", str(39.36 - 2)]


@pytest.mark.parametrize("name", [*POOLS.values(), *DISTINCT.values()])
def test_declared_optimal_returns_are_the_pools(name):
    # the registry states each pool's mean optimal return so import need not build the pool
    assert entry(name)["optimal_return"] == get_spec(name).optimal_return
    assert declared_threshold(name) == get_spec(name).threshold


def test_a_pool_is_generated_once_and_shared():
    get_spec.cache_clear()
    maze_pool.cache_clear()
    first = crop_marl.parallel_env("Mazes11").core.layouts
    second = crop_marl.parallel_env("Mazes11").core.layouts
    assert first is second and maze_pool.cache_info().misses == 1
