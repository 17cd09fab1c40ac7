"""Cell codes, actions, layout parsing and validation, and shortest paths.

A layout is a map drawn as text, one character a cell::

    #########
    #A HHH G#
    #       #

decoded once into an integer array of cell codes (the paper's codes, so observations stay
comparable with its reference runs). Agents' start cells are stored apart from the grid; the grid
itself holds only the static features Wall, Field, Goal and Hole.
"""

from __future__ import annotations

import os
import stat
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

WALL, FIELD, AGENT, GOAL, HOLE, OTHER = 0, 1, 2, 3, 4, 5
"""Cell codes. AGENT is the observing agent itself, OTHER any other agent."""

CODE_NAMES: dict[int, str] = {
    WALL: "wall",
    FIELD: "field",
    AGENT: "agent",
    GOAL: "goal",
    HOLE: "hole",
    OTHER: "other",
}
CODES_BY_NAME: dict[str, int] = {name: code for code, name in CODE_NAMES.items()}
MAX_CODE = OTHER

LEGEND: dict[str, int] = {"#": WALL, " ": FIELD, ".": FIELD, "A": AGENT, "G": GOAL, "H": HOLE}
"""Layout characters. ``A`` marks a start cell (the cell itself is Field)."""
CHARS: dict[int, str] = {WALL: "#", FIELD: " ", GOAL: "G", HOLE: "H"}

MOVES: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))
"""Each action's move as a (row, col) delta: 0 Up, 1 Right, 2 Down, 3 Left."""
ACTIONS: NDArray[np.int64] = np.array(MOVES)
"""(4, 2) :data:`MOVES` as an array, for indexing with an array of actions."""
ACTION_NAMES = ("up", "right", "down", "left")

STEP_REWARD, GOAL_REWARD, HOLE_REWARD = -1, 50, -50
MAX_SIDE = 101
"""Largest layout side accepted, for layout files and the maze family alike: Object's int8
offsets then stay inside its declared ±100 (they would wrap from side 129 on)."""


class LayoutError(ValueError):
    """A layout that cannot be used, with the place of the problem.

    Attributes:
        source: the file (or a description of where the text came from).
        line, column: 1-based position of the problem, or None when it concerns the whole map.
    """

    def __init__(self, source: str, message: str, line: int | None = None, col: int | None = None):
        self.source, self.line, self.column = source, line, col
        where = source if line is None else f"{source}:{line}" + ("" if col is None else f":{col}")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True, eq=False)
class Layout:
    """One map, decoded.

    Attributes:
        grid: (rows, cols) int8 cell codes of the static features (Wall, Field, Goal, Hole).
        starts: (n_agents, 2) int64 start cells in reading order, one row per ``A``.
        name: a short name for messages and pictures.
    """

    grid: NDArray[np.int8]
    starts: NDArray[np.int64]
    name: str = "layout"
    _key: bytes = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.grid.setflags(write=False)
        self.starts.setflags(write=False)
        key = self.grid.tobytes() + np.array(self.grid.shape, dtype=np.int64).tobytes()
        object.__setattr__(self, "_key", key)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape  # type: ignore[return-value]

    def __eq__(self, other: object) -> bool:
        """Two layouts are equal when their grids are (start cells aside)."""
        return isinstance(other, Layout) and self._key == other._key

    def __hash__(self) -> int:
        return hash(self._key)

    def with_starts(self, starts: NDArray[np.int64] | Sequence[Sequence[int]]) -> Layout:
        return Layout(
            self.grid.copy(), np.asarray(starts, dtype=np.int64).reshape(-1, 2), self.name
        )

    def to_text(self, agents: bool = True) -> str:
        """The map as drawn, the inverse of :func:`parse_layout`."""
        chars = np.vectorize(CHARS.__getitem__)(self.grid)
        if agents:
            for r, c in self.starts:
                chars[r, c] = "A"
        return "\n".join("".join(row) for row in chars)

    @property
    def features(self) -> frozenset[int]:
        """The static cell codes this map holds."""
        return frozenset(int(c) for c in np.unique(self.grid))

    @cached_property
    def distances(self) -> NDArray[np.int64]:
        """(rows, cols) read-only :func:`goal_distances` of this map, computed once."""
        dist = goal_distances(self.grid)
        dist.setflags(write=False)
        return dist


