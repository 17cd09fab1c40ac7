"""crop_marl.tables: plain-text tables that fold long cells to fit the terminal."""

from __future__ import annotations

import pytest

from crop_marl.tables import format_table

COLUMNS = ("name", "evaluated on", "return")
ROWS = [
    ("HoleyGridShift2_2a", "HoleyGridShift_2a, HoleyGridShift2_2a, HoleyGridTarget_2a", -52.0),
    ("Maze7", "Mazes7", 42),
]


def test_a_table_that_fits_is_one_line_a_row():
    text = format_table(COLUMNS, ROWS, "title", width=200, right=("return",))
    lines = text.splitlines()
    assert lines[0] == "title" and len(lines) == 5  # title, header, rule, two rows
    assert lines[3].startswith("HoleyGridShift2_2a  HoleyGridShift_2a, ") and lines[3].endswith(
        "-52.0"
    )
    assert lines[4].endswith("   42")  # right-aligned under "return"


@pytest.mark.parametrize("width", [80, 60, 48])
def test_a_wide_table_folds_between_words_and_keeps_the_names(width):
    lines = format_table(COLUMNS, ROWS, width=width).splitlines()
    assert max(len(line) for line in lines) <= width
    assert lines[2].startswith("HoleyGridShift2_2a ")  # the name stays whole
    words = {w for line in lines for w in line.split()}
    assert {"HoleyGridShift_2a,", "HoleyGridShift2_2a,", "HoleyGridTarget_2a", "-52.0"} <= words


NUMBERS = ("name", "paper", "optimal", "evaluated on")
NUMBER_ROWS = [("Mazes7", "100 random Maze-7", "39.36", "Maze7"), ("Maze7", "Maze-7", 42, "")]


@pytest.mark.parametrize("width", [12, 20, 30, 40, 60, 100])
def test_a_number_or_a_name_is_never_cut(width):
    text = format_table(NUMBERS, NUMBER_ROWS, width=width)
    words = text.split()
    assert "39.36" in words and "Mazes7" in words and "Maze-7" in words


def test_too_narrow_for_the_words_becomes_records():
    text = format_table(COLUMNS, ROWS, "title", width=40)
    assert text.splitlines() == [
        "title",
        "HoleyGridShift2_2a",
        "  evaluated on: HoleyGridShift_2a,",
        "    HoleyGridShift2_2a,",
        "    HoleyGridTarget_2a",
        "  return: -52.0",
        "Maze7",
        "  evaluated on: Mazes7",
        "  return: 42",
    ]


def test_a_table_narrower_than_its_names_keeps_them_whole():
    lines = format_table(("name", "x"), [("HoleyGridShift2_2a", "1")], width=12).splitlines()
    assert lines == ["HoleyGridShift2_2a", "  x: 1"]


def test_rows_must_have_a_cell_per_column():
    with pytest.raises(ValueError, match=r"every row needs 3 cells"):
        format_table(COLUMNS, [("a", "b")])
