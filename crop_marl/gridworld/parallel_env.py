"""
# Holey gridworlds and mazes (PettingZoo)

The paper's safety gridworlds with holes and its mazes, as PettingZoo environments. The Parallel
form is native (moves are simultaneous); the AEC form is PettingZoo's own conversion of it.

```python
import crop_marl
env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius")
obs, infos = env.reset(seed=0)
obs, rewards, terminations, truncations, infos = env.step({a: 1 for a in env.agents})
```

## Arguments

| argument | meaning | default |
|---|---|---|
| `env` | a registered name (`crop_marl.names()`) or a layout file path | `"HoleyGrid"` |
| `observation` | `"full"`, `"radius"`, `"action"`, `"object"`, `"rad"`, a dict, a list | Full |
| `n_agents` | agents on the grid (extra ones start on column 1) | the layout's `A` count |
| `max_steps` | truncation limit (also as `max_cycles`, PettingZoo's name) | 100 (200 at 15×15) |
| `random_start` | every agent starts on a random free cell at each reset | `False` |
| `step_limit` | `"truncate"`, or `"terminate"` as the paper's code | `"truncate"` |
| `render_mode` | `"ansi"`, `"rgb_array"`, `"human"` (pygame: `crop-marl[human]`) | `None` |

`metadata["render_modes"]` advertises `"human"` only where pygame is installed, so checkers
that try every advertised mode (Gymnasium's `check_env`, PettingZoo's `render_test`) pass on the
base install; `render_mode="human"` without pygame fails at the first frame, naming the extra.

`env="Mazes"` is a Procgen-style family of generated mazes with five more arguments:

| argument | meaning | default |
|---|---|---|
| `size` | odd side length, >= 5 | 7 |
| `pool_size` | mazes in the pool, one drawn at each reset; 0: a fresh maze at every reset | 100 |
| `pool_seed` | seeds the pool (the same arguments give the same pool) | 0 |
| `generator` | `"dfs"` (depth-first), `"wilson"` (uniform spanning trees), `"paper"` | `"dfs"` |
| `distinct` | redraw duplicates, so the pool holds `pool_size` different mazes | `False` |

Its step limit is 100 · ⌈size² / 200⌉ unless `max_steps` says otherwise. A fresh maze is drawn from
the env's own generator, so `reset(seed=s)` gives the same maze every time.

## Observation

Per agent, the chosen observation of its *full observation*: the grid of cell codes (0 Wall,
1 Field, 2 the agent itself, 3 Goal, 4 Hole, 5 another agent).
Full: `Box(0, 5, (rows, cols), int8)`;
each CROP has its own space (see `crop_marl.gridworld.crop`).

## State

`state()` is the global state a centralised critic (MAPPO, QMIX) reads, the same whatever the agents
observe: `state_space` is `Box(0, 4, (1 + n_agents, rows, cols), int8)`. Plane 0 holds the
layout's cell codes without agents (0 Wall, 1 Field, 3 Goal, 4 Hole); plane 1 + i is 1 on
`agent_i`'s cell while it is on the grid, all 0 once it has left. A plane per agent is what tells
agents apart: the critic sees who stands where, not only that someone does.

## Action

`Discrete(4)`: 0 Up, 1 Right, 2 Down, 3 Left (`env.action_meanings`). A move into a wall stays.

## Rewards and termination

−1 every step; +50 on entering a goal and −50 on entering a hole, each ending that agent, which
leaves the grid. Everyone still on the grid is truncated after `max_steps` (terminated instead
with `step_limit="terminate"`, as the paper's code does, so a trainer does not bootstrap).
Collisions: agents moving into one cell all stay; moving into a staying agent, or swapping, is
cancelled.
Infos per agent: `is_success`, `fell_in_hole`, `TimeLimit.truncated` (and `blocked` with several
agents). Reset options: `layout_index` (a pool's map) and `starts` (start cells); a pool's reset
infos hold the `layout_index` it drew, per agent.

## Read-only access

`env.layout` is the current episode's map (a `Layout`: read-only `grid` (rows, cols) int8 and
`starts`), `env.layout_index` its place in the pool, `env.agent_positions` maps each agent still
on the grid to its (row, col), and `env.action_meanings` names the actions in order.

## Version history

- v0: first release; `state()`, `render_mode="human"` and the `Mazes` family added without
  changing any existing environment's dynamics or spaces.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium.spaces import Box, Discrete
from gymnasium.utils import EzPickle, seeding
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from . import render as _render
from .core import GridCore
from .grid import ACTION_NAMES, Layout
from .observations import ObservationSpec
from .registry import EnvSpec

KNOWN_RENDER_MODES = ("ansi", "rgb_array", "human")
"""Every render mode the envs implement; ``"human"`` needs pygame (the ``human`` extra)."""


def available_render_modes() -> list[str]:
    """The render modes that work here: ``"human"`` only where pygame can be imported."""
    human = importlib.util.find_spec("pygame") is not None
    return [m for m in KNOWN_RENDER_MODES if m != "human" or human]


RENDER_MODES = available_render_modes()
"""What ``metadata["render_modes"]`` advertises (found once, at import)."""

ACTION_MEANINGS = ACTION_NAMES
"""The four actions' names in action order: ``("up", "right", "down", "left")``."""


