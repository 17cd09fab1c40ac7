"""Shared helpers for the environment-suite tests: the paper's layouts as docs/rules.md draws them,
custom layouts as specs, and an independent shortest-path walker."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from crop_marl.gridworld.grid import parse_layout
from crop_marl.gridworld.registry import EnvSpec


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    """Torch at one thread, as runs use it: faster for these small networks, and reproducible."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# The maps exactly as docs/rules.md draws them (rows top to bottom).
PAPER_LAYOUTS: dict[str, list[str]] = {
    "HoleyGrid": [
        "#########",
        "#A HHH G#",
        "#       #",
        "#       #",
        "#       #",
        "#  HHH  #",
        "#########",
    ],
    "HoleyGridShift": [
        "#########",
        "#A HHH G#",
        "#  HHH  #",
        "#       #",
        "#       #",
        "#       #",
        "#########",
    ],
    "HoleyGridShift2": [
        "#########",
        "#A     G#",
        "#       #",
        "#       #",
        "#  HHH  #",
        "#  HHH  #",
        "#########",
    ],
    "HoleyGridTarget": [
        "#########",
        "#A HHH  #",
        "#       #",
        "#       #",
        "#       #",
        "#  HHH G#",
        "#########",
    ],
    "Maze7": ["#######", "#    G#", "# ### #", "# #   #", "### # #", "#A  # #", "#######"],
    "Maze9": [
        "#########",
        "#      G#",
        "# ##### #",
        "# #     #",
        "# # ### #",
        "# #   # #",
        "##### # #",
        "#A    # #",
        "#########",
    ],
    "Maze11": [
        "###########",
        "#        G#",
        "# ##### ###",
        "#     #   #",
        "##### ### #",
        "#     #   #",
        "# ##### # #",
        "# #     # #",
        "### ##### #",
        "#A  #     #",
        "###########",
    ],
    "Maze13": [
        "#############",
        "#     #    G#",
        "# ##### # # #",
        "# #     # # #",
        "# # ##### # #",
        "#   #   # # #",
        "# ### # # ###",
        "# #   # #   #",
        "# # ### ### #",
        "# #   #     #",
        "##### ##### #",
        "#A    #     #",
        "#############",
    ],
    "Maze15": [
        "###############",
        "#     #      G#",
        "# ### # ##### #",
        "#   # # #     #",
        "### # # # ### #",
        "# # # # # #   #",
        "# # # # # ### #",
        "#   #   #   # #",
        "########### ###",
        "#         #   #",
        "# ####### ### #",
        "#   #   #   # #",
        "### # ##### # #",
        "#A  #         #",
        "###############",
    ],
}

# docs/rules.md's optimal returns (50 - shortest path) of the named layouts.
OPTIMAL_RETURNS: dict[str, int] = {
    "HoleyGrid": 42,
    "HoleyGridShift": 40,
    "HoleyGridShift2": 44,
    "HoleyGridTarget": 40,
    "Maze7": 42,
    "Maze9": 34,
    "Maze11": 30,
    "Maze13": 14,
    "Maze15": 6,
}

# A small open room for collision tests: rows 1-3, cols 1-5 free, goal at (3, 5).
ROOM = "\n".join(["#######", "#A    #", "#     #", "#    G#", "#######"])

DELTAS = {(-1, 0): 0, (0, 1): 1, (1, 0): 2, (0, -1): 3}


def spec_from_text(text: str, name: str = "custom", max_steps: int = 100) -> EnvSpec:
    """A one-layout EnvSpec built from map text (validated by parse_layout)."""
    return EnvSpec(name, (parse_layout(text, name),), max_steps=max_steps)


def bfs_actions(grid: np.ndarray, start: tuple[int, int]) -> list[int]:
    """A shortest action sequence from ``start`` to a goal (code 3) avoiding walls (0) and
    holes (4), found by this test suite's own BFS (not the library's)."""
    rows, cols = grid.shape
    parent: dict[tuple[int, int], tuple[tuple[int, int], int] | None] = {start: None}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if grid[cell] == 3:
            actions = []
            while parent[cell] is not None:
                cell, a = parent[cell]  # type: ignore[misc]
                actions.append(a)
            return actions[::-1]
        for (dr, dc), a in DELTAS.items():
            nxt = (cell[0] + dr, cell[1] + dc)
            inside = 0 <= nxt[0] < rows and 0 <= nxt[1] < cols
            if inside and nxt not in parent and grid[nxt] in (1, 3):
                parent[nxt] = (cell, a)
                queue.append(nxt)
    raise AssertionError(f"no path from {start}")


@pytest.fixture
def room_spec() -> EnvSpec:
    return spec_from_text(ROOM, "room")


PAPER_A2C = {
    "learning_rate": {"schedule": "linear", "start": 5e-4, "end": 0.0},
    "ent_coef": {"schedule": "linear", "start": 0.1, "end": 0.001, "steps": 495_000},
    "vf_coef": 0.25,
    "max_grad_norm": 40,
    "rms_prop_eps": 0.1,
}
"""The paper's FO-A2C hyperparameters, as examples/specs/paper.toml gives them."""
