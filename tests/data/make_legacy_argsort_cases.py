"""Record numpy ≤ 1.24's argsort order, and the paper code's Object observation, as test cases.

Run it once under an old numpy; the tests then check ``crop_marl.gridworld.legacy_argsort`` and
``Object(ties="authors")`` against what that numpy really did, on any numpy::

    python -m venv /tmp/np124 && /tmp/np124/bin/pip install numpy==1.24.4 gymnasium pettingzoo
    PYTHONPATH=. /tmp/np124/bin/python tests/data/make_legacy_argsort_cases.py

Writes ``tests/data/legacy_argsort_cases.json``:

- ``arrays``: random integer arrays (many ties, some sorted or reversed) with
  ``np.argsort(values)`` and ``np.argsort(values, kind="heapsort")``;
- ``object``: for every layout named, every cell an agent can stand on, the paper code's Object
  observation at η = 1 and η = 2, computed as that code does it (facts from its public
  repository): for each of Wall, Field, Goal, Hole in turn, that type's cells in ``np.where``
  (reading) order, repeated η times when there are fewer than η, offsets ``agent − cell``, the
  first η after ``np.argsort`` of their squared lengths; (0, 0) rows for a type the map lacks.
  The agent's own cell shows the agent code, as on the paper code's board.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crop_marl.gridworld.grid import AGENT, FIELD, GOAL, HOLE, WALL
from crop_marl.gridworld.registry import get_spec

OUT = Path(__file__).with_name("legacy_argsort_cases.json")
LAYOUTS = {  # env name → how many of its (distinct, first-drawn) layouts to record
    "HoleyGrid": 1,
    "HoleyGridShift": 1,
    "HoleyGridTarget": 1,
    "Maze7": 1,
    "Maze11": 1,
    "Mazes7": 13,
    "Mazes11": 8,
}


def authors_object(board: np.ndarray, eta: int = 1) -> list[list[int]]:
    agent = np.argwhere(board == AGENT)[0]
    rows = []
    for code in (WALL, FIELD, GOAL, HOLE):
        cells = np.argwhere(board == code)  # reading order, as np.where
        if len(cells) == 0:
            rows += [[0, 0]] * eta
            continue
        if len(cells) < eta:
            cells = np.concatenate([cells] * eta)
        d = agent - cells
        rows += d[np.argsort(np.sum(d**2, axis=1))][:eta].tolist()
    return rows


def random_arrays(n: int = 150) -> list[dict]:
    rng = np.random.RandomState(2024)
    cases = []
    for k in range(n):
        size = int(rng.randint(1, 160))
        values = rng.randint(0, int(rng.choice([2, 3, 6, 20, 1000])), size)
        if k % 5 == 1:
            values = np.sort(values)
        elif k % 5 == 2:
            values = np.sort(values)[::-1].copy()
        cases.append(
            {
                "values": values.tolist(),
                "argsort": np.argsort(values).tolist(),
                "heapsort": np.argsort(values, kind="heapsort").tolist(),
            }
        )
    return cases


def object_cases() -> list[dict]:
    cases = []
    for name, count in LAYOUTS.items():
        seen = []
        for layout in get_spec(name).layouts:
            if layout in seen:
                continue
            seen.append(layout)
            positions = np.argwhere(layout.grid == FIELD)
            observations, observations_eta2 = [], []
            for r, c in positions:
                board = layout.grid.copy()
                board[r, c] = AGENT
                observations.append(authors_object(board))
                observations_eta2.append(authors_object(board, eta=2))
            cases.append(
                {
                    "env": name,
                    "layout": layout.to_text(),
                    "positions": positions.tolist(),
                    "observations": observations,
                    "observations_eta2": observations_eta2,
                }
            )
            if len(seen) == count:
                break
    return cases


def main() -> None:
    major, minor = (int(p) for p in np.__version__.split(".")[:2])
    if (major, minor) > (1, 24):
        raise SystemExit(f"run this under numpy <= 1.24 (its introsort), not {np.__version__}")
    cases = {"numpy": np.__version__, "arrays": random_arrays(), "object": object_cases()}
    OUT.write_text(json.dumps(cases, separators=(",", ":")) + "\n")
    print(f"wrote {OUT} ({OUT.stat().st_size:,} bytes) with numpy {np.__version__}")


if __name__ == "__main__":
    main()
