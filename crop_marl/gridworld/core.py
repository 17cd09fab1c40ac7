"""What the PettingZoo and Gymnasium views share: one environment's layouts, engine and observation.

A :class:`GridCore` resolves the options of an environment once (its spec, agent count, start
cells, observation type and spaces), draws a layout and the starts at each reset from the
generator it is given, and turns the engine's state into each agent's observation and info.
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from gymnasium.spaces import Box
from numpy.typing import NDArray

from .crop import full_space
from .engine import BLOCKED_BY_AGENT, FELL_IN_HOLE, REACHED_GOAL, GridWorld
from .grid import FIELD, HOLE, OTHER, Layout, extra_starts
from .observation_type import ObservationType
from .observations import ObservationSpec, make_observation
from .registry import EnvSpec, get_spec

MAX_STEPS_LIMIT = 100_000
_FIRST = [0]  # the one agent of a one-agent env, still acting (never mutated)


@lru_cache(maxsize=256)
def _starts(layout: Layout, n_agents: int) -> NDArray[np.int64]:
    if n_agents == len(layout.starts):
        return layout.starts
    return extra_starts(layout, n_agents)


@lru_cache(maxsize=256)
def _start_cells(layout: Layout) -> NDArray[np.int64]:
    """(k, 2) Field cells from which a goal can be reached, in reading order: where random starts
    may fall (one search from the goals, :attr:`Layout.distances`)."""
    return np.argwhere((layout.grid == FIELD) & (layout.distances >= 0)).astype(np.int64)


@lru_cache(maxsize=64)
def _features(layouts: tuple[Layout, ...]) -> frozenset[int]:
    return frozenset().union(*(layout.features for layout in layouts))


def _state_space(shape: tuple[int, int], n_agents: int) -> Box:
    """The space of :meth:`GridCore.state`: plane 0 cell codes up to Hole, agent planes 0/1."""
    high = np.ones((1 + n_agents, *shape), dtype=np.int8)
    high[0] = HOLE
    return Box(np.zeros_like(high), high, dtype=np.int8)


def _check_int(name: str, value: Any, low: int, high: int) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or not low <= value <= high
    ):
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return int(value)


class GridCore:
    """One environment's resolved options and live state.

    Args:
        env: a registered name (``registry.names()``), a layout file path, or a spec.
        observation: any observation spec (:func:`.observations.make_observation`).
        n_agents: agents on the grid; default the layout's ``A`` count. Extra agents start on
            free cells of column 1, then 2, …; fewer take the first starts in reading order.
        max_steps: truncation limit; default the registry's.
        random_start: start every agent on a random free cell at each reset.
        step_limit: what reaching ``max_steps`` is: ``"truncate"`` (default, Gymnasium's meaning)
            or ``"terminate"`` (the paper's code: the limit ends the episode as a termination, so
            trainers do not bootstrap there).
        maze_options: a maze family's options (``Mazes``: size, pool_size, pool_seed, generator,
            distinct), see :func:`crop_marl.gridworld.registry.maze_family_spec`.

    Raises:
        ValueError: an unknown env, a bad option value (naming the option and what is allowed).
    """

    def __init__(
        self,
        env: str | EnvSpec = "HoleyGrid",
        observation: ObservationSpec = None,
        n_agents: int | None = None,
        max_steps: int | None = None,
        random_start: bool = False,
        step_limit: str = "truncate",
        maze_options: dict[str, Any] | None = None,
    ):
        if isinstance(env, EnvSpec):
            if maze_options:
                raise ValueError(f"maze options {sorted(maze_options)} need a name, not a spec")
            self.spec = env
        else:
            self.spec = get_spec(str(env), **(maze_options or {}))
        self.layouts = self.spec.layouts
        shape = self.layouts[0].shape
        self.one_shape = all(layout.shape == shape for layout in self.layouts)
        """Whether every layout has the first's shape (that of :attr:`full_space` and the state)."""
        capacity = len(_start_cells(self.layouts[0]))
        n = self.spec.n_agents if n_agents is None else n_agents
        self.n_agents = _check_int("n_agents", n, 1, capacity)
        self.max_steps = _check_int(
            "max_steps", self.spec.max_steps if max_steps is None else max_steps, 1, MAX_STEPS_LIMIT
        )
        if not isinstance(random_start, bool):
            raise ValueError(f"random_start must be True or False, got {random_start!r}")
        self.random_start = random_start
        features = _features(self.layouts) | ({OTHER} if self.n_agents > 1 else set())
        self.features = frozenset(features)
        self.observation: ObservationType = make_observation(observation).for_env(self.features)
        self.full_space: Box = full_space(shape)
        self.observation_space: Box = self.observation.space(self.full_space)
        self.state_space: Box = _state_space(shape, self.n_agents)
        self.world = GridWorld(self.n_agents, self.max_steps, step_limit)
        self.step_limit = step_limit
        self.layout = self.layouts[0]
        self.layout_index: int | None = None if self.spec.fresh is not None else 0
        # One agent's full observation is its layout with the agent drawn in, so a deterministic
        # observation is a function of (layout, cell): computed once per cell and then copied.
        self._memoize = self.n_agents == 1 and not self.observation.stochastic
        self._memos: dict[int, tuple[NDArray[np.int8], dict[tuple[int, int], NDArray[Any]]]] = {}
        self._memo_base: NDArray[np.int8] | None = None
        self._memo: dict[tuple[int, int], NDArray[Any]] = {}

    def reset(
        self, rng: np.random.Generator, options: dict[str, Any] | None = None
    ) -> list[NDArray[Any]]:
        """Draw a layout (from a pool) and start cells, start a new episode, and observe it.

        Options:
            layout_index: which layout of the pool (default: drawn from ``rng``).
            starts: (n_agents, 2) start cells, overriding the default and ``random_start``.

        Other keys are ignored (PettingZoo's API test passes ``{"options": 1}``), except one that
        looks like a misspelling of these, which is refused.

        Raises:
            ValueError: a misspelled option key, or a bad value (naming it).

        Returns:
            Every agent's first observation, in agent order (drawn from ``rng`` in that order).
        """
        layout, starts = self.draw_start(rng, options)
        self.world.reset(layout, starts)
        return [self.observe(i, rng) for i in range(self.n_agents)]

    def draw_start(
        self, rng: np.random.Generator, options: dict[str, Any] | None = None
    ) -> tuple[Layout, NDArray[np.int64]]:
        """What :meth:`reset` draws, without starting the episode: the layout (also set as
        :attr:`layout`, with :attr:`layout_index`) and the (n_agents, 2) start cells, from ``rng``
        in the same order (a batch of copies stepped as arrays resets with it,
        :mod:`crop_marl.rl.multivec`). :attr:`fixed_start`: nothing is drawn."""
        options = _check_options(options)
        self.layout = layout = self._draw_layout(rng, options)
        if "starts" in options:
            starts = self._check_starts(layout, options["starts"])
        elif self.random_start:
            cells = _start_cells(layout)
            starts = cells[np.sort(rng.choice(len(cells), self.n_agents, replace=False))]
        else:
            starts = _starts(layout, self.n_agents)
        return layout, starts

    @property
    def fixed_start(self) -> bool:
        """Whether every reset without options starts the same: one layout, fixed starts (a
        reset then draws nothing from its generator)."""
        return len(self.layouts) == 1 and self.spec.fresh is None and not self.random_start

    def step(
        self,
        actions: Sequence[int],
        acting: Sequence[int],
        rng: np.random.Generator,
        observe_last: bool = True,
    ) -> tuple[list[float], list[bool], bool, list[int], list[NDArray[Any]]]:
        """One step of the episode: the joint action, then what each agent that acted sees.

        The one step rule of every view and of evaluation: the engine applies the joint action;
        an agent stops acting once it terminated or the step limit cut the episode; every agent
        that acted is observed, in agent order (a stochastic observation draws from ``rng`` in
        that order), also on the step that ended it (its last observation).

        Args:
            actions: one action per agent; entries of agents not acting are ignored.
            acting: the agents acting in this step, in agent order.
            rng: the episode's generator.
            observe_last: observe the agents also when the episode has just ended (the views
                return those last observations; evaluation does not need them).

        Returns:
            (rewards, terminated, truncated, still_acting, observations): per-agent rewards and
            terminations, whether the step limit cut the episode, the agents of ``acting`` that
            act next, and the observations of the agents of ``acting``, in that order (empty when
            the episode ended and not ``observe_last``).
        """
        rewards, terminated, truncated = self.world.step(actions)
        if self.n_agents == 1:  # the common case, without comprehensions (a view's hot path)
            if terminated[0] or truncated:
                seen = [self.observe(0, rng)] if observe_last else []
                return rewards, terminated, truncated, [], seen
            return rewards, terminated, truncated, _FIRST, [self.observe(0, rng)]
        left = [i for i in acting if not (terminated[i] or truncated)]
        seen = [self.observe(i, rng) for i in acting] if left or observe_last else []
        return rewards, terminated, truncated, left, seen

    def step_one(self, action: int, rng: np.random.Generator) -> tuple[float, bool, bool, Any]:
        """:meth:`step` of a one-agent env, its results unpacked: (reward, terminated, truncated,
        observation). The Gymnasium view's hot path."""
        rewards, terminated, truncated = self.world.step((action,))
        return rewards[0], terminated[0], truncated, self.observe(0, rng)

    def _draw_layout(self, rng: np.random.Generator, options: dict[str, Any]) -> Layout:
        fresh = self.spec.fresh
        if fresh is not None:
            if "layout_index" in options:
                raise ValueError(
                    f"layout_index: {self.spec.name} draws a fresh maze at every reset "
                    "(pool_size=0), there is no pool to index"
                )
            self._memos.clear()  # every maze is new: the memo holds the current one only
            return fresh.draw(rng)
        if "layout_index" in options:
            index = _check_int("layout_index", options["layout_index"], 0, len(self.layouts) - 1)
        else:
            index = int(rng.integers(len(self.layouts))) if len(self.layouts) > 1 else 0
        self.layout_index = index
        return self.layouts[index]

    def reset_info(self) -> dict[str, Any]:
        """What a reset tells each agent: a pool's ``layout_index`` (the map it drew); nothing for
        one layout or a fresh maze a reset."""
        if len(self.layouts) > 1 and self.spec.fresh is None:
            return {"layout_index": self.layout_index}
        return {}

    def set_max_steps(self, max_steps: int) -> None:
        """Change the step limit (what ``gymnasium.make``'s ``max_episode_steps`` does)."""
        self.max_steps = self.world.max_steps = _check_int(
            "max_steps", max_steps, 1, MAX_STEPS_LIMIT
        )

    def state(self) -> NDArray[np.int8]:
        """The global state for centralised critics: (1 + n_agents, rows, cols) int8.

        Plane 0 is the layout's static cell codes (0 Wall, 1 Field, 3 Goal, 4 Hole; no agents);
        plane 1 + i is 1 on agent i's cell while it is on the grid and all 0 after it has left. So
        the state shows every agent and which one is which, whatever the observation type.
        """
        world = self.world
        state = np.zeros(self.state_space.shape, dtype=np.int8)
        state[0] = world.base
        for i, (r, c) in enumerate(world.positions):
            if world.alive[i]:
                state[1 + i, r, c] = 1
        return state

    def _check_starts(self, layout: Layout, starts: Any) -> NDArray[np.int64]:
        arr = np.asarray(starts)
        if arr.shape != (self.n_agents, 2) or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(
                f"starts must be {self.n_agents} (row, col) integer pairs, got {starts!r}"
            )
        allowed = {tuple(c) for c in _start_cells(layout).tolist()}
        cells = [tuple(int(v) for v in row) for row in arr]
        for cell in cells:
            if cell not in allowed:
                raise ValueError(f"start {cell} is not a free cell that can reach a goal")
        if len(set(cells)) != len(cells):
            raise ValueError(f"starts must be distinct cells, got {cells}")
        return arr.astype(np.int64)

    def observe(self, i: int, rng: np.random.Generator) -> NDArray[Any]:
        """Agent ``i``'s observation of the current state."""
        world = self.world
        if self._memoize:
            if world.base is not self._memo_base:
                self._switch_memo(world.base)
            pos = world.positions[0]
            obs = self._memo.get(pos)
            if obs is None:
                # a copy: an observation function may return a view of the canvas it was given
                obs = self._memo[pos] = np.array(self.observation.observe(world.canvas, pos, rng))
            return obs.copy()
        if world.single:  # the canvas already shows the agent as itself
            return self.observation.observe(world.canvas, world.positions[0], rng)
        view = world.view(i)
        try:
            return self.observation.observe(view, world.positions[i], rng)
        finally:
            world.unview(i)  # the canvas is shared by every agent's view

    def _switch_memo(self, base: NDArray[np.int8]) -> None:
        # keyed by id, holding the grid so its id stays taken; bounded by the pool's size
        entry = self._memos.get(id(base))
        if entry is None:
            entry = self._memos[id(base)] = (base, {})
        self._memo_base, self._memo = entry

    def info(self, i: int, terminated: bool, truncated: bool) -> dict[str, Any]:
        event = self.world.events[i]
        info = {
            "is_success": event == REACHED_GOAL,
            "fell_in_hole": event == FELL_IN_HOLE,
            "TimeLimit.truncated": truncated and not terminated,
        }
        if self.n_agents > 1:
            info["blocked"] = event == BLOCKED_BY_AGENT
        return info


RESET_OPTIONS = ("layout_index", "starts")
"""The reset option keys :meth:`GridCore.reset` reads."""


def _check_options(options: Any) -> dict[str, Any]:
    """``options`` as a dict; ValueError for a key one edit or two from a known one."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise TypeError(f"reset options must be a dict or None, got {options!r}")
    for key in options:
        if key in RESET_OPTIONS or not isinstance(key, str):
            continue
        close = difflib.get_close_matches(key, RESET_OPTIONS, n=1, cutoff=0.7)
        if close:
            raise ValueError(
                f"reset option {key!r} is not one of {', '.join(RESET_OPTIONS)}; "
                f"did you mean {close[0]!r}?"
            )
    return options
