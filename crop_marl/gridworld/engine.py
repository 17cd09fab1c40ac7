"""The grid world's state and step rules, shared by every view (PettingZoo and Gymnasium).

State is a handful of arrays and small Python lists: the static grid of one layout, a *canvas*
(the grid with the living agents drawn in), each agent's cell and whether it is still on the grid.
Agents are indexed 0 … n−1; views map those to names.

Rules (docs/rules.md): every acting agent gets −1 a step; entering a goal adds +50, a hole −50, and
either ends that agent, which leaves the grid at once. The step limit ends the episode of everyone
still on the grid: a truncation by default (Gymnasium's meaning: the value is bootstrapped), or a
termination with ``step_limit="terminate"`` (the paper's code: no bootstrap). Moves are
simultaneous and no agent has priority: two agents moving into one cell both stay; a move into a
cell whose agent stays is cancelled, and so is a swap; a move into a cell that its agent is
leaving goes ahead.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .grid import (
    AGENT,
    GOAL,
    GOAL_REWARD,
    HOLE,
    HOLE_REWARD,
    MOVES,
    OTHER,
    STEP_REWARD,
    WALL,
    Layout,
)

STEP_LIMITS = ("truncate", "terminate")
"""What reaching ``max_steps`` is: a truncation (the default) or a termination (the paper's)."""

MOVED, REACHED_GOAL, FELL_IN_HOLE, BLOCKED_BY_AGENT, BUMPED_WALL = range(5)
"""What happened to an agent in one step (:attr:`GridWorld.events`)."""


class GridWorld:
    """The state of one episode on one layout, and the step rules.

    Attributes:
        base: (rows, cols) int8 static codes of the current layout (read-only).
        canvas: (rows, cols) int8 the grid as the agents see it. With one agent it holds that
            agent as AGENT; with several, every living agent as OTHER (a view marks itself).
        positions: each agent's (row, col), kept after it leaves the grid.
        alive: whether each agent is still on the grid.
        events: what happened to each agent in the last step (MOVED, REACHED_GOAL, …).
        t: steps taken this episode.
    """

    def __init__(self, n_agents: int, max_steps: int, step_limit: str = "truncate"):
        if step_limit not in STEP_LIMITS:
            raise ValueError(f"step_limit must be one of {STEP_LIMITS}, got {step_limit!r}")
        self.n_agents = n_agents
        self.max_steps = max_steps
        self.step_limit = step_limit
        self._terminate_at_limit = step_limit == "terminate"
        self.single = n_agents == 1
        self.self_code = AGENT if self.single else OTHER
        self.t = 0

    def reset(self, layout: Layout, starts: NDArray[np.int64]) -> None:
        """Start an episode on ``layout`` with agents at ``starts`` ((n_agents, 2))."""
        self.base = layout.grid
        self.canvas = layout.grid.copy()
        self._cols = layout.grid.shape[1]
        self._cells = layout.grid.ravel().tolist()  # Python ints: faster lookups in step()
        self.positions = [(int(r), int(c)) for r, c in starts]
        self.alive = [True] * self.n_agents
        self.events = [MOVED] * self.n_agents
        self.t = 0
        for r, c in self.positions:
            self.canvas[r, c] = self.self_code

    @property
    def done(self) -> bool:
        return not any(self.alive)

    def step(self, actions: Sequence[int]) -> tuple[list[float], list[bool], bool]:
        """Apply one joint action.

        Args:
            actions: one action (0–3) per agent; entries of agents no longer alive are ignored.

        Returns:
            (rewards, terminated, truncated): rewards and terminations per agent (0 and False for
            agents already gone), and whether the step limit cut the episode. With
            ``step_limit="terminate"`` the limit instead terminates every agent still on the grid
            and ``truncated`` stays False.
        """
        if self.single:
            rewards, terminated, truncated = self._step_one(actions[0])
        else:
            rewards, terminated, truncated = self._step_many(actions)
        if truncated and self._terminate_at_limit:
            return rewards, [t or a for t, a in zip(terminated, self.alive, strict=True)], False
        return rewards, terminated, truncated

    def _step_many(self, actions: Sequence[int]) -> tuple[list[float], list[bool], bool]:
        """The several-agent step: collisions resolved, every living agent drawn as OTHER."""
        cols, cells = self._cols, self._cells
        alive = [i for i in range(self.n_agents) if self.alive[i]]
        pos = self.positions
        events = self.events
        target: dict[int, tuple[int, int]] = {}
        for i in alive:
            dr, dc = MOVES[actions[i]]
            r, c = pos[i][0] + dr, pos[i][1] + dc
            if cells[r * cols + c] == WALL:
                target[i], events[i] = pos[i], BUMPED_WALL
            else:
                target[i], events[i] = (r, c), MOVED
        self._resolve_collisions(alive, target)
        rewards = [0.0] * self.n_agents
        terminated = [False] * self.n_agents
        for i in alive:
            r, c = pos[i]
            self.canvas[r, c] = self.base[r, c]
        for i in alive:
            r, c = pos[i] = target[i]
            cell = cells[r * cols + c]
            rewards[i] = STEP_REWARD
            if cell in (GOAL, HOLE):
                rewards[i] += GOAL_REWARD if cell == GOAL else HOLE_REWARD
                events[i] = REACHED_GOAL if cell == GOAL else FELL_IN_HOLE
                terminated[i] = True
                self.alive[i] = False
            else:
                self.canvas[r, c] = OTHER
        self.t += 1
        return rewards, terminated, self.t >= self.max_steps and not self.done

    def _resolve_collisions(self, alive: list[int], target: dict[int, tuple[int, int]]) -> None:
        """Cancel the moves the collision rule forbids, until no more need cancelling."""
        pos = self.positions
        occupant = {pos[i]: i for i in alive}
        changed = True
        while changed:
            changed = False
            claims: dict[tuple[int, int], int] = {}
            for i in alive:
                claims[target[i]] = claims.get(target[i], 0) + 1
            for i in alive:
                if target[i] == pos[i]:
                    continue
                j = occupant.get(target[i])
                contested = claims[target[i]] > 1
                into_stayer = j is not None and target[j] == pos[j]
                swap = j is not None and target[j] == pos[i]
                if contested or into_stayer or swap:
                    target[i] = pos[i]
                    self.events[i] = BLOCKED_BY_AGENT
                    changed = True

    def _step_one(self, action: int) -> tuple[list[float], list[bool], bool]:
        """The one-agent step: no collisions, the canvas holds the agent as AGENT."""
        if not self.alive[0]:
            return [0.0], [False], False
        (r, c) = self.positions[0]
        dr, dc = MOVES[action]
        nr, nc = r + dr, c + dc
        cell = self._cells[nr * self._cols + nc]
        self.t += 1
        if cell == WALL:
            self.events[0] = BUMPED_WALL
            return [float(STEP_REWARD)], [False], self.t >= self.max_steps
        canvas = self.canvas
        canvas[r, c] = self.base[r, c]
        self.positions[0] = (nr, nc)
        canvas[nr, nc] = AGENT  # the last observation shows where the agent ended
        if cell in (GOAL, HOLE):
            self.alive[0] = False
            self.events[0] = REACHED_GOAL if cell == GOAL else FELL_IN_HOLE
            bonus = GOAL_REWARD if cell == GOAL else HOLE_REWARD
            return [float(STEP_REWARD + bonus)], [True], False
        self.events[0] = MOVED
        return [float(STEP_REWARD)], [False], self.t >= self.max_steps

    def view(self, i: int) -> NDArray[np.int8]:
        """Agent ``i``'s full observation *in place*: the canvas with agent i as AGENT.

        An agent that has left the grid is shown on the cell it left from (its last observation).
        With several agents this marks the canvas: call :meth:`unview` once done reading it.
        """
        if not self.single:
            self.canvas[self.positions[i]] = AGENT
        return self.canvas

    def unview(self, i: int) -> None:
        if not self.single:
            r, c = self.positions[i]
            self.canvas[r, c] = OTHER if self.alive[i] else self.base[r, c]

    def full_observation(self, i: int) -> NDArray[np.int8]:
        """A copy of agent ``i``'s full observation ((rows, cols) int8 codes)."""
        try:
            return self.view(i).copy()
        finally:
            self.unview(i)