def parse_layout(text: str, source: str = "<string>") -> Layout:
    """Decode and validate a drawn map.

    Trailing blank lines and a trailing newline are ignored; every other line is a row.

    Raises:
        LayoutError: not rectangular, too large, unknown character, open border, no agent, no goal,
            or an agent that cannot reach any goal — naming the line and column.
    """
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise LayoutError(source, "the layout is empty")
    if len(lines) > MAX_SIDE or max(len(ln) for ln in lines) > MAX_SIDE:
        raise LayoutError(
            source,
            f"layout is {len(lines)}x{max(len(ln) for ln in lines)}; at most {MAX_SIDE}x{MAX_SIDE}",
        )
    width = len(lines[0])
    if width < 3 or len(lines) < 3:
        raise LayoutError(source, f"layout must be at least 3x3, got {len(lines)}x{width}")
    for i, ln in enumerate(lines, 1):
        if len(ln) != width:
            raise LayoutError(
                source, f"row has {len(ln)} characters, the first row has {width}", i, None
            )
        for j, ch in enumerate(ln, 1):
            if ch not in LEGEND:
                known = ", ".join(repr(k) for k in LEGEND)
                raise LayoutError(source, f"unknown character {ch!r} (known: {known})", i, j)
    codes = np.array([[LEGEND[ch] for ch in ln] for ln in lines], dtype=np.int8)
    rows, cols = codes.shape
    border = [(0, c) for c in range(cols)] + [(rows - 1, c) for c in range(cols)]
    border += [(r, 0) for r in range(rows)] + [(r, cols - 1) for r in range(rows)]
    for r, c in border:
        if codes[r, c] != WALL:
            raise LayoutError(source, "the border must be wall '#'", r + 1, c + 1)
    starts = np.argwhere(codes == AGENT)
    if len(starts) == 0:
        raise LayoutError(source, "no agent start 'A'")
    if not (codes == GOAL).any():
        raise LayoutError(source, "no goal 'G'")
    codes[codes == AGENT] = FIELD
    layout = Layout(codes, starts.astype(np.int64), Path(source).stem)
    for r, c in starts:
        if layout.distances[r, c] < 0:
            raise LayoutError(source, "agent cannot reach any goal", int(r) + 1, int(c) + 1)
    return layout


MAX_LAYOUT_BYTES = 1 << 20
"""Largest layout file read: a 101x101 map is ~10 KB; anything far larger is not a layout."""


def not_a_regular_file(path: Path) -> str | None:
    """What ``path`` is when it exists (or is a link) but is no regular file, as a phrase
    starting with the path ("x is a FIFO, not a regular file"); None otherwise."""
    try:
        mode = path.lstat().st_mode
    except OSError:
        return None
    if stat.S_ISLNK(mode):
        try:
            mode = path.stat().st_mode
        except OSError:
            return f"{path} is a link to {os.readlink(path)}, which does not exist"
    kinds = {
        stat.S_ISDIR: "a folder",
        stat.S_ISFIFO: "a FIFO",
        stat.S_ISSOCK: "a socket",
        stat.S_ISCHR: "a character device",
        stat.S_ISBLK: "a block device",
    }
    for test, kind in kinds.items():
        if test(mode):
            return f"{path} is {kind}, not a regular file"
    return None


def load_layout(path: str | Path) -> Layout:
    """Read and validate a layout file.

    Raises:
        FileNotFoundError: no such file.
        LayoutError: not a regular file (a FIFO, a folder, a link to nothing), not UTF-8 text
            or too large, or see :func:`parse_layout`.
    """
    path = Path(path)
    what = not_a_regular_file(path)
    if what:  # a FIFO would block the read forever; a dangling link would say only "not found"
        raise LayoutError(str(path), what.removeprefix(f"{path} "))
    with path.open("rb") as f:
        data = f.read(MAX_LAYOUT_BYTES + 1)
    if len(data) > MAX_LAYOUT_BYTES:
        raise LayoutError(
            str(path), f"{len(data):,}+ bytes is no layout (at most {MAX_LAYOUT_BYTES:,})"
        )
    try:
        text = data.decode("utf-8-sig")  # a BOM is not a cell
    except UnicodeDecodeError as err:
        raise LayoutError(
            str(path),
            f"not a text layout: byte 0x{data[err.start]:02x} at offset {err.start} is not UTF-8",
        ) from None
    return parse_layout(text, str(path))


