"""Maze generators and pools of generated mazes.

A maze of odd size n has walls everywhere except the carved "cells" at odd (row, col) and the
passages between them; the agent starts at (n−2, 1) and the goal is at (1, n−2).

Three generators:

- ``"paper"`` — the paper's own generator, draw for draw: a randomized depth-first carve from the
  agent's cell driven by numpy's legacy ``RandomState`` (candidate order and choice as the authors'
  code has them), so a pool with seed 42 is the paper's MazesN pool, maze by maze, in order.
- ``"dfs"`` — the same kind of depth-first search on a modern ``numpy.random.Generator`` (another
  candidate order and draw, so other mazes). Both are biased: from that corner a 7×7 maze has only
  14 possible outcomes.
- ``"wilson"`` — Wilson's algorithm, a uniform draw over all spanning trees of the cell grid
  (192 for a 7×7 maze), for pools of *distinct* mazes.

Pools are pure functions of their arguments and cached, so every env copy in a process shares one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .grid import FIELD, GOAL, MAX_SIDE, WALL, Layout

GENERATORS = ("paper", "dfs", "wilson")
MAX_MAZE_SIZE = MAX_SIDE if MAX_SIDE % 2 else MAX_SIDE - 1
"""Largest maze side: the largest layout (101), so Object's int8 offsets stay inside ±100."""
DFS_MAZES: dict[int, int] = {5: 2, 7: 14, 9: 322, 11: 23_974}
"""Distinct mazes a depth-first carve from the agent's corner can give, by size (``"paper"`` and
``"dfs"`` alike: either may pick any candidate): counted by :func:`count_dfs_mazes` (size 11 takes
about 20 s, so it is stored; the test recounts up to 9)."""


def check_size(size: int) -> None:
    """Raises ValueError unless ``size`` is an odd integer in [5, :data:`MAX_MAZE_SIZE`]."""
    if (
        not isinstance(size, (int, np.integer))
        or isinstance(size, bool)
        or not 5 <= size <= MAX_MAZE_SIZE
        or size % 2 == 0
    ):
        raise ValueError(
            f"maze size must be an odd integer >= 5 and <= {MAX_MAZE_SIZE} (the largest layout "
            f"side, which keeps every observation inside its int8 space), got {size!r}"
        )


def spanning_trees(size: int) -> float:
    """Spanning trees of a size×size maze's cell grid (k×k cells, k = (size−1)/2): every maze
    any generator can draw, by the matrix-tree theorem. Exact up to 2**53; float('inf') when the
    count does not fit a float (it is then far above any pool)."""
    k = (size - 1) // 2
    n = k * k
    lap = np.zeros((n, n))
    for r in range(k):
        for c in range(k):
            i = r * k + c
            for j in ((i + 1) if c + 1 < k else None, (i + k) if r + 1 < k else None):
                if j is not None:
                    lap[i, i] += 1
                    lap[j, j] += 1
                    lap[i, j] = lap[j, i] = -1
    if n == 1:
        return 1.0
    sign, logdet = np.linalg.slogdet(lap[1:, 1:])
    if logdet > 700:
        return math.inf
    return float(round(math.exp(logdet)))


def count_dfs_mazes(size: int) -> int:
    """Distinct mazes of a depth-first carve from the agent's cell (size−2, 1), by enumerating
    every choice it can make (exponential: sizes up to 11)."""
    k = (size - 1) // 2
    trees: set[frozenset[tuple[int, int]]] = set()

    def nbrs(i: int) -> list[int]:
        r, c = divmod(i, k)
        out = [i - k] if r > 0 else []
        out += [i + 1] if c + 1 < k else []
        out += [i + k] if r + 1 < k else []
        return out + ([i - 1] if c > 0 else [])

    def carve(stack: tuple[int, ...], seen: frozenset[int], edges: frozenset) -> None:
        while stack:
            options = [j for j in nbrs(stack[-1]) if j not in seen]
            if options:
                break
            stack = stack[:-1]
        else:
            trees.add(edges)
            return
        for j in options:
            carve((*stack, j), seen | {j}, edges | {(min(stack[-1], j), max(stack[-1], j))})

    start = (k - 1) * k
    carve((start,), frozenset({start}), frozenset())
    return len(trees)


