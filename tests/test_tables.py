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


@pytest.mark.parametrize("width", [80, 60, 40])
def test_a_wide_table_folds_other_columns_before_the_names(width):
    lines = format_table(COLUMNS, ROWS, width=width).splitlines()
    assert max(len(line) for line in lines) <= width
    assert lines[2].startswith("HoleyGridShift2_2a ")  # the name stays whole
    folded = "".join(line[len("HoleyGridShift2_2a") :] for line in lines[2:-1])
    assert "HoleyGridTarget_2a" in folded.replace(" ", "")


def test_a_table_narrower_than_its_names_folds_them_too():
    lines = format_table(("name", "x"), [("HoleyGridShift2_2a", "1")], width=12).splitlines()
    assert max(len(line) for line in lines) <= 12
    assert "".join(line.split()[0] for line in lines[2:]) == "HoleyGridShift2_2a"


def test_rows_must_have_a_cell_per_column():
    with pytest.raises(ValueError, match=r"every row needs 3 cells"):
        format_table(COLUMNS, [("a", "b")])