def check_render_mode(render_mode: str | None) -> None:
    """Raises ValueError unless ``render_mode`` is None or one of :data:`KNOWN_RENDER_MODES`.

    ``"human"`` is accepted without pygame (PettingZoo's ``render_test`` builds a ``"human"``
    env only to read its metadata); its first frame then raises ModuleNotFoundError naming the
    extra.
    """
    if render_mode is not None and render_mode not in KNOWN_RENDER_MODES:
        raise ValueError(
            f"render_mode must be one of {list(KNOWN_RENDER_MODES)} or None, got {render_mode!r}"
        )


def resolve_max_cycles(max_steps: int | None, max_cycles: int | None) -> int | None:
    """``max_steps``, or ``max_cycles`` (PettingZoo's name for the same limit).

    Raises:
        ValueError: both given, with different values.
    """
    if max_cycles is None:
        return max_steps
    if max_steps is not None and max_steps != max_cycles:
        raise ValueError(
            f"max_cycles={max_cycles!r} and max_steps={max_steps!r}: they are one step limit "
            "(max_cycles is PettingZoo's name for it); give one"
        )
    return max_cycles


VERSION = 0
HUMAN_TILE = 48
"""Pixels per cell in the ``"human"`` window (rgb_array keeps :data:`.render.TILE`)."""


def maze_options(**values: Any) -> dict[str, Any]:
    """The maze-family options that were given (not None), for :class:`GridCore`."""
    return {k: v for k, v in values.items() if v is not None}


def env_id_name(name: str) -> str:
    """``HoleyGridShift2_2a`` → ``holey_grid_shift2_2a_v0`` (PettingZoo's metadata name)."""
    snake = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name).lower()
    return f"{re.sub(r'[^a-z0-9_]', '_', snake)}_v{VERSION}"