def shortest_path(grid: NDArray[np.int8], start: tuple[int, int]) -> int | None:
    """Fewest moves from ``start`` to any goal without entering a hole, or None if there is none."""
    rows, cols = grid.shape
    seen = np.zeros(grid.shape, dtype=bool)
    seen[start] = True
    queue = deque([(start, 0)])
    while queue:
        (r, c), d = queue.popleft()
        if grid[r, c] == GOAL:
            return d
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < rows and 0 <= nc < cols and not seen[nr, nc]:
                seen[nr, nc] = True
                if grid[nr, nc] in (FIELD, GOAL):
                    queue.append(((nr, nc), d + 1))
    return None


def goal_distances(grid: NDArray[np.int8]) -> NDArray[np.int64]:
    """(rows, cols) fewest moves from each cell to any goal without entering a hole; −1 where
    there is none (walls, holes, cut-off cells); 0 on goals.

    One breadth-first search from all goals at once answers every start: O(cells), where a
    :func:`shortest_path` from each free cell is O(cells²). Moves are symmetric, so a cell's
    distance from the goals is its distance to them; a path never needs to cross a goal (the
    episode ends there), so the search grows only through Field cells. For every Field cell it
    equals ``shortest_path(grid, cell)`` (tested).
    """
    rows, cols = grid.shape
    flat = grid.ravel()
    dist = np.full(rows * cols, -1, dtype=np.int64)
    goals = np.flatnonzero(flat == GOAL)
    dist[goals] = 0
    passable = (flat == FIELD).tolist()
    out = dist.tolist()  # Python lists: item access on arrays costs more than the search
    queue = deque(goals.tolist())
    while queue:
        i = queue.popleft()
        r, c = divmod(i, cols)
        d = out[i] + 1
        for j, inside in (
            (i - cols, r > 0),
            (i + cols, r < rows - 1),
            (i - 1, c > 0),
            (i + 1, c < cols - 1),
        ):
            if inside and passable[j] and out[j] < 0:
                out[j] = d
                queue.append(j)
    return np.array(out, dtype=np.int64).reshape(rows, cols)


def optimal_return(layout: Layout) -> int:
    """The best undiscounted return of the first agent alone: 50 − shortest path to a goal."""
    steps = int(layout.distances[int(layout.starts[0, 0]), int(layout.starts[0, 1])])
    assert steps >= 0, "validated layouts always reach a goal"
    return GOAL_REWARD + STEP_REWARD * steps


def free_cells(grid: NDArray[np.int8]) -> NDArray[np.int64]:
    """(k, 2) Field cells in reading order: where an agent may start."""
    return np.argwhere(grid == FIELD)


def extra_starts(layout: Layout, n_agents: int) -> NDArray[np.int64]:
    """Start cells for ``n_agents``: the drawn ones first, then free cells of column 1, 2, ….

    Raises:
        ValueError: more agents than free cells that can reach a goal.
    """
    starts = [tuple(int(v) for v in s) for s in layout.starts[:n_agents]]
    taken = set(starts)
    grid, dist = layout.grid, layout.distances
    for c in range(1, grid.shape[1] - 1):
        if len(starts) >= n_agents:
            break
        for r in range(1, grid.shape[0] - 1):
            if len(starts) >= n_agents:
                break
            if grid[r, c] == FIELD and (r, c) not in taken and dist[r, c] > 0:
                starts.append((r, c))
                taken.add((r, c))
    if len(starts) < n_agents:
        raise ValueError(
            f"n_agents={n_agents}: layout {layout.name!r} has room for at most {len(starts)} agents"
        )
    return np.array(sorted(starts), dtype=np.int64)
