"""One-agent grid copies as arrays: the state, step rule and observations of many episodes at once.

:class:`Canvases` holds C copies of one-agent grids with a deterministic observation or RAD (the
batched trainer's rollouts, :mod:`crop_marl.rl.multivec`, and greedy or sampled evaluation,
:mod:`crop_marl.rl.evaluate`): each copy's static cells on a Wall-padded canvas of one shape, its
agent's position as a flat index into it, and its step count. One step of every copy is a few
numpy operations (the engine's one-agent rule, ``GridWorld._step_one``): the move, the cell it
lands on, the reward and whether the episode ends. Observations are read by fancy indexing —
Radius and Action: a window of offsets around each position; Full: the grid with the agent drawn
in; RAD: that grid augmented, every copy's eight draws from its own generator
(:func:`~crop_marl.gridworld.augment.augment_batch`'s, as one compiled loop of
:mod:`crop_marl.rl.fused_rollout`) — or, for other types (e.g. Object),
through a (layout, cell) → observation memo.

Resets are the caller's: it draws the layout and start as the copy's own env would (its
generator, :meth:`~crop_marl.gridworld.core.GridCore.draw_start` or ``reset``) and places them
with :meth:`Canvases.place`. Same layouts, starts and actions give what each copy's
``GridCore`` gives (tests/test_multivec.py, tests/test_evaluate.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..gridworld.augment import FILL, Rad, draws
from ..gridworld.core import GridCore
from ..gridworld.crop import Action, Full, Radius
from ..gridworld.grid import (
    AGENT,
    GOAL,
    GOAL_REWARD,
    HOLE,
    HOLE_REWARD,
    MAX_CODE,
    MOVES,
    STEP_REWARD,
    WALL,
)
from ..gridworld.observation_type import ObservationType
from . import fused_rollout

_DR = np.array([m[0] for m in MOVES], dtype=np.int64)
_DC = np.array([m[1] for m in MOVES], dtype=np.int64)
REWARD_ON = np.full(MAX_CODE + 1, STEP_REWARD, dtype=np.float32)
REWARD_ON[GOAL] += GOAL_REWARD
REWARD_ON[HOLE] += HOLE_REWARD
"""The reward of a step onto a cell, by its code (a Wall: the agent stays, −1)."""
ENDS_ON = np.zeros(MAX_CODE + 1, dtype=bool)
ENDS_ON[[GOAL, HOLE]] = True
"""Whether a step onto a cell, by its code, ends the agent's episode (a Goal or a Hole)."""


def arrays_fit(core: GridCore) -> bool:
    """Whether copies of ``core`` can be stepped as :class:`Canvases`: one agent, and a
    deterministic observation or RAD on grids of one shape (its augmentation drawn from each
    copy's generator, :attr:`Canvases.rngs`)."""
    if core.n_agents != 1:
        return False
    if isinstance(core.observation, Rad):
        return core.one_shape
    return not core.observation.stochastic


def copies_fit(cores: Sequence[GridCore]) -> bool:
    """Whether ``cores`` can be stepped together as one :class:`Canvases`: each fits
    (:func:`arrays_fit`), and RAD copies all augment alike (its draws have no memo to share
    with other types)."""
    if not cores or not all(arrays_fit(core) for core in cores):
        return False
    types = {core.observation for core in cores}
    return len(types) == 1 or not any(isinstance(t, Rad) for t in types)


