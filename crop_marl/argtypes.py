"""argparse ``type=`` converters shared by the ``crop-marl`` subcommands; each error names the
text it was given."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    """``"200000"``, ``"200_000"`` or ``"2e5"`` → 200000; 0, negatives and 1.5 are refused."""
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if not math.isfinite(value) or value < 1 or value != int(value):
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(value)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value
