"""The named environments of ``envs/registry.toml`` and how to load their layouts.

An :class:`EnvSpec` is everything the engine needs to know about one environment: its layouts (one
map, or a generated pool), its step limit, the environments that evaluate it and the evaluation
protocol of its family. Specs come from the registry by name, or from any layout file by path.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

from .generate import maze_pool
from .grid import Layout, LayoutError, load_layout, optimal_return

POOL_KEYS = frozenset({"generator", "size", "count", "seed", "exclude", "distinct"})


def envs_dir() -> Path:
    """The folder with the layout files: inside the installed wheel, else the repository's."""
    package = Path(__file__).parent.parent  # crop_marl/ (this file is crop_marl/env/registry.py)
    packaged = package / "envs"
    return packaged if packaged.is_dir() else package.parent / "envs"


@dataclass(frozen=True)
class Protocol:
    """How an environment is evaluated: episodes per evaluation and greedy or sampled actions."""

    episodes: int = 1
    deterministic: bool = True


@dataclass(frozen=True)
class EnvSpec:
    """One environment of the suite.

    Attributes:
        name: registry name (or the file stem of a custom layout).
        layouts: the maps; more than one is a pool, sampled at each reset.
        max_steps: truncation limit.
        family: "holey" or "maze" (or "custom"); picks the evaluation protocol.
        evaluate_on: names of the environments that measure this one's Evaluation Return.
        protocol: evaluation episodes and whether actions are greedy.
        paper: the paper's name for it, if any.
    """

    name: str
    layouts: tuple[Layout, ...] = field(repr=False)
    max_steps: int = 100
    family: str = "custom"
    evaluate_on: tuple[str, ...] = ()
    protocol: Protocol = Protocol()
    paper: str = ""

    @property
    def is_pool(self) -> bool:
        return len(self.layouts) > 1

    @property
    def n_agents(self) -> int:
        return len(self.layouts[0].starts)

    @property
    def optimal_return(self) -> float:
        """Optimal return of agent_0: of the one layout, or the mean over a pool's draws."""
        returns = [optimal_return(layout) for layout in self.layouts]
        return sum(returns) / len(returns)

    @property
    def threshold(self) -> float:
        """The "solved" bar: optimal − 2 (the paper's 40 for HoleyGrid)."""
        return self.optimal_return - 2


@cache
def _registry() -> dict[str, Any]:
    path = envs_dir() / "registry.toml"
    with path.open("rb") as f:
        return tomllib.load(f)


def names() -> list[str]:
    """Every registered environment name, in registry order."""
    return list(_registry()["env"])


def _protocol(family: str) -> Protocol:
    table = _registry().get("family", {}).get(family, {})
    return Protocol(int(table.get("eval_episodes", 1)), bool(table.get("eval_deterministic", True)))


@cache
def get_spec(name: str) -> EnvSpec:
    """The registered environment ``name``, or a custom one from a layout file path.

    Raises:
        ValueError: neither a registered name nor an existing file (the message lists the names).
        LayoutError: the file is not a valid layout.
    """
    entries = _registry()["env"]
    if name in entries:
        return _spec_from_entry(name, entries[name])
    path = Path(name)
    if path.suffix and path.is_file():
        layout = load_layout(path)
        return EnvSpec(path.stem, (layout,), protocol=_protocol("custom"))
    raise ValueError(
        f"unknown environment {name!r}: not a layout file and not one of {', '.join(entries)}"
    )


def _spec_from_entry(name: str, entry: dict[str, Any]) -> EnvSpec:
    where = f"{envs_dir() / 'registry.toml'} [env.{name}]"
    if ("layout" in entry) == ("pool" in entry):
        raise LayoutError(where, "give exactly one of 'layout' or 'pool'")
    if "layout" in entry:
        layouts: tuple[Layout, ...] = (load_layout(envs_dir() / entry["layout"]),)
        layouts = (Layout(layouts[0].grid, layouts[0].starts, name),)
    else:
        pool = dict(entry["pool"])
        unknown = set(pool) - POOL_KEYS
        if unknown:
            raise LayoutError(
                where, f"unknown pool keys {sorted(unknown)}; known: {sorted(POOL_KEYS)}"
            )
        exclude = pool.pop("exclude", None)
        excluded = get_spec(exclude).layouts[0] if exclude else None
        layouts = maze_pool(exclude=excluded, **pool)
    family = entry.get("family", "custom")
    return EnvSpec(
        name=name,
        layouts=layouts,
        max_steps=int(entry.get("max_steps", 100)),
        family=family,
        evaluate_on=tuple(entry.get("evaluate_on", ())),
        protocol=_protocol(family),
        paper=entry.get("paper", ""),
    )


def entry(name: str) -> dict[str, Any]:
    """The raw registry table of ``name``."""
    entries = _registry()["env"]
    if name not in entries:
        raise ValueError(f"unknown environment {name!r}; known: {', '.join(entries)}")
    return entries[name]


def entry_n_agents(name: str) -> int:
    """Agents in a registered environment, without generating its pool (pools have one)."""
    e = entry(name)
    return 1 if "pool" in e else get_spec(name).n_agents


def threshold(name: str) -> float:
    """The registered environment's "solved" bar (optimal − 2)."""
    return get_spec(name).threshold
