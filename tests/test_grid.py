"""crop_marl.gridworld.grid: cell codes, actions, layout parsing and validation, shortest paths."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import OPTIMAL_RETURNS, PAPER_LAYOUTS

import crop_marl
from crop_marl.gridworld import grid
from crop_marl.gridworld.grid import (
    LayoutError,
    extra_starts,
    free_cells,
    goal_distances,
    load_layout,
    optimal_return,
    parse_layout,
    shortest_path,
)
from crop_marl.gridworld.registry import get_spec

HOLEY = "\n".join(PAPER_LAYOUTS["HoleyGrid"])
ROOT = Path(__file__).resolve().parents[1]


def test_cell_codes_and_actions_match_the_rules_table():
    codes = (grid.WALL, grid.FIELD, grid.AGENT, grid.GOAL, grid.HOLE, grid.OTHER)
    assert codes == (0, 1, 2, 3, 4, 5)
    np.testing.assert_array_equal(grid.ACTIONS, [(-1, 0), (0, 1), (1, 0), (0, -1)])
    assert grid.ACTION_NAMES == ("up", "right", "down", "left")
    assert (grid.STEP_REWARD, grid.GOAL_REWARD, grid.HOLE_REWARD) == (-1, 50, -50)


def test_parse_decodes_holey_grid_into_codes_and_starts():
    layout = parse_layout(HOLEY)
    expected = np.array(
        [
            [0, 0, 0, 0, 0, 0, 0, 0, 0],
            [0, 1, 1, 4, 4, 4, 1, 3, 0],
            [0, 1, 1, 1, 1, 1, 1, 1, 0],
            [0, 1, 1, 1, 1, 1, 1, 1, 0],
            [0, 1, 1, 1, 1, 1, 1, 1, 0],
            [0, 1, 1, 4, 4, 4, 1, 1, 0],
            [0, 0, 0, 0, 0, 0, 0, 0, 0],
        ],
        dtype=np.int8,
    )
    np.testing.assert_array_equal(layout.grid, expected)
    assert layout.grid.dtype == np.int8
    np.testing.assert_array_equal(layout.starts, [[1, 1]])
    assert layout.shape == (7, 9)
    assert layout.features == frozenset({0, 1, 3, 4})
    # the decoded arrays are read-only: a layout is shared by every env copy
    with pytest.raises(ValueError):
        layout.grid[1, 1] = 0


def test_dot_is_field_and_trailing_blank_lines_are_ignored():
    a = parse_layout("#####\n#A.G#\n#####\n\n\n")
    b = parse_layout("#####\n#A G#\n#####")
    assert a == b
    np.testing.assert_array_equal(a.grid[1], [0, 1, 1, 3, 0])


def test_to_text_round_trips_and_several_agents_are_in_reading_order():
    text = "#######\n#  A G#\n#A   A#\n#######"
    layout = parse_layout(text)
    assert layout.to_text() == text
    np.testing.assert_array_equal(layout.starts, [[1, 3], [2, 1], [2, 5]])
    assert layout.to_text(agents=False) == text.replace("A", " ")


def test_layout_equality_ignores_starts_and_hashes_by_grid():
    a = parse_layout(HOLEY)
    b = a.with_starts([[2, 1]])
    assert a == b and hash(a) == hash(b)
    np.testing.assert_array_equal(b.starts, [[2, 1]])
    c = parse_layout(HOLEY.replace("#  HHH  #", "#  HH   #"))
    assert a != c
    assert len({a, b, c}) == 2


@pytest.mark.parametrize("name", list(OPTIMAL_RETURNS))
def test_optimal_return_of_every_named_layout(name):
    layout = parse_layout("\n".join(PAPER_LAYOUTS[name]), name)
    assert optimal_return(layout) == OPTIMAL_RETURNS[name]
    assert optimal_return(get_spec(name).layouts[0]) == OPTIMAL_RETURNS[name]
    # paper's alias names of the holey layouts share the same numbers
    if name == "HoleyGrid":
        assert get_spec(name).threshold == 40


def test_shortest_path_avoids_holes_and_reports_unreachable():
    layout = parse_layout("#######\n#A H G#\n#     #\n#######")
    # around the hole: down, right x4, up = 6; straight through the hole would be 4
    assert shortest_path(layout.grid, (1, 1)) == 6
    walled = np.array(parse_layout("#####\n#A G#\n#####").grid)
    walled[1, 2] = grid.HOLE
    assert shortest_path(walled, (1, 1)) is None
    assert shortest_path(layout.grid, (1, 5)) == 0


@pytest.mark.parametrize("seed", range(20))
def test_one_search_from_the_goals_equals_a_search_from_every_cell(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(rng.integers(3, 14, size=2))
    # walls, fields, holes and a few goals anywhere (borders included: no layout rules here)
    kinds = [grid.WALL, grid.FIELD, grid.HOLE, grid.GOAL]
    codes = rng.choice(kinds, p=[0.2, 0.6, 0.15, 0.05], size=shape).astype(np.int8)
    dist = goal_distances(codes)
    assert dist.shape == codes.shape
    for r, c in np.argwhere(codes == grid.FIELD):
        expected = shortest_path(codes, (int(r), int(c)))
        assert dist[r, c] == (-1 if expected is None else expected), (r, c)
    assert (dist[codes == grid.GOAL] == 0).all()
    assert (dist[(codes == grid.WALL) | (codes == grid.HOLE)] == -1).all()


def test_free_cells_are_field_cells_in_reading_order():
    layout = parse_layout("#####\n#A G#\n# #H#\n#####")
    np.testing.assert_array_equal(free_cells(layout.grid), [[1, 1], [1, 2], [2, 1]])


def test_extra_starts_fill_column_one_then_the_next():
    layout = parse_layout(HOLEY)
    np.testing.assert_array_equal(extra_starts(layout, 1), [[1, 1]])
    np.testing.assert_array_equal(extra_starts(layout, 4), [[1, 1], [2, 1], [3, 1], [4, 1]])
    np.testing.assert_array_equal(
        extra_starts(layout, 7), [[1, 1], [1, 2], [2, 1], [2, 2], [3, 1], [4, 1], [5, 1]]
    )
    # 35 interior cells - 6 holes - 1 goal = 28 possible starts
    assert len(extra_starts(layout, 28)) == 28
    with pytest.raises(ValueError, match=r"n_agents=29.*at most 28"):
        extra_starts(layout, 29)


def test_a_binary_or_huge_layout_file_is_an_error_naming_the_file(tmp_path):
    binary = tmp_path / "map.txt"
    binary.write_bytes(b"#####\n#A\xffG#\n#####\n")
    expected = rf"{re.escape(str(binary))}: not a text layout: byte 0xff at offset 8 is not UTF-8"
    with pytest.raises(LayoutError, match=expected):
        load_layout(binary)
    huge = tmp_path / "huge.txt"
    huge.write_bytes(b"#" * (grid.MAX_LAYOUT_BYTES + 1))
    with pytest.raises(LayoutError, match=rf"{re.escape(str(huge))}: .* is no layout"):
        load_layout(huge)


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize(
    "base", ["HoleyGrid", "HoleyGridShift", "HoleyGridShift2", "HoleyGridTarget"]
)
def test_multi_agent_layout_files_add_starts_on_column_one(base, n):
    single = get_spec(base).layouts[0]
    multi = get_spec(f"{base}_{n}a").layouts[0]
    assert multi == single  # same map
    np.testing.assert_array_equal(multi.starts, extra_starts(single, n))
    assert (multi.starts[:, 1] == 1).all()


@pytest.mark.parametrize("name", list(PAPER_LAYOUTS))
def test_layout_files_match_the_rules(name):
    layout = get_spec(name).layouts[0]
    assert layout.to_text() == "\n".join(PAPER_LAYOUTS[name])


def _maps_drawn_in(markdown: str) -> dict[str, list[str]]:
    """The maps of the page's code blocks, drawn side by side under a line of their names."""
    maps: dict[str, list[str]] = {}
    for block in re.findall(r"```\n(.*?)```", markdown, flags=re.DOTALL):
        header, *rows = block.splitlines()
        for name in re.finditer(r"\S+", header):
            col = name.start()
            width = len(rows[0][col:].split(" ")[0])  # a map's first row is all wall
            body = []
            for row in rows:
                if not row[col : col + width].strip():
                    break
                body.append(row[col : col + width])
            maps[name.group()] = body
    return maps


