"""The paper authors' published learning curves, and how our runs compare with them.

The curves are digitized from the authors' own plots (``authors_curves/`` beside this module, see
its README): the mean over their seeds for each method, on five panels. A panel is named as the
reports name theirs: the training env's experiment and ``validation`` or an evaluating env's label.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .results import RunData, mean_ci

CURVES_DIR = Path(__file__).parent / "authors_curves"

PANEL_FILES: dict[tuple[str, str], str] = {
    ("HoleyGrid", "validation"): "Train.csv",
    ("Mazes7", "validation"): "Mazes7-Train.csv",
    ("Mazes7", "Maze7"): "Mazes7-Test.csv",
    ("Mazes11", "validation"): "Mazes11-Train.csv",
    ("Mazes11", "Maze11"): "Mazes11-Test.csv",
}
"""(training env, panel) → the authors' curve file."""

METHOD_NAMES = {
    "full-ppo": "full-ppo",
    "radius": "radius-ppo",
    "action": "action-ppo",
    "object": "object-ppo",
    "rad": "rad-ppo",
    "full-a2c": "full-a2c",
}
"""The authors' curve names → our method labels."""


@dataclass(frozen=True)
class Curve:
    """One method's mean curve on one panel: (points,) steps and returns, and which points were
    interpolated rather than read."""

    steps: NDArray[np.float64]
    returns: NDArray[np.float64]
    interpolated: NDArray[np.bool_]

    @property
    def final(self) -> float:
        """The value where the authors' line ends."""
        return float(self.returns[-1])


@cache
def _load(name: str) -> dict[str, Curve]:
    rows: dict[str, list[tuple[float, float, bool]]] = {}
    with (CURVES_DIR / name).open(newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            method = METHOD_NAMES[row["method"]]
            rows.setdefault(method, []).append(
                (float(row["steps"]), float(row["return"]), row["interpolated"] == "1")
            )
    out = {}
    for method, points in rows.items():
        points.sort()
        steps, returns, interpolated = (np.array(col) for col in zip(*points, strict=True))
        out[method] = Curve(steps, returns, interpolated.astype(bool))
    return out


def authors_curves(env: str, panel: str) -> dict[str, Curve]:
    """The authors' curves of ``panel`` for runs trained on ``env`` (empty if they published
    none). ``env`` is the training env's name, ``panel`` ``"validation"`` or an eval label."""
    name = PANEL_FILES.get((env, panel))
    return dict(_load(name)) if name else {}


PAPER_TRAINING: dict[str, tuple[object, ...]] = {
    "random_start": (False,),
    "n_agents": (None, 1),
    "max_steps": (None,),
}
"""How the authors trained the runs behind their curves, as RunConfig fields and the values that
match it: from the layout's fixed start, with its own agent count and step limit."""


def trained_as_published(run: RunData) -> bool:
    """Whether ``run`` trained on its env as the authors' curves did (:data:`PAPER_TRAINING`); a
    run that recorded no config (older than config.json's fields) counts as such."""
    return all(run.config.get(k, ok[0]) in ok for k, ok in PAPER_TRAINING.items())


def published_curves(runs: list[RunData], panel: str) -> dict[str, Curve]:
    """The authors' curves of ``panel`` that ``runs`` (one experiment's) can be set beside: none
    unless every run trained on the same env as theirs did. A curve of HoleyGrid is not one of
    HoleyGrid trained from random starts or with a second agent."""
    if not runs or not all(trained_as_published(r) for r in runs):
        return {}
    return authors_curves(runs[0].env, panel)


def panels_with_curves() -> list[tuple[str, str]]:
    return list(PANEL_FILES)


READING_ERROR = 0.5
"""How far a digitized value may be from the authors' line (their README: about ±0.3 on solid and
±0.5 on dashed lines), added to our interval when asking whether their value lies inside it."""


@dataclass(frozen=True)
class Comparison:
    """The authors' final value of one method on one panel beside ours.

    Attributes:
        env, panel, method: where.
        authors: the authors' final value.
        mean, half: our mean over seeds and the half-width of its 95% t-interval.
        n: our seeds.
        gap: :func:`curve_gap` of our mean curve against theirs (NaN when not measured).
    """

    env: str
    panel: str
    method: str
    authors: float
    mean: float
    half: float
    n: int
    gap: float = math.nan

    @property
    def inside(self) -> bool:
        """The authors' value lies in our 95% interval widened by the reading error (False with
        fewer than 2 seeds: no interval)."""
        return math.isfinite(self.half) and abs(self.authors - self.mean) <= (
            self.half + READING_ERROR
        )


BUDGET_TOLERANCE = 8192
"""How far (steps) a fixed budget may be from where the authors' line ends for their final value to
be ours to compare with: one evaluation interval."""


def compare_final(
    env: str,
    panel: str,
    finals: dict[str, list[float]],
    budget: int | None = None,
    curves: dict[str, Curve] | None = None,
) -> list[Comparison]:
    """One :class:`Comparison` per method that both the authors and ``finals`` have.

    Args:
        finals: method → our seeds' final values on the panel.
        budget: our runs' fixed step budget; a curve of the authors' that ends elsewhere (their
            Mazes7 at 200k, ours at 150k) is not compared. None: runs that stop early, compared
            with where the authors' stopped.
        curves: the authors' curves to compare with (default: every curve of ``env`` and
            ``panel``; a report passes :func:`published_curves` of its runs).
    """
    out = []
    for method, curve in (authors_curves(env, panel) if curves is None else curves).items():
        values = [v for v in finals.get(method, []) if not math.isnan(v)]
        if not values:
            continue
        if budget is not None and abs(curve.steps[-1] - budget) > BUDGET_TOLERANCE:
            continue
        mean, half = mean_ci(values)
        out.append(
            Comparison(env, panel, method, curve.final, float(mean), float(half), len(values))
        )
    return out


def curve_gap(curve: Curve, steps: NDArray[np.float64], mean: NDArray[np.float64]) -> float:
    """Mean |ours − theirs| over the authors' points that were read, not interpolated, within our
    steps: how closely our mean curve follows theirs through training, not only at its end.

    Args:
        curve: the authors' curve.
        steps, mean: (k,) our evaluation steps, increasing, and our mean over seeds at each; at
            one of their steps ours is our last value at or before it.
    Returns:
        The mean absolute difference in return; NaN when no read point of theirs is in range.
    """
    if not len(steps):
        return math.nan
    read = ~curve.interpolated & (curve.steps >= steps[0]) & (curve.steps <= steps[-1])
    ours = mean[np.searchsorted(steps, curve.steps[read], side="right") - 1]
    keep = np.isfinite(ours)
    if not keep.any():
        return math.nan
    return float(np.mean(np.abs(ours[keep] - curve.returns[read][keep])))
