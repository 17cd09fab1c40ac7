"""Pictures of the grid: text, RGB arrays, observation coverage (paper's Figure 1), mosaics.

Arrays only: writing them as PNG files (with matplotlib) is ``crop-marl render``'s job.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .crop import Action, Object, Radius
from .engine import GridWorld
from .grid import CHARS, FIELD, GOAL, HOLE, WALL, Layout
from .observation_type import ObservationType
from .observations import Composed

TILE = 24
CELL_COLOURS = {
    WALL: (80, 80, 90),
    FIELD: (242, 242, 238),
    GOAL: (46, 160, 67),
    HOLE: (200, 50, 45),
}
AGENT_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (148, 103, 189),
    (23, 190, 207),
    (227, 119, 194),
    (188, 189, 34),
    (140, 86, 75),
    (127, 127, 127),
]
_PALETTE = np.zeros((6, 3), dtype=np.uint8)
for _code, _colour in CELL_COLOURS.items():
    _PALETTE[_code] = _colour

# Digits 0-9 as 3x5 bitmaps (rows top to bottom, "1" lit): agent ids drawn without a font library.
_DIGITS = np.array(
    [
        [[int(ch) for ch in row] for row in glyph.split()]
        for glyph in (
            "111 101 101 101 111",
            "010 110 010 010 111",
            "111 001 111 100 111",
            "111 001 111 001 111",
            "101 101 111 001 001",
            "111 100 111 001 111",
            "111 100 111 101 111",
            "111 001 010 010 010",
            "111 101 111 101 111",
            "111 101 111 001 111",
        )
    ],
    dtype=bool,
)
ID_COLOUR = (255, 255, 255)


def ansi(world: GridWorld) -> str:
    """The map as text: ``#`` wall, ``H`` hole, ``G`` goal, agents as their index (``A`` alone)."""
    rows = [[CHARS[int(v)] for v in row] for row in world.base]
    for i, (r, c) in enumerate(world.positions):
        if world.alive[i]:
            rows[r][c] = "A" if world.n_agents == 1 else str(i % 10)
    return "\n".join("".join(row) for row in rows) + "\n"


def _tiles(grid: NDArray[np.int8], tile: int) -> NDArray[np.uint8]:
    img = _PALETTE[grid].repeat(tile, axis=0).repeat(tile, axis=1)
    if tile >= 4:  # faint grid lines
        img[::tile, :] = img[::tile, :] * 0.85
        img[:, ::tile] = img[:, ::tile] * 0.85
    return img