def test_the_rules_page_draws_the_maps_the_tests_hold():
    page = ROOT / "docs" / "rules.md"
    if not page.is_file():
        pytest.skip("docs/ is not in this copy (an sdist)")
    assert _maps_drawn_in(page.read_text(encoding="utf-8")) == PAPER_LAYOUTS


# ---------------------------------------------------------------- bad layout files, one per class


def _write(tmp_path, text, name="bad.txt"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _raises(path, pattern):
    """load_layout raises a LayoutError whose message starts with the file path."""
    with pytest.raises(LayoutError, match=re.escape(str(path)) + pattern) as info:
        load_layout(path)
    assert isinstance(info.value, ValueError)
    return info.value


def test_not_rectangular_names_the_line(tmp_path):
    path = _write(tmp_path, "#####\n#A G#\n# ##\n#####\n")
    err = _raises(path, r":3: row has 4 characters, the first row has 5")
    assert (err.line, err.column) == (3, None)


def test_open_border_names_line_and_column(tmp_path):
    path = _write(tmp_path, "#####\n#A G \n#####\n")
    err = _raises(path, r":2:5: the border must be wall")
    assert (err.line, err.column) == (2, 5)


def test_unknown_character_names_line_column_and_char(tmp_path):
    path = _write(tmp_path, "#####\n#AxG#\n#####\n")
    _raises(path, r":2:3: unknown character 'x'")


def test_no_agent(tmp_path):
    _raises(_write(tmp_path, "#####\n#  G#\n#####\n"), r": no agent start 'A'")


def test_no_goal(tmp_path):
    _raises(_write(tmp_path, "#####\n#A  #\n#####\n"), r": no goal 'G'")


def test_goal_walled_off_names_the_agent(tmp_path):
    path = _write(tmp_path, "#######\n#A#  G#\n#######\n")
    err = _raises(path, r":2:2: agent cannot reach any goal")
    assert (err.line, err.column) == (2, 2)
    # the second of two agents is the one shut in
    path = _write(tmp_path, "#######\n#A  G #\n#######\n#A#####\n#######\n", "second.txt")
    _raises(path, r":4:2: agent cannot reach any goal")


def test_goal_behind_holes_is_unreachable(tmp_path):
    _raises(_write(tmp_path, "######\n#AHG #\n######\n"), r":2:2: agent cannot reach any goal")


def test_absurdly_large_layout(tmp_path):
    side = grid.MAX_SIDE + 1
    rows = (
        ["#" * side]
        + ["#A" + " " * (side - 4) + "G#"]
        + ["#" + " " * (side - 2) + "#"] * (side - 3)
        + ["#" * side]
    )
    _raises(_write(tmp_path, "\n".join(rows)), rf": layout is {side}x{side}; at most 101x101")
    # the largest allowed side is accepted
    ok = ["#" * 101, "#A" + " " * 97 + "G#", "#" * 101]
    assert load_layout(_write(tmp_path, "\n".join(ok), "ok.txt")).shape == (3, 101)


def test_empty_and_tiny_layouts(tmp_path):
    _raises(_write(tmp_path, "\n\n"), r": the layout is empty")
    _raises(_write(tmp_path, "##\n##\n", "tiny.txt"), r": layout must be at least 3x3")


def test_bad_layout_through_the_env_constructor_names_the_file(tmp_path):
    path = _write(tmp_path, "#####\n#A?G#\n#####\n", "custom_map.txt")
    with pytest.raises(LayoutError, match=re.escape(str(path)) + r":2:3: unknown character '\?'"):
        crop_marl.parallel_env(str(path))


def test_missing_layout_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_layout(tmp_path / "nope.txt")


def test_a_valid_custom_layout_file_makes_an_env(tmp_path):
    path = _write(tmp_path, "######\n#A  G#\n######\n", "corridor.txt")
    env = crop_marl.parallel_env(str(path))
    obs, _ = env.reset(seed=0)
    assert env.core.spec.name == "corridor"
    total = 0.0
    for _ in range(3):
        _, rew, term, _, _ = env.step({"agent_0": 1})
        total += rew["agent_0"]
    assert total == 47 and term["agent_0"]
