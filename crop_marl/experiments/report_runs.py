"""What a report says about its runs before drawing or tabulating them: method labels, colours
and order, the envs a set of runs is evaluated on, each env's solved bar, the observation's
parts, and the file-name stem of a name.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from ..gridworld.registry import get_spec
from ..rl.checks import distinct_stems
from .claims import ALL_METHODS
from .results import (
    RunData,
)

METHOD_STYLE: dict[str, tuple[str, str]] = {
    "full-ppo": ("FO (PPO)", "#d62728"),
    "radius-ppo": ("Radius CROP", "#1f4e99"),
    "action-ppo": ("Action CROP", "#5fb4f0"),
    "object-ppo": ("Object CROP", "#2ca02c"),
    "rad-ppo": ("RAD (PPO)", "#e6b400"),
    "full-a2c": ("FO (A2C)", "#ff7f0e"),
    # the batched trainer's learning choices: MAPPO (critic "state"), a full-observation critic
    "full-mappo": ("FO (MAPPO)", "#8c1a1a"),
    "radius-mappo": ("Radius CROP (MAPPO)", "#0b2a5c"),
    "action-mappo": ("Action CROP (MAPPO)", "#1f7fbf"),
    "object-mappo": ("Object CROP (MAPPO)", "#176117"),
    "radius-ppo-fullcritic": ("Radius CROP, full critic", "#9467bd"),
    "action-ppo-fullcritic": ("Action CROP, full critic", "#17becf"),
    "object-ppo-fullcritic": ("Object CROP, full critic", "#bcbd22"),
}


_EXTRA_COLOURS = ("#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#17becf", "#bcbd22")


def label(method: str) -> str:
    return METHOD_STYLE.get(method, (method, ""))[0]


def method_colours(methods: Sequence[str]) -> dict[str, str]:
    extra = iter(_EXTRA_COLOURS * 4)
    return {m: METHOD_STYLE[m][1] if m in METHOD_STYLE else next(extra) for m in methods}


def order_methods(methods: Sequence[str]) -> list[str]:
    """The paper's methods in its order, then any others alphabetically."""
    known = [m for m in ALL_METHODS if m in methods]
    return known + sorted(m for m in methods if m not in ALL_METHODS)


def eval_labels(methods: dict[str, list[RunData]]) -> list[str]:
    labels: list[str] = []
    for runs in methods.values():
        for r in runs:
            labels += [x for x in r.eval_labels if x not in labels]
    return labels


def target_threshold(runs: Sequence[RunData], label: str) -> float:
    """The solved bar of the env ``label`` as the runs recorded it (config.json's ``targets``)."""
    for run in runs:
        if label in run.targets:
            return float(run.targets[label]["threshold"])
    return env_threshold(label)


def env_threshold(name: str) -> float:
    """Fallback for runs written before config.json recorded its targets (a sweep in that format
    may still be running): the registry's solved bar for an eval label (``Maze7``,
    ``HoleyGrid@4a``) parsed back into its env; NaN if unknown."""
    try:
        return get_spec(name.split("@")[0]).threshold
    except (ValueError, OSError):
        return math.nan


def observation_parts(run: RunData) -> list[dict[str, Any]]:
    """The run's training observation as parameters, one dict per part (``{"type": ...}``)."""
    params = run.observation_params
    if params is None:
        return _parts_from_description(run.observation)
    return params if isinstance(params, list) else [params]


def _parts_from_description(text: str) -> list[dict[str, Any]]:
    """Fallback for runs written before config.json recorded ``observation_params`` (a sweep in
    that format may still be running): each part's type, and Object's η, parsed back from the
    ``describe()`` text (``radius(rho=2,2)+object(eta=2,objects=wall/goal)``)."""
    parts: list[dict[str, Any]] = []
    for piece in filter(None, text.split("+")):  # no part's description holds a '+'
        part: dict[str, Any] = {"type": piece.split("(", 1)[0]}
        eta = re.search(r"\beta=(\d+)", piece)
        if eta:
            part["eta"] = int(eta.group(1))
        parts.append(part)
    return parts


def safe(name: str) -> str:
    """``name`` with every character a file name should not hold as ``_``."""
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def stems(names: Sequence[str]) -> dict[str, str]:
    """Each name's file-name stem, no two alike (:func:`~crop_marl.rl.checks.distinct_stems` of
    :func:`safe`): ``exp one`` and ``exp_one`` no longer share their figures."""
    return distinct_stems(names, safe)
