"""The named environments of ``envs/registry.toml`` and how to load their layouts.

An :class:`EnvSpec` is everything the engine needs to know about one environment: its layouts (one
map, or a generated pool, or a recipe for a fresh maze at every reset), its step limit, the
environments that evaluate it and the evaluation protocol of its family. Specs come from the
registry by name (``Mazes`` with Procgen-style options), or from any layout file by path. Pools are
generated when a spec is first asked for, never at import, and cached.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from .generate import GENERATORS, check_size, make_maze, maze_pool
from .grid import Layout, LayoutError, load_layout, not_a_regular_file, optimal_return

POOL_KEYS = frozenset({"generator", "size", "count", "seed", "exclude", "distinct"})
MAZE_OPTIONS = ("size", "pool_size", "pool_seed", "generator", "distinct")
"""Keyword arguments of a maze family (``Mazes``): Procgen's ``num_levels`` is ``pool_size`` (0: a
fresh maze at every reset), its ``start_level`` is ``pool_seed``."""
MAX_POOL_SIZE = 100_000
MAX_PAPER_SEED = 2**32 - 1
"""The paper generator's legacy ``RandomState`` takes seeds below 2**32."""


def maze_max_steps(size: int) -> int:
    """A maze family's step limit, 100 · ⌈size² / 200⌉: the paper's 100 to 13×13, 200 at 15×15."""
    return 100 * math.ceil(size * size / 200)


@dataclass(frozen=True)
class FreshMazes:
    """A new maze at every reset, drawn from the env's own generator.

    Attributes:
        size: odd side length.
        generator: ``"paper"``, ``"dfs"`` or ``"wilson"`` (see :mod:`crop_marl.gridworld.generate`).
    """

    size: int
    generator: str

    def draw(self, rng: np.random.Generator) -> Layout:
        return make_maze(self.generator, self.size, rng, f"maze{self.size}")