class Canvases:
    """C one-agent grid copies stepped and observed as arrays (see the module docstring).

    Args:
        cores: the copies' cores, one agent each; their current layout and agent position are
            taken as the copies' state (at their current step).
        memo_of: for each copy, which observation memo it shares (copies of one env may share
            one; default: one memo for all).
        rngs: for each copy, the generator its RAD augmentations draw from (what its env's
            observation would draw from); needed for RAD only, and kept up to date by the caller
            when a copy's episode changes generator (:attr:`rngs`).
        draws: instead of ``rngs``, for each RAD copy its episode's draws known in advance:
            a (max_steps, 8) float64 table whose row t − 1 is what the copy's generator gives
            the observation after step t (an evaluation replays the same episodes, so it can
            draw them once); replaced with :meth:`set_draws` when a copy starts an episode.

    Attributes:
        cores: the copies' cores, in copy order (C of them).
        canvas: (C, PR, PC) int8 each copy's static cells, Wall around them (margin ``m``).
        flat: the canvases as one flat array; base: (C,) int64 where each copy's starts in it.
        pos: (C,) int64 each agent's cell as a flat index of its canvas (row · PC + col).
        t: (C,) int64 steps taken in each copy's episode.
        max_steps: (C,) each copy's step limit; terminate_at_limit: (C,) whether reaching it is a
            termination (``step_limit="terminate"``) rather than a truncation.
        obs_shape, dtype: one copy's observation shape and dtype.
    """

    def __init__(
        self,
        cores: Sequence[GridCore],
        memo_of: Sequence[int] | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
        draws: Sequence[NDArray[np.float64]] | None = None,
    ):
        if not copies_fit(cores):
            raise ValueError(
                "Canvases need at least one core, each of one agent with a "
                "deterministic observation or one RAD on grids of one shape"
            )
        self.cores = list(cores)
        C = self.C = len(self.cores)
        obs_types = {core.observation for core in self.cores}
        obs_type = obs_types.pop() if len(obs_types) == 1 else None
        distinct = {id(core): core for core in self.cores}.values()  # copies may share a core
        shapes = {layout.shape for core in distinct for layout in core.layouts}
        rows, cols = max(s[0] for s in shapes), max(s[1] for s in shapes)
        self.mode, cells, m = _obs_plan(obs_type, shapes)
        self._draws: NDArray[np.float64] | None = None
        if self.mode == "rad":
            if draws is not None and len(draws) == C:
                self._draws = np.stack(draws)
            elif rngs is None or len(rngs) != C:
                raise ValueError(
                    f"RAD copies need one generator or draws table each: {C} copies, "
                    f"rngs={rngs!r}, draws of {None if draws is None else len(draws)}"
                )
            assert isinstance(obs_type, Rad)
            self._rad_plan = obs_type.plan(next(iter(shapes)))
        self.rngs: list[Any] = list(rngs) if rngs is not None else [None] * C
        self.m = m
        self.PR, self.PC = rows + 2 * m, cols + 2 * m
        space = self.cores[0].observation_space
        self.obs_shape, self.dtype = tuple(space.shape), space.dtype
        # the observed cells as flat offsets on the canvas: around the agent's cell (a window)
        # or from the canvas's origin (Full); where a window holds the agent's own cell
        self._offsets = np.array([dr * self.PC + dc for dr, dc in cells], dtype=np.int64)
        self._self_cells = np.array(
            [i for i, cell in enumerate(cells) if cell == (0, 0) and self.mode == "window"],
            dtype=np.intp,
        )
        self._moves = _DR * self.PC + _DC  # each action's move as a flat offset
        self.canvas = np.zeros((C, self.PR, self.PC), dtype=np.int8)
        self.flat = self.canvas.reshape(-1)
        self.base = np.arange(C, dtype=np.int64) * (self.PR * self.PC)
        self.pos = np.zeros(C, dtype=np.int64)
        self.t = np.zeros(C, dtype=np.int64)
        self.max_steps = np.array([core.world.max_steps for core in self.cores], dtype=np.int64)
        terminate = [core.world.step_limit == "terminate" for core in self.cores]
        self.terminate_at_limit = np.array(terminate, dtype=bool)
        self._any_terminate = any(terminate)
        self._layouts: list[Any] = [None] * C
        self._memo_of = list(memo_of) if memo_of is not None else [0] * C
        self._memos: list[dict[Any, NDArray[Any]]] = [{} for _ in range(max(self._memo_of) + 1)]
        for k, core in enumerate(self.cores):
            self.place(k, core.layout, core.world.positions[0])
            self.t[k] = core.world.t

    def flat_cell(self, cell: Any) -> int:
        """A layout's (row, col) as a flat index of the padded canvas."""
        return (int(cell[0]) + self.m) * self.PC + int(cell[1]) + self.m

    def place(self, k: int, layout: Any, start: Any) -> None:
        """Copy ``k`` on ``layout`` at cell ``start`` (layout coordinates), at step 0."""
        if layout is not self._layouts[k]:
            rows, cols = layout.shape
            m = self.m
            self.canvas[k] = 0
            self.canvas[k, m : m + rows, m : m + cols] = layout.grid
            self._layouts[k] = layout
        self.pos[k] = self.flat_cell(start)
        self.t[k] = 0

    def set_draws(self, k: int, table: NDArray[np.float64]) -> None:
        """Copy ``k``'s RAD draws for its new episode (see the ``draws`` argument)."""
        assert self._draws is not None, "these copies draw from generators (rngs)"
        self._draws[k] = table

    def move(
        self, actions: NDArray[Any], copies: NDArray[np.intp] | None = None
    ) -> tuple[NDArray[np.int8], NDArray[np.bool_], NDArray[np.bool_]]:
        """One step of the copies ``copies`` (None: every copy) with (len(copies),) ``actions``.

        Returns:
            (cells, terminated, truncated): (len(copies),) the code of the cell each move led
            onto (a Wall: the agent stayed), and whether the step ended the episode by a
            termination (Goal, Hole, or the limit under ``step_limit="terminate"``) or a
            truncation (the limit). Rewards are ``REWARD_ON[cells]``.
        """
        base, pos = self.base, self.pos
        if copies is not None:
            base, pos = base[copies], pos[copies]
        target = pos + self._moves[actions]
        cells = self.flat[base + target]
        new = np.where(cells != WALL, target, pos)
        if copies is None:
            self.pos = new
            self.t += 1
            t, max_steps, at_limit = self.t, self.max_steps, self.terminate_at_limit
        else:
            self.pos[copies] = new
            self.t[copies] += 1
            t, max_steps = self.t[copies], self.max_steps[copies]
            at_limit = self.terminate_at_limit[copies]
        terminated = ENDS_ON[cells]
        truncated = (t >= max_steps) & ~terminated
        if self._any_terminate:  # step_limit="terminate": the limit ends as a termination
            limit = truncated & at_limit
            terminated, truncated = terminated | limit, truncated & ~limit
        return cells, terminated, truncated

    def observe(self, copies: NDArray[np.intp] | None = None) -> NDArray[Any]:
        """(len(copies), *obs_shape) the copies' observations of their current state (None:
        every copy)."""
        base, pos = self.base, self.pos
        if copies is not None:
            base, pos = base[copies], pos[copies]
        n = len(pos)
        if self.mode == "window":
            out = self.flat[(base + pos)[:, None] + self._offsets]
            out[:, self._self_cells] = AGENT
            return out.reshape(n, *self.obs_shape)
        if self.mode in ("full", "rad"):
            out = self.flat[base[:, None] + self._offsets]
            out[np.arange(n), pos] = AGENT  # no margin: the flat cell is the grid's
            out = out.reshape(n, *self.obs_shape)
            if self.mode == "full":
                return out
            if self._draws is not None:
                which = np.arange(self.C) if copies is None else copies
                steps = self.t[which]
                if np.any(steps == 0):
                    raise ValueError(
                        "a draws table holds the observations after steps, not a reset's"
                    )
                return self._augment(out, self._draws[which, steps - 1])
            rngs = self.rngs if copies is None else [self.rngs[k] for k in copies.tolist()]
            return self._augment(out, draws(rngs))
        out = np.empty((n, *self.obs_shape), dtype=self.dtype)
        for i, k in enumerate(range(self.C) if copies is None else copies.tolist()):
            out[i] = self._memo_observe(k)
        return out

    def _augment(self, grids: NDArray[np.int8], u: NDArray[np.float64]) -> NDArray[np.int8]:
        """RAD's augmentation of ``grids`` (n, rows, cols) by the draws ``u`` (n, 8):
        :func:`~crop_marl.gridworld.augment.augment_drawn` as one compiled loop (the same bits)."""
        ch, cw, h0, hn, w0, wn, _ = self._rad_plan
        out = np.empty_like(grids)
        fused_rollout.augment_into(grids, u, out, (ch, cw), (h0, w0), (hn, wn), FILL)
        return out

    def _memo_observe(self, k: int) -> NDArray[Any]:
        """Copy ``k``'s observation through its (layout, cell) memo."""
        core, layout = self.cores[k], self._layouts[k]
        r, c = divmod(int(self.pos[k]), self.PC)
        pos = (r - self.m, c - self.m)
        memo = self._memos[self._memo_of[k]]
        key = (id(layout.grid), pos)
        obs = memo.get(key) if core.spec.fresh is None else None
        if obs is None:
            canvas = layout.grid.copy()
            canvas[pos] = AGENT
            obs = np.array(core.observation.observe(canvas, pos, None))
            if core.spec.fresh is None:  # a fresh maze is never seen again
                memo[key] = obs
        return obs

    def keep(self, copies: NDArray[np.intp]) -> None:
        """Go on with the copies ``copies`` alone, in that order."""
        idx = copies.tolist()
        self.cores = [self.cores[k] for k in idx]
        self._layouts = [self._layouts[k] for k in idx]
        self._memo_of = [self._memo_of[k] for k in idx]
        self.rngs = [self.rngs[k] for k in idx]
        if self._draws is not None:
            self._draws = self._draws[copies]
        self.canvas = np.ascontiguousarray(self.canvas[copies])
        self.flat = self.canvas.reshape(-1)
        self.C = len(idx)
        self.base = np.arange(self.C, dtype=np.int64) * (self.PR * self.PC)
        for name in ("pos", "t", "max_steps", "terminate_at_limit"):
            setattr(self, name, getattr(self, name)[copies])


def _obs_plan(
    obs_type: ObservationType | None, shapes: set[tuple[int, int]]
) -> tuple[str, list[tuple[int, int]], int]:
    """How the arrays observe: ``("window", cells, margin)`` for Radius and Action, the
    (row, col) deltas of the cells read around the agent and the Wall margin they need;
    ``("full", cells, 0)`` for Full (and RAD without augmentation) on one grid shape, every cell
    from the origin; ``("rad", cells, 0)`` for RAD, the same cells then augmented; else
    ``("memo", [], 0)``."""
    if isinstance(obs_type, Radius):
        pr, pc = obs_type.rho
        cells = [(dr, dc) for dr in range(-pr, pr + 1) for dc in range(-pc, pc + 1)]
        return "window", cells, max(pr, pc)
    if isinstance(obs_type, Action):
        cells = list(obs_type.moves)
        return "window", cells, max(max(abs(dr), abs(dc)) for dr, dc in cells)
    if isinstance(obs_type, (Full, Rad)) and len(shapes) == 1:
        ((rows, cols),) = shapes
        mode = "rad" if isinstance(obs_type, Rad) and obs_type.augment else "full"
        return mode, [(r, c) for r in range(rows) for c in range(cols)], 0
    return "memo", [], 0
