"""Checks of values a user gives: numbers, and names that become file and folder names.

Below everything else of the rl layer (numpy-free), so the config, the run directory and the
experiment specs share one rule.
"""

from __future__ import annotations

import hashlib
import math
import os
import unicodedata
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

MAX_NAME = 100
"""Longest name (characters) of a folder crop-marl makes from a spec or a file name."""
MAX_NAME_BYTES = 200
"""... and its UTF-8 bytes: file systems allow 255 a name, and lock files add 6."""


def check_name(value: Any, what: str) -> str:
    """``value`` if it can be one folder name inside ``--out``; else ValueError naming ``what``.

    A name is non-empty, at most :data:`MAX_NAME` characters (:data:`MAX_NAME_BYTES` in UTF-8),
    not ``.`` or ``..``, does not start with ``.`` (hidden: reports skip such folders, and lock
    files are hidden names beside runs), and holds no path separator and no control character.

    Examples:
        >>> check_name("Maze11__radius-ppo__s0", "run name")
        'Maze11__radius-ppo__s0'
    """
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    why = None
    if value in (".", ".."):
        why = "'.' and '..' are not folder names"
    elif value.startswith("."):
        why = "it starts with '.' (a hidden folder, which reports skip)"
    elif "/" in value or "\\" in value or (os.altsep and os.altsep in value):
        why = "it holds a path separator"
    elif any(unicodedata.category(ch) == "Cc" for ch in value):
        bad = next(ch for ch in value if unicodedata.category(ch) == "Cc")
        why = f"it holds the control character {bad!r}"
    elif len(value) > MAX_NAME:
        why = f"it is {len(value)} characters long; at most {MAX_NAME}"
    elif len(value.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        why = f"it is {len(value.encode('utf-8', 'surrogatepass'))} bytes; at most {MAX_NAME_BYTES}"
    if why:
        raise ValueError(f"{what} {value!r} cannot be a folder name: {why}")
    return value


def check_path(value: str | os.PathLike[str], what: str) -> Path:
    """``value`` as a Path; ValueError naming ``what`` when it holds a NUL byte (no OS takes
    one, and Python's own error names no path)."""
    text = os.fspath(value)
    if "\0" in text:
        raise ValueError(f"{what} {text!r} holds a NUL byte, which no path may hold")
    return Path(text)


def finite(value: Any) -> bool:
    """A real number (not bool) that is neither NaN nor infinite."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def is_int(value: Any) -> bool:
    """An int that is not a bool (JSON's and TOML's integers)."""
    return isinstance(value, int) and not isinstance(value, bool)


def distinct_stems(names: Sequence[str], stem: Callable[[str], str]) -> dict[str, str]:
    """Each name's file-name stem, no two alike: ``stem(name)`` where no other name has the same
    one; where several do (``exp one`` and ``exp_one``), each whose stem differs from the name
    itself gets ``-`` and 8 hex digits of the name's SHA-1, so a name that was already a stem
    keeps it and the others stay the same from one call to the next.

    Raises:
        ValueError: two names that still share a stem (naming both).

    Examples:
        >>> distinct_stems(["exp_one", "exp one"], lambda n: n.replace(" ", "_"))
        {'exp_one': 'exp_one', 'exp one': 'exp_one-e518ee9d'}
    """
    first = {name: stem(name) for name in dict.fromkeys(names)}
    shared: dict[str, int] = {}
    for value in first.values():
        shared[value] = shared.get(value, 0) + 1
    out = {}
    for name, value in first.items():
        if shared[value] > 1 and value != name:
            value += "-" + hashlib.sha1(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
        out[name] = value
    owner: dict[str, str] = {}
    for name, value in out.items():
        if value in owner:
            raise ValueError(
                f"{owner[value]!r} and {name!r} would be written to one file name {value!r}; "
                "rename one of them"
            )
        owner[value] = name
    return out


def path_labels(paths: Sequence[str | os.PathLike[str]]) -> list[str]:
    """A short label of each path, no two alike for different folders: its last part, with as
    many parts before it (joined by ``-``) as it takes to tell it from the others
    (``expA/R``, ``expB/R`` → ``expA-R``, ``expB-R``); the same folder twice keeps one label."""
    parts = [Path(os.path.abspath(p)).parts for p in paths]
    depth = [1] * len(parts)
    while True:
        labels = ["-".join(pp[-d:]) for pp, d in zip(parts, depth, strict=True)]
        owners: dict[str, set[tuple[str, ...]]] = {}
        for label, pp in zip(labels, parts, strict=True):
            owners.setdefault(label, set()).add(pp)
        grow = [
            i
            for i, label in enumerate(labels)
            if len(owners[label]) > 1 and depth[i] < len(parts[i])
        ]
        if not grow:
            return labels
        for i in grow:
            depth[i] += 1