def envs_dir() -> Path:
    """The folder with the layout files: inside the installed wheel, else the repository's."""
    package = Path(
        __file__
    ).parent.parent  # crop_marl/ (this file is crop_marl/gridworld/registry.py)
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
        layouts: the maps; more than one is a pool, sampled at each reset. With ``fresh`` set, one
            example maze (its shape, features and room for agents are every draw's).
        max_steps: truncation limit.
        family: "holey" or "maze" (or "custom"); picks the evaluation protocol.
        evaluate_on: names of the environments that measure this one's Evaluation Return.
        protocol: evaluation episodes and whether actions are greedy.
        paper: the paper's name for it, if any.
        fresh: draw a new maze at every reset instead of taking one of ``layouts``.
    """

    name: str
    layouts: tuple[Layout, ...] = field(repr=False)
    max_steps: int = 100
    family: str = "custom"
    evaluate_on: tuple[str, ...] = ()
    protocol: Protocol = Protocol()
    paper: str = ""
    fresh: FreshMazes | None = None

    @property
    def is_pool(self) -> bool:
        """Whether resets draw among layouts (a pool, or a fresh maze each time)."""
        return len(self.layouts) > 1 or self.fresh is not None

    @property
    def n_agents(self) -> int:
        return len(self.layouts[0].starts)

    @property
    def optimal_return(self) -> float:
        """Optimal return of agent_0: of the one layout, or the mean over a pool's draws.

        Raises:
            ValueError: a fresh maze at every reset has no fixed optimal return.
        """
        if self.fresh is not None:
            raise ValueError(
                f"{self.name} draws a fresh maze at every reset (pool_size=0): it has no fixed "
                "optimal return or threshold; give a return to stop at"
            )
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
def get_spec(name: str, **maze_options: Any) -> EnvSpec:
    """The registered environment ``name``, or a custom one from a layout file path.

    Args:
        name: a registered name or a layout file.
        maze_options: for a maze family (``Mazes``): ``size``, ``pool_size``, ``pool_seed``,
            ``generator``, ``distinct`` (see :func:`maze_family_spec`).

    Raises:
        ValueError: neither a registered name nor an existing file (the message lists the names),
            or maze options for an environment that is not a maze family.
        LayoutError: the file is not a valid layout.
    """
    entries = _registry()["env"]
    if name in entries and "mazes" in entries[name]:
        return maze_family_spec(name, entries[name], **maze_options)
    if maze_options:
        families = [n for n, e in entries.items() if "mazes" in e]
        raise ValueError(
            f"{', '.join(sorted(maze_options))}: options of a maze family ({', '.join(families)}), "
            f"not of {name!r}"
        )
    if name in entries:
        return _spec_from_entry(name, entries[name])
    path = Path(name)
    if path.suffix and path.is_file():
        layout = load_layout(path)
        return EnvSpec(path.stem, (layout,), protocol=_protocol("custom"))
    what = not_a_regular_file(path)
    raise ValueError(
        f"unknown environment {name!r}: "
        + (what or "not a layout file")
        + f"; and not one of {', '.join(entries)}"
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


def maze_family_spec(name: str, entry: dict[str, Any], **options: Any) -> EnvSpec:
    """The spec of a maze family with ``options`` overriding the registry's defaults.

    Args:
        name: the family's registry name.
        entry: its registry table (``mazes`` holds the defaults).
        options: ``size`` (odd, >= 5), ``pool_size`` (mazes in the pool; 0: a fresh maze at every
            reset), ``pool_seed`` (seeds the pool), ``generator`` (``"dfs"``, ``"wilson"`` or
            ``"paper"``), ``distinct`` (redraw duplicates).

    Raises:
        ValueError: an unknown option or a bad value, naming it.
    """
    unknown = set(options) - set(MAZE_OPTIONS)
    if unknown:
        raise ValueError(
            f"unknown option(s) {sorted(unknown)} for {name}; known: {', '.join(MAZE_OPTIONS)}"
        )
    values = {**entry["mazes"], **options}
    size, pool_size = values["size"], values["pool_size"]
    check_size(size)
    if values["generator"] not in GENERATORS:
        raise ValueError(f"generator must be one of {GENERATORS}, got {values['generator']!r}")
    if isinstance(pool_size, bool) or not isinstance(pool_size, int):
        raise ValueError(f"pool_size must be an integer >= 0, got {pool_size!r}")
    if not 0 <= pool_size <= MAX_POOL_SIZE:
        raise ValueError(f"pool_size must be in [0, {MAX_POOL_SIZE}], got {pool_size!r}")
    seed_bound = MAX_PAPER_SEED if values["generator"] == "paper" else None
    if (
        isinstance(values["pool_seed"], bool)
        or not isinstance(values["pool_seed"], int)
        or values["pool_seed"] < 0
        or (seed_bound is not None and values["pool_seed"] > seed_bound)
    ):
        allowed = "an integer >= 0" if seed_bound is None else f"an integer in [0, {seed_bound}]"
        raise ValueError(
            f"pool_seed must be {allowed} (generator {values['generator']!r}), "
            f"got {values['pool_seed']!r}"
        )
    if not isinstance(values["distinct"], bool):
        raise ValueError(f"distinct must be True or False, got {values['distinct']!r}")
    fresh = None
    if pool_size == 0:
        fresh = FreshMazes(size, values["generator"])
        layouts = maze_pool(size, 1, 0, values["generator"])  # the example maze
    else:
        layouts = maze_pool(
            size, pool_size, values["pool_seed"], values["generator"], None, values["distinct"]
        )
    family = entry.get("family", "maze")
    return EnvSpec(
        name=name,
        layouts=layouts,
        max_steps=int(entry.get("max_steps", maze_max_steps(size))),
        family=family,
        evaluate_on=tuple(entry.get("evaluate_on", ())),
        protocol=_protocol(family),
        paper=entry.get("paper", ""),
        fresh=fresh,
    )


def entry(name: str) -> dict[str, Any]:
    """The raw registry table of ``name``."""
    entries = _registry()["env"]
    if name not in entries:
        raise ValueError(f"unknown environment {name!r}; known: {', '.join(entries)}")
    return entries[name]


def entry_n_agents(name: str) -> int:
    """Agents in a registered environment, without generating its pool (mazes have one)."""
    e = entry(name)
    return 1 if "pool" in e or "mazes" in e else get_spec(name).n_agents


def threshold(name: str) -> float:
    """The registered environment's "solved" bar (optimal − 2)."""
    return get_spec(name).threshold


def declared_threshold(name: str) -> float | None:
    """The "solved" bar without generating a pool: a pool's from its ``optimal_return`` entry
    (None without one, and for a maze family, whose bar depends on its options)."""
    e = entry(name)
    if "mazes" in e:
        return None
    if "pool" in e:
        return float(e["optimal_return"]) - 2 if "optimal_return" in e else None
    return threshold(name)


def declared_max_steps(name: str) -> int | None:
    """The registry's step limit of ``name`` (None for a maze family: it follows the size)."""
    e = entry(name)
    if "mazes" in e and "max_steps" not in e:
        return None
    return int(e.get("max_steps", 100))
