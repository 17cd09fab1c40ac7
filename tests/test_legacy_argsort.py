"""numpy ≤ 1.24's argsort replayed, and the paper code's Object tie order built on it.

The expected orders were recorded by numpy 1.24.4 itself (tests/data/make_legacy_argsort_cases.py),
so these tests hold whatever numpy runs them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from crop_marl.gridworld.crop import HOLEY_OBJECTS, Object, object_offsets
from crop_marl.gridworld.grid import AGENT, parse_layout
from crop_marl.gridworld.legacy_argsort import _heap_sort, legacy_argsort

CASES = json.loads((Path(__file__).parent / "data" / "legacy_argsort_cases.json").read_text())


def test_cases_were_recorded_by_an_old_numpy() -> None:
    major, minor = (int(p) for p in CASES["numpy"].split(".")[:2])
    assert (major, minor) <= (1, 24)
    assert len(CASES["arrays"]) == 150 and len(CASES["object"]) == 26


@pytest.mark.parametrize("case", CASES["arrays"], ids=lambda c: f"n{len(c['values'])}")
def test_legacy_argsort_is_numpy_1_24s_order(case: dict) -> None:
    assert legacy_argsort(case["values"]) == case["argsort"]


def test_heap_sort_fallback_is_numpy_1_24s_heapsort() -> None:
    # introsort falls back to it only on adversarial inputs, so it is checked on its own
    for case in CASES["arrays"]:
        idx = list(range(len(case["values"])))
        if idx:
            _heap_sort(case["values"], idx, 0, len(idx) - 1)
        assert idx == case["heapsort"]


def test_the_recorded_orders_differ_from_a_stable_sort() -> None:
    """Without ties broken out of order the cases would not test the tie rule at all."""
    stable = [np.argsort(c["values"], kind="stable").tolist() for c in CASES["arrays"]]
    unstable = [c for c, s in zip(CASES["arrays"], stable, strict=True) if c["argsort"] != s]
    assert len(unstable) > 50


@given(st.lists(st.integers(-5, 5), max_size=80))
def test_legacy_argsort_sorts(values: list[int]) -> None:
    order = legacy_argsort(values)
    assert sorted(order) == list(range(len(values)))
    assert [values[i] for i in order] == sorted(values)


@pytest.mark.parametrize("eta", [1, 2])
@pytest.mark.parametrize(
    "case", CASES["object"], ids=lambda c: f"{c['env']}-{c['layout'].count(chr(10))}"
)
def test_authors_ties_give_the_paper_codes_object_observation(case: dict, eta: int) -> None:
    grid = parse_layout(case["layout"]).grid
    recorded = case["observations" if eta == 1 else "observations_eta2"]
    for (r, c), theirs in zip(case["positions"], recorded, strict=True):
        canvas = grid.copy()
        canvas[r, c] = AGENT
        ours = object_offsets(canvas, HOLEY_OBJECTS, eta, (r, c), "authors")
        # their offsets are agent - cell, ours cell - agent
        assert ours.tolist() == (-np.array(theirs)).tolist(), (case["env"], (r, c))


def test_authors_ties_differ_from_reading_order_in_the_mazes() -> None:
    differ = total = 0
    for case in CASES["object"]:
        grid = parse_layout(case["layout"]).grid
        for r, c in case["positions"]:
            canvas = grid.copy()
            canvas[r, c] = AGENT
            total += 1
            a = object_offsets(canvas, HOLEY_OBJECTS, 1, (r, c), "authors")
            b = object_offsets(canvas, HOLEY_OBJECTS, 1, (r, c), "reading")
            differ += not np.array_equal(a, b)
    assert 0.2 < differ / total < 0.9  # about half the states, as the issue measured


def test_authors_ties_through_the_observation_type() -> None:
    case = CASES["object"][3]  # Maze7
    obs = Object(ties="authors").for_env(frozenset({0, 1, 3}))
    assert obs.describe() == "object(eta=1,objects=wall/field/goal,ties=authors)"
    grid = parse_layout(case["layout"]).grid
    (r, c), theirs = case["positions"][5], case["observations"][5]
    canvas = grid.copy()
    canvas[r, c] = AGENT
    out = obs.observe(canvas, (r, c), None)
    assert out.tolist() == (-np.array(theirs[:3])).tolist()
    out[0] = 9  # a fresh array each call: the cached one stays intact
    assert obs.observe(canvas, (r, c), None).tolist() == (-np.array(theirs[:3])).tolist()
    # eta > 1: the nearest first, repeated when a type has fewer cells
    two = object_offsets(canvas, (3,), 2, (r, c), "authors")
    assert two[0].tolist() == two[1].tolist() == (-np.array(theirs[2])).tolist()


def test_authors_repeat_a_short_list_before_sorting_as_the_paper_code() -> None:
    """With fewer cells than eta the paper's code sorts the list repeated eta times, so the nearest
    cell fills every row; reading order instead cycles through the cells, nearest first."""
    grid = np.full((7, 7), 1, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = 0
    grid[3, 3] = AGENT
    grid[2, 3] = grid[3, 5] = 3  # goals at distance 1 and 2
    authors = object_offsets(grid, (3,), 3, (3, 3), "authors")
    assert authors.tolist() == [[-1, 0]] * 3
    assert object_offsets(grid, (3,), 3, (3, 3), "reading").tolist() == [[-1, 0], [0, 2], [-1, 0]]