class GridParallelEnv(ParallelEnv, EzPickle):
    """A holey gridworld or maze with one or more agents; see the module docstring."""

    action_meanings: tuple[str, ...] = ACTION_MEANINGS
    """The actions' names in action order, ``("up", "right", "down", "left")``."""

    metadata: dict[str, Any] = {
        "name": "crop_marl_grid_v0",
        "render_modes": RENDER_MODES,
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        env: str | EnvSpec = "HoleyGrid",
        observation: ObservationSpec = None,
        n_agents: int | None = None,
        max_steps: int | None = None,
        random_start: bool = False,
        render_mode: str | None = None,
        step_limit: str = "truncate",
        size: int | None = None,
        pool_size: int | None = None,
        pool_seed: int | None = None,
        generator: str | None = None,
        distinct: bool | None = None,
        max_cycles: int | None = None,
    ):
        EzPickle.__init__(
            self,
            env,
            observation,
            n_agents,
            max_steps,
            random_start,
            render_mode,
            step_limit,
            size,
            pool_size,
            pool_seed,
            generator,
            distinct,
            max_cycles,
        )
        check_render_mode(render_mode)
        max_steps = resolve_max_cycles(max_steps, max_cycles)
        mazes = maze_options(
            size=size,
            pool_size=pool_size,
            pool_seed=pool_seed,
            generator=generator,
            distinct=distinct,
        )
        self.core = core = GridCore(
            env, observation, n_agents, max_steps, random_start, step_limit, mazes
        )
        self.render_mode = render_mode
        self._window: Any = None
        self.metadata = {**self.metadata, "name": env_id_name(core.spec.name)}
        self.possible_agents = [f"agent_{i}" for i in range(core.n_agents)]
        self.agents: list[str] = []
        self._acting: list[int] = []
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = core.observation_space
        self._act_space: Discrete = Discrete(4)
        self._np_random: np.random.Generator | None = None

    @property
    def spec(self) -> EnvSpec:
        return self.core.spec

    @property
    def state_space(self) -> Box:
        """The space of :meth:`state` (see the module docstring)."""
        return self.core.state_space

    @property
    def layout(self) -> Layout:
        """The current episode's map (read-only ``grid`` (rows, cols) int8 and ``starts``); before
        the first reset, the first of the env's layouts."""
        return self.core.layout

    @property
    def layout_index(self) -> int | None:
        """Which of the pool's layouts this episode plays; None for a fresh maze every reset."""
        return self.core.layout_index

    @property
    def agent_positions(self) -> dict[str, tuple[int, int]]:
        """Each agent still on the grid → its (row, col); empty before the first reset."""
        if self._np_random is None:
            return {}
        world, index = self.core.world, self.agent_index
        return {a: world.positions[index[a]] for a in self.agents if world.alive[index[a]]}

    def state(self) -> np.ndarray:
        """The global state: (1 + n_agents, rows, cols) int8, the layout's codes then one plane
        per agent marking its cell (see the module docstring)."""
        if self._np_random is None:
            raise RuntimeError("state() called before reset(): call reset() first")
        return self.core.state()

    def observation_space(self, agent: str) -> Box:
        return self._obs_space

    def action_space(self, agent: str) -> Discrete:
        return self._act_space

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(seed)
        first = self.core.reset(self._np_random, options)
        self.agents = self.possible_agents[:]
        self._acting = list(range(self.core.n_agents))  # self.agents as indices
        if self.render_mode == "human":
            self.render()
        info = self.core.reset_info()
        return dict(zip(self.agents, first, strict=True)), {a: dict(info) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        core, index = self.core, self.agent_index
        acting = self.agents
        if not isinstance(actions, Mapping):
            raise TypeError(
                f"actions must be a dict of agent name -> action (0..3), got {actions!r}"
            )
        if len(actions) > len(acting) and any(a not in index for a in actions):
            unknown = sorted(str(a) for a in actions if a not in index)
            raise ValueError(
                f"actions for {', '.join(unknown)}: no such agent in this env "
                f"(its agents: {', '.join(self.possible_agents)})"
            )
        joint = [0] * core.n_agents
        for agent in acting:
            if agent not in actions:
                raise ValueError(f"no action for {agent}; step() needs one for each of {acting}")
            a = actions[agent]
            # a 0-d integer array (what policy.predict returns) is an action too, as in Discrete
            v = a[()] if isinstance(a, np.ndarray) and a.shape == () else a
            if not (isinstance(v, (int, np.integer)) and 0 <= v < 4):
                raise ValueError(f"action for {agent} must be an integer in 0..3, got {a!r}")
            joint[index[agent]] = int(v)
        assert self._np_random is not None  # self.agents is empty before the first reset
        rewards, terms, truncated, left, seen = core.step(joint, self._acting, self._np_random)
        obs, rew, term, trunc, infos = {}, {}, {}, {}, {}
        for k, agent in enumerate(acting):
            i = index[agent]
            obs[agent] = seen[k]
            rew[agent] = rewards[i]
            term[agent] = terms[i]
            trunc[agent] = truncated and not terms[i]
            infos[agent] = core.info(i, terms[i], trunc[agent])
        if len(left) != len(acting):
            self.agents = [self.possible_agents[i] for i in left]
        self._acting = left
        if self.render_mode == "human":
            self.render()
        return obs, rew, term, trunc, infos

    def render(self) -> str | np.ndarray | None:
        """``"ansi"``: the map as text; ``"rgb_array"``: (rows·24, cols·24, 3) uint8 with each
        agent's index drawn when there are several; ``"human"``: the same in a pygame window."""
        if self.render_mode is None:
            return None
        if self.render_mode == "ansi":
            return _render.ansi(self.core.world)
        if self.render_mode == "human":
            if self._window is None:
                from .window import Window

                self._window = Window(str(self.metadata["name"]), self.metadata["render_fps"])
            self._window.show(_render.rgb_array(self.core.world, HUMAN_TILE))
            return None
        return _render.rgb_array(self.core.world)

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None

    def __repr__(self) -> str:
        return (
            f"GridParallelEnv({self.core.spec.name!r}, "
            f"observation={self.core.observation.describe()!r}, "
            f"n_agents={self.core.n_agents})"
        )


def parallel_env(env: str | EnvSpec = "HoleyGrid", **options: Any) -> GridParallelEnv:
    """The Parallel environment ``env`` (a registered name or a layout file path).

    Options: ``observation``, ``n_agents``, ``max_steps`` (or ``max_cycles``, PettingZoo's name),
    ``random_start``, ``render_mode``, ``step_limit``; for ``"Mazes"`` also ``size``,
    ``pool_size``, ``pool_seed``, ``generator`` and ``distinct`` (see the module docstring).

    Example::

        env = parallel_env("Mazes", size=21, pool_size=500, pool_seed=7, generator="wilson")
    """
    return GridParallelEnv(env, **options)


def raw_env(env: str | EnvSpec = "HoleyGrid", **options: Any):
    """The AEC environment without the order-enforcing wrapper (PettingZoo's conversion)."""
    return parallel_to_aec_wrapper(parallel_env(env, **options))


def env(env: str | EnvSpec = "HoleyGrid", **options: Any):
    """The AEC environment: PettingZoo's conversion of :func:`parallel_env`, order enforced."""
    return OrderEnforcingWrapper(raw_env(env, **options))
