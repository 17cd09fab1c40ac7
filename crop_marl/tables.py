"""Plain-text tables for the command line that fold long cells instead of cutting them.

No dependency beyond the standard library, so ``crop-marl envs`` works on the bare environment
install. A table wider than the terminal gives its widest columns less room and wraps their cells
onto more lines, only ever between words: a word (a number such as ``39.36``, a name such as
``HoleyGridShift2_2a``) is never cut. Where even one word per line does not fit, the table turns
into records, one block a row (``column: value`` lines), folded the same way.
"""

from __future__ import annotations

import shutil
import textwrap
from collections.abc import Sequence

GAP = "  "


def _words(text: str) -> list[str]:
    return text.split() or [""]


def _widths(cells: list[list[str]], width: int) -> list[int] | None:
    """Column widths that fit ``width``, each at least its longest word; the widest columns give
    up room first. None where the longest words alone do not fit."""
    n = len(cells[0])
    widths = [max(len(row[k]) for row in cells) for k in range(n)]
    floors = [max(len(w) for row in cells for w in _words(row[k])) for k in range(n)]
    room = width - len(GAP) * (n - 1)
    if sum(floors) > room:
        return None
    while sum(widths) > room:
        k = max(range(n), key=lambda j: widths[j] - floors[j])
        widths[k] -= 1
    return widths


def _fold(text: str, width: int) -> list[str]:
    """``text`` in lines of at most ``width`` characters, broken only between words (a longer
    word keeps its own line)."""
    if len(text) <= width:
        return [text]
    return textwrap.wrap(text, width, break_long_words=False, break_on_hyphens=False) or [""]


def _records(cells: list[list[str]], width: int, title: str | None) -> str:
    """The table as one block per row: its first cell, then ``column: value`` lines."""
    header, *rows = cells
    lines = [title] if title else []
    for row in rows:
        lines.append(row[0])
        for name, value in zip(header[1:], row[1:], strict=True):
            if not value:
                continue
            first = f"  {name}: "
            folded = _fold(value, max(width - len(first), 1))
            lines.append(first + folded[0])
            lines += ["    " + line for line in folded[1:]]
    return "\n".join(lines)


def format_table(
    columns: Sequence[str],
    rows: Sequence[Sequence[object]],
    title: str | None = None,
    width: int | None = None,
    right: Sequence[str] = (),
) -> str:
    """The table as text, at most ``width`` characters wide where its words allow.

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
    if widths is None:
        return _records(cells, width, title)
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
