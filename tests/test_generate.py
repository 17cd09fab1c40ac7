"""crop_marl.env.generate: the DFS and Wilson maze generators and the pools built from them."""

from __future__ import annotations

import re
from collections import deque

import numpy as np
import pytest

from crop_marl.env.generate import dfs_maze, maze_pool, paper_maze, wilson_maze
from crop_marl.env.grid import FIELD, GOAL, WALL, optimal_return, parse_layout, shortest_path
from crop_marl.env.registry import get_spec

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
    with pytest.raises(ValueError, match=r"could only find 4 .*5x5.*'wilson'.*100 requested"):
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
