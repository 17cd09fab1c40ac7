"""Plain-text tables for the command line that fold long cells instead of cutting them.

No dependency beyond the standard library, so ``crop-marl envs`` works on the bare environment
install. A table wider than the terminal gives its widest columns less room and wraps their cells
onto more lines: between words first, inside words only where that is not enough, and the first
column (the rows' names) last, so names stay whole wherever the terminal allows it.
"""

from __future__ import annotations

import shutil
import textwrap
from collections.abc import Sequence

GAP = "  "
MIN_WIDTH = 4
"""No column is squeezed below this many characters; the terminal wraps what is still too wide."""


def _widths(cells: list[list[str]], width: int) -> list[int]:
    """Column widths that fit ``width``: first every column down to its longest word (cells then
    fold between words), then the other columns below that, and the first (the rows' names) last."""
    n = len(cells[0])
    widths = [max(len(row[k]) for row in cells) for k in range(n)]
    words = [max(len(w) for row in cells for w in row[k].split() or [""]) for k in range(n)]
    room = width - len(GAP) * (n - 1)
    for floors, columns in (
        (words, range(n)),
        ([MIN_WIDTH] * n, range(1, n)),
        ([MIN_WIDTH] * n, range(n)),
    ):
        while sum(widths) > room:
            k = max(columns, key=lambda j: widths[j] - floors[j])
            if widths[k] <= floors[k]:
                break
            widths[k] -= 1
    return widths


def _fold(text: str, width: int) -> list[str]:
    if len(text) <= width:
        return [text]
    return textwrap.wrap(text, width) or [""]


def format_table(
    columns: Sequence[str],
    rows: Sequence[Sequence[object]],
    title: str | None = None,
    width: int | None = None,
    right: Sequence[str] = (),
) -> str:
    """The table as text, at most ``width`` characters wide where the columns allow.

    Args:
        columns: header of each column.
        rows: the cells, one sequence per row (``str()`` of each).
        title: a line above the table.
        width: characters available; default the terminal's width.
        right: names of the columns aligned right (numbers).
    """
    if width is None:
        width = shutil.get_terminal_size((100, 24)).columns
    cells = [list(columns)] + [[str(v) for v in row] for row in rows]
    if any(len(row) != len(columns) for row in cells):
        raise ValueError(f"every row needs {len(columns)} cells, one per column {list(columns)}")
    widths = _widths(cells, width)
    lines = [title] if title else []
    for n, row in enumerate(cells):
        folded = [_fold(text, w) for text, w in zip(row, widths, strict=True)]
        for i in range(max(len(f) for f in folded)):
            parts = []
            for k, (f, w) in enumerate(zip(folded, widths, strict=True)):
                text = f[i] if i < len(f) else ""
                parts.append(text.rjust(w) if columns[k] in right and n else text.ljust(w))
            lines.append(GAP.join(parts).rstrip())
        if n == 0:
            lines.append(GAP.join("-" * w for w in widths))
    return "\n".join(lines)