def maze_capacity(size: int, generator: str) -> float:
    """At most how many distinct mazes ``generator`` can draw at ``size`` (exact for the
    depth-first generators up to size 11 and for ``"wilson"``; above 11 the depth-first count is
    bounded by the spanning trees, which exceed any pool there)."""
    if generator in ("paper", "dfs") and size in DFS_MAZES:
        return DFS_MAZES[size]
    return spanning_trees(size)


# This project's candidate order (up, right, down, left) and the paper's (left, right, up, down),
# two cells away, as (row, col) steps.
_DFS_STEPS = ((-2, 0), (0, 2), (2, 0), (0, -2))
_PAPER_STEPS = ((0, -2), (0, 2), (-2, 0), (2, 0))


def _cell_neighbours(r: int, c: int, n: int) -> list[tuple[int, int]]:
    return [(r + dr, c + dc) for dr, dc in _DFS_STEPS if 0 < r + dr < n - 1 and 0 < c + dc < n - 1]


def _finish(grid: NDArray[np.int8], name: str) -> Layout:
    n = grid.shape[0]
    grid[1, n - 2] = GOAL
    return Layout(grid, np.array([[n - 2, 1]], dtype=np.int64), name)


def _carve(
    size: int, steps: tuple[tuple[int, int], ...], pick: Callable[[list[int]], int]
) -> NDArray[np.int8]:
    """A randomized depth-first carve from the agent's cell (size−2, 1) on an all-wall grid.

    At each cell, the indices into ``steps`` of the unvisited cells two steps away (inside the
    border) are listed in ``steps``' order and ``pick`` chooses one; the wall between is carved and
    the search continues from there, stepping back when no candidate is left.
    """
    check_size(size)
    grid = np.full((size, size), WALL, dtype=np.int8)
    start = (size - 2, 1)
    grid[start] = FIELD
    stack = [start]
    while stack:
        r, c = stack[-1]
        candidates = [
            k
            for k, (dr, dc) in enumerate(steps)
            if 0 < r + dr < size - 1 and 0 < c + dc < size - 1 and grid[r + dr, c + dc] == WALL
        ]
        if not candidates:
            stack.pop()
            continue
        dr, dc = steps[pick(candidates)]
        grid[r + dr // 2, c + dc // 2] = FIELD
        grid[r + dr, c + dc] = FIELD
        stack.append((r + dr, c + dc))
    return grid


def dfs_maze(size: int, rng: np.random.Generator, name: str = "maze") -> Layout:
    """One maze carved by randomized depth-first search starting at the agent's cell."""
    grid = _carve(size, _DFS_STEPS, lambda ks: ks[int(rng.integers(len(ks)))])
    return _finish(grid, name)


def paper_maze(
    size: int, rng: np.random.RandomState | np.random.Generator, name: str = "maze"
) -> Layout:
    """One maze exactly as the paper's generator draws it from a legacy ``RandomState``.

    From the agent's cell, list the unvisited cells two steps away in the order left, right, up,
    down (inside the border), pick one with ``rng.choice`` over their indices 0–3, carve the wall
    between and continue from there; step back when none is left. ``rng`` advances exactly as in
    the authors' code, so successive calls continue their stream. A ``numpy.random.Generator``
    works too (its ``choice``: the same algorithm, other draws), for a fresh maze at each reset.
    """
    return _finish(_carve(size, _PAPER_STEPS, lambda ks: int(rng.choice(ks))), name)


def wilson_maze(size: int, rng: np.random.Generator, name: str = "maze") -> Layout:
    """One maze drawn uniformly from all spanning trees of the cell grid (Wilson's algorithm)."""
    check_size(size)
    grid = np.full((size, size), WALL, dtype=np.int8)
    cells = [(r, c) for r in range(1, size - 1, 2) for c in range(1, size - 1, 2)]
    in_tree = {(size - 2, 1)}
    grid[size - 2, 1] = FIELD
    for cell in cells:
        # Loop-erased random walk from `cell` until it hits the tree; `step[x]` is the last exit.
        step: dict[tuple[int, int], tuple[int, int]] = {}
        here = cell
        while here not in in_tree:
            options = _cell_neighbours(*here, size)
            step[here] = options[int(rng.integers(len(options)))]
            here = step[here]
        here = cell
        while here not in in_tree:
            nxt = step[here]
            grid[here] = FIELD
            grid[(here[0] + nxt[0]) // 2, (here[1] + nxt[1]) // 2] = FIELD
            in_tree.add(here)
            here = nxt
    return _finish(grid, name)


_MAKERS = {"paper": paper_maze, "dfs": dfs_maze, "wilson": wilson_maze}


def make_maze(generator: str, size: int, rng: np.random.Generator, name: str = "maze") -> Layout:
    """One maze from the named generator, drawn from ``rng`` (a fresh maze at a reset).

    Raises:
        ValueError: an unknown generator or a bad size.
    """
    if generator not in _MAKERS:
        raise ValueError(f"generator must be one of {GENERATORS}, got {generator!r}")
    return _MAKERS[generator](size, rng, name)


@lru_cache(maxsize=32)
def maze_pool(
    size: int,
    count: int = 100,
    seed: int = 0,
    generator: str = "dfs",
    exclude: Layout | None = None,
    distinct: bool = False,
) -> tuple[Layout, ...]:
    """``count`` mazes drawn with a fixed seed: the same arguments give the same pool.

    Args:
        size: odd side length, >= 5.
        count: number of draws kept.
        seed: seeds the pool's own random stream: a legacy ``numpy.random.RandomState`` for
            ``"paper"`` (the authors' seed is 42), a ``numpy.random.Generator`` otherwise.
        generator: ``"paper"`` (the authors' draws), ``"dfs"`` or ``"wilson"`` (uniform spanning
            trees).
        exclude: a maze never kept (the paper redraws the single reference maze of that size).
        distinct: redraw duplicates too, so the pool holds ``count`` different mazes.

    Raises:
        ValueError: bad arguments; ``distinct`` asking for more mazes than the generator can draw
            at that size (:func:`maze_capacity`: a 5×5 maze has only 4 spanning trees, 2 of
            them depth-first), said at once; or more than it finds in 1000 draws per maze wanted.
    """
    check_size(size)
    if generator not in _MAKERS:
        raise ValueError(f"generator must be one of {GENERATORS}, got {generator!r}")
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"pool count must be a positive integer, got {count!r}")
    capacity = maze_capacity(size, generator) - (exclude is not None)
    if distinct and count > capacity:
        raise ValueError(
            f"a pool of {count:,} distinct {size}x{size} mazes cannot be drawn: the {generator!r} "
            f"generator can draw only {capacity:,.0f} different ones at that size"
            + (" (one excluded)" if exclude is not None else "")
            + "; ask for fewer, a larger size, or distinct=False"
        )
    make = _MAKERS[generator]
    rng = np.random.RandomState(seed) if generator == "paper" else np.random.default_rng(seed)
    pool: list[Layout] = []
    seen: set[Layout] = set()
    budget = 1000 * count  # bounded: a pool that cannot be filled fails instead of spinning
    for _ in range(budget):
        if len(pool) == count:
            break
        maze = make(size, rng, f"maze{size}-{len(pool)}")  # type: ignore[arg-type]
        if maze == exclude or (distinct and maze in seen):
            continue
        pool.append(maze)
        seen.add(maze)
    if len(pool) < count:
        raise ValueError(
            f"could only find {len(pool)} acceptable {size}x{size} mazes with the {generator!r} "
            f"generator in {budget} draws, {count} requested"
        )
    return tuple(pool)