def _draw_agent(
    img: NDArray[np.uint8], cell: tuple[int, int], i: int, tile: int, label: bool = False
) -> None:
    r, c = cell
    m = max(2, tile // 5)
    img[r * tile + m : (r + 1) * tile - m, c * tile + m : (c + 1) * tile - m] = AGENT_COLOURS[
        i % len(AGENT_COLOURS)
    ]
    if label:
        _draw_number(img, i, r * tile + tile // 2, c * tile + tile // 2, tile - 2 * m)


def _draw_number(img: NDArray[np.uint8], n: int, row: int, col: int, room: int) -> None:
    """Draw ``n`` centred on (row, col) in pixels, as large as fits in ``room`` pixels (none if
    even one pixel a stroke does not fit)."""
    digits = [int(d) for d in str(n)]
    width = 4 * len(digits) - 1  # 3 columns a digit, 1 between
    scale = min(room // width, room // 5)
    if scale < 1:
        return
    glyphs = np.zeros((5, width), dtype=bool)
    for k, d in enumerate(digits):
        glyphs[:, 4 * k : 4 * k + 3] = _DIGITS[d]
    mask = glyphs.repeat(scale, 0).repeat(scale, 1)
    top, left = row - mask.shape[0] // 2, col - mask.shape[1] // 2
    img[top : top + mask.shape[0], left : left + mask.shape[1]][mask] = ID_COLOUR


def layout_rgb(layout: Layout, tile: int = TILE, starts: bool = True) -> NDArray[np.uint8]:
    """(rows·tile, cols·tile, 3) uint8 picture of a layout, its start cells as agents."""
    img = _tiles(layout.grid, tile)
    if starts:
        for i, (r, c) in enumerate(layout.starts):
            _draw_agent(img, (int(r), int(c)), i, tile)
    return img


def frame(
    base: NDArray[np.int8],
    positions: Sequence[tuple[int, int]],
    alive: Sequence[bool],
    tile: int = TILE,
) -> NDArray[np.uint8]:
    """(rows·tile, cols·tile, 3) uint8 picture of a state: the static grid ``base`` and the agents
    on the grid, each in its own colour, with its index drawn when there are several."""
    img = _tiles(base, tile)
    label = len(positions) > 1
    for i, cell in enumerate(positions):
        if alive[i]:
            _draw_agent(img, cell, i, tile, label)
    return img


def rgb_array(world: GridWorld, tile: int = TILE) -> NDArray[np.uint8]:
    """(rows·tile, cols·tile, 3) uint8 picture of the current state (see :func:`frame`)."""
    return frame(world.base, world.positions, world.alive, tile)


def coverage(
    obs_type: ObservationType, full_obs: NDArray[np.int8], pos: tuple[int, int]
) -> NDArray[np.bool_]:
    """(rows, cols) True where the observation of the agent at ``pos`` reads the grid."""
    rows, cols = full_obs.shape
    mask = np.zeros((rows, cols), dtype=bool)
    r, c = pos
    if isinstance(obs_type, Composed):
        for part in obs_type.parts:
            mask |= coverage(part, full_obs, pos)
    elif isinstance(obs_type, Radius):
        pr, pc = obs_type.rho
        mask[max(r - pr, 0) : r + pr + 1, max(c - pc, 0) : c + pc + 1] = True
    elif isinstance(obs_type, Action):
        for dr, dc in obs_type.moves:
            if 0 <= r + dr < rows and 0 <= c + dc < cols:
                mask[r + dr, c + dc] = True
    elif isinstance(obs_type, Object):
        offsets = obs_type.observe(full_obs, pos, None)
        present = set(int(v) for v in np.unique(full_obs))
        for k, (dr, dc) in enumerate(offsets):
            if obs_type.types[k // obs_type.eta] in present:
                mask[r + dr, c + dc] = True
    else:  # Full and RAD read everything
        mask[:] = True
    return mask


def coverage_rgb(
    world: GridWorld, obs_type: ObservationType, tile: int = TILE
) -> NDArray[np.uint8]:
    """The state with each agent's observed cells tinted in that agent's colour."""
    img = rgb_array(world, tile).astype(np.float32)
    for i in range(world.n_agents):
        if not world.alive[i]:
            continue
        view = world.view(i)
        mask = coverage(obs_type, view, world.positions[i])
        world.unview(i)
        tint = np.array(AGENT_COLOURS[i % len(AGENT_COLOURS)], dtype=np.float32)
        big = mask.repeat(tile, 0).repeat(tile, 1)
        img[big] = 0.55 * img[big] + 0.45 * tint
        # outline the observed area
        edge = big & ~(
            np.roll(big, 1, 0) & np.roll(big, -1, 0) & np.roll(big, 1, 1) & np.roll(big, -1, 1)
        )
        img[edge] = tint * 0.6
    return img.astype(np.uint8)


def mosaic(
    images: Sequence[NDArray[np.uint8]], columns: int = 5, gap: int = 6
) -> NDArray[np.uint8]:
    """Equal-sized images side by side in rows of ``columns``, on white."""
    h, w, _ = images[0].shape
    n_rows = -(-len(images) // columns)
    n_cols = min(columns, len(images))
    out = np.full((n_rows * (h + gap) - gap, n_cols * (w + gap) - gap, 3), 255, dtype=np.uint8)
    for k, img in enumerate(images):
        r, c = divmod(k, columns)
        out[r * (h + gap) : r * (h + gap) + h, c * (w + gap) : c * (w + gap) + w] = img
    return out
