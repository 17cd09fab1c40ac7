"""The env copies of every run of a batch stepped as one batch (the batched trainer's rollouts).

:class:`MultiRunVecEnv` takes over S runs' vector envs (each a
:class:`~crop_marl.rl.fastvec.NativeVecEnv` of ``n`` copies under
:class:`~crop_marl.rl.vec.TeamMonitor`, as :func:`~crop_marl.rl.vec.make_vec_env` builds them with
``backend="native"``) once SB3 has reset them, and steps all S · n copies with one call: actions
(S, slots) in; observations (S, slots, *obs_shape), rewards and dones (S, slots) out, and the infos
of the slots that ended (what SB3's episode-info buffer and the timeout bootstrap read).

Same seeds and actions give the same observations, rewards, dones and infos as stepping each run's
own vec env (tests/test_multivec.py), with each copy's own generator drawing what it draws there.
How a step is computed depends on the env:

- **arrays** (one agent, a deterministic observation or RAD): the copies' state is
  :class:`~crop_marl.rl.canvas.Canvases` — cells on one Wall-padded canvas per copy, positions,
  step counts — and one step is a few numpy operations for all copies: the move, the cell it
  lands on, rewards and ends, and the observation by fancy indexing (other types than Radius,
  Action, Full and RAD through a per-run memo of (layout, cell) → observation; RAD's
  augmentation draws from each copy's generator where its env's observation would, the last
  observation of an episode included). A reset draws the
  layout and starts from the copy's generator through
  :meth:`~crop_marl.gridworld.core.GridCore.draw_start`, and a fixed start draws nothing; a
  critic input of its own (``critic = "state"`` or ``"full"``, on grids of one shape) is read off
  the same canvas: the static cells, and the agent's cell while it is on the grid;
- **per copy** (several agents, or another stochastic observation): each run's vec env is
  stepped as before.

After the hand-over the runs' vec envs must not be stepped: their copies' generators live on here,
their worlds do not.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..gridworld.grid import AGENT, GOAL, HOLE
from .canvas import ENDS_ON, REWARD_ON, Canvases, copies_fit
from .fastvec import NativeVecEnv

Ended = tuple[list[int], list[dict[str, Any]]]
"""One run's ended slots of a step: their indices and their infos (TeamMonitor's, ``episode``
included where the copy's episode ended)."""


def array_path(natives: Sequence[NativeVecEnv]) -> bool:
    """Whether :class:`MultiRunVecEnv` steps these vec envs as arrays (one agent, deterministic
    observations or one RAD, :func:`~crop_marl.rl.canvas.copies_fit`; a critic input of their own
    only on grids of one shape) rather than each on its own."""
    cores = [env.core for v in natives for env in v.envs]
    return copies_fit(cores) and all(not v.critic_dim or v.envs[0].core.one_shape for v in natives)


class MultiRunVecEnv:
    """S runs' vec envs stepped as one batch (see the module docstring).

    Args:
        venvs: each run's ``TeamMonitor(NativeVecEnv)``, reset (SB3's ``_setup_learn`` does it),
            all with the same slots and observation shape.
        obs: (S, slots, *obs_shape) what those resets observed (SB3's ``_last_obs`` of each run).

    Attributes:
        obs: (S, slots, *obs_shape) the observations after the last reset or step.
        critic_obs: (S, slots, critic_dim) int8 the critic inputs after the last reset or step,
            as each run's ``NativeVecEnv.critic_obs`` (critic_dim 0 without a critic input).
        arrays: whether the copies are stepped as arrays (else each run's vec env is stepped).
    """

    def __init__(self, venvs: Sequence[Any], obs: NDArray[Any]):
        if not venvs:
            raise ValueError("venvs must hold at least one run's vec env, got none")
        natives = [v.venv for v in venvs]
        for v in natives:
            if not isinstance(v, NativeVecEnv):
                raise ValueError(f"venvs must wrap NativeVecEnv (backend 'native'), got {v!r}")
        first = natives[0]
        for v in natives:
            if v.num_envs != first.num_envs or v.observation_space.shape != first._shape[1:]:
                raise ValueError(
                    "venvs must share slots and observation shape: "
                    f"{v.num_envs} x {v.observation_space.shape} vs "
                    f"{first.num_envs} x {first.observation_space.shape}"
                )
        self.monitors = list(venvs)
        self.natives = natives
        self.S, self.slots = len(natives), first.num_envs
        self.obs_shape = tuple(first.observation_space.shape)
        self.dtype = first.observation_space.dtype
        self.obs = np.asarray(obs)
        if self.obs.shape != (self.S, self.slots, *self.obs_shape):
            raise ValueError(
                f"obs must have shape {(self.S, self.slots, *self.obs_shape)}, got {self.obs.shape}"
            )
        self.critic, self.critic_dim = first.critic, first.critic_dim
        if any((v.critic, v.critic_dim) != (self.critic, self.critic_dim) for v in natives):
            raise ValueError("venvs must share their critic input (critic and critic_dim)")
        self.critic_obs = self._natives_critic()
        self.arrays = array_path(natives)
        if self.arrays:
            self._adopt()

    def _natives_critic(self) -> NDArray[np.int8]:
        """(S, slots, critic_dim) the runs' own vec envs' critic inputs (the per-copy path's)."""
        return np.stack([np.array(v.critic_obs) for v in self.natives])

    # -- the array path: state ----------------------------------------------------------------

    def _adopt(self) -> None:
        """Copy the copies' state (after their reset) into arrays."""
        envs = [env for v in self.natives for env in v.envs]
        self.envs = envs
        cores = [env.core for env in envs]
        # every copy on a canvas of one shape (its cores: grid.cores); one run's copies share a memo
        # RAD's augmentations draw from each copy's own generator, as its env's observation does
        rngs = [env._np_random for env in envs]
        self.grid = Canvases(cores, [k // self.slots for k in range(len(cores))], rngs)
        self.fixed = np.array([core.fixed_start for core in cores], dtype=bool)
        # a fixed start's cell, where a reset puts the copy back without drawing
        self._start = self.grid.pos.copy()
        for k, core in enumerate(cores):
            if self.fixed[k]:
                self._start[k] = self.grid.flat_cell(core.layout.starts[0])
        if self.critic_dim:  # the layout's cells in the canvas, row-major (one shape)
            rows, cols = cores[0].full_space.shape
            m, PC = self.grid.m, self.grid.PC
            grid = [(r + m) * PC + c + m for r in range(rows) for c in range(cols)]
            self._grid_cells = np.array(grid, dtype=np.int64)
            self._grid_cols = cols
        self.returns = np.concatenate([mon.episode_returns for mon in self.monitors])
        self.lengths = np.concatenate([mon.episode_lengths for mon in self.monitors])
        self._t_start = [mon.t_start for mon in self.monitors]

    def _observe_critic(
        self, copies: NDArray[np.intp] | None = None, alive: NDArray[np.bool_] | None = None
    ) -> NDArray[np.int8]:
        """(len(copies), critic_dim) the copies' critic inputs (None: every copy), as
        ``NativeVecEnv`` gives them: ``"state"``, the static cells, a plane that is 1 on the agent's
        cell while it is ``alive`` (None: every copy's agent is) and the agent's one-hot index;
        ``"full"``, the grid with the agent drawn in, all 0 once it has left."""
        g = self.grid
        base, pos = g.base, g.pos
        if copies is not None:
            base, pos = base[copies], pos[copies]
        n, rc = len(pos), len(self._grid_cells)
        grid = g.flat[base[:, None] + self._grid_cells]  # (n, rows·cols) static codes
        r, c = np.divmod(pos, g.PC)
        cell = (r - g.m) * self._grid_cols + (c - g.m)  # the agent's cell in the grid
        on = np.arange(n) if alive is None else np.flatnonzero(alive)
        if self.critic == "full":
            grid[on, cell[on]] = AGENT
            if alive is not None:
                grid[~alive] = 0
            return grid
        out = np.zeros((n, self.critic_dim), dtype=np.int8)
        out[:, :rc] = grid
        out[on, rc + cell[on]] = 1
        out[:, -1] = 1  # agent 0's one-hot index
        return out

    # -- stepping -----------------------------------------------------------------------------

    def step(
        self, actions: NDArray[Any], full_infos: bool = False
    ) -> tuple[NDArray[Any], NDArray[np.float32], NDArray[np.bool_], list[Any]]:
        """One step of every copy of every run.

        Args:
            actions: (S, slots) integer actions.
            full_infos: return every slot's info (as each run's vec env does), not only the
                ended slots' (slower; for tests and callers that read them all).

        Returns:
            (obs, rewards, dones, infos): (S, slots, *obs_shape) observations (a reset's first
            observation where a copy's episode ended), (S, slots) float32 rewards and bool dones,
            and per run either its :data:`Ended` slots or (``full_infos``) its list of infos.
        """
        actions = np.asarray(actions)
        if actions.shape != (self.S, self.slots):
            raise ValueError(
                f"actions must have shape {(self.S, self.slots)} (runs, slots), got {actions.shape}"
            )
        if not self.arrays:
            stepped = self._step_each(actions, full_infos)
            if self.critic_dim:
                self.critic_obs = self._natives_critic()
            return stepped
        # the engine's one-agent step (GridWorld._step_one) for every copy at once
        cell, terminated, truncated = self.grid.move(actions.reshape(-1))
        rewards = REWARD_ON[cell]
        dones = terminated | truncated
        obs = self.grid.observe()
        # an agent leaves the grid on a Goal or a Hole (not at the step limit)
        critic = self._observe_critic(alive=~ENDS_ON[cell]) if self.critic_dim else None
        self.returns += rewards
        self.lengths += 1
        ended = np.flatnonzero(dones)
        S, n = self.S, self.slots
        ended_infos: list[dict[str, Any]] = []
        if len(ended):
            ended_infos = self._end(ended, cell[ended], truncated[ended], obs[ended])
            obs[ended] = self.grid.observe(ended)
            if critic is not None:
                for info, last in zip(ended_infos, critic[ended], strict=True):
                    info["terminal_critic_observation"] = last
                critic[ended] = self._observe_critic(ended)
        self.obs = obs.reshape(S, n, *self.obs_shape)
        if critic is not None:
            self.critic_obs = critic.reshape(S, n, self.critic_dim)
        out_rewards, out_dones = rewards.reshape(S, n), dones.reshape(S, n)
        if full_infos:
            infos: list[Any] = [[_running_info() for _ in range(n)] for _ in range(S)]
            for k, info in zip(ended.tolist(), ended_infos, strict=True):
                infos[k // n][k % n] = info
        else:
            infos = [([], []) for _ in range(S)]
            for k, info in zip(ended.tolist(), ended_infos, strict=True):
                slots, run_infos = infos[k // n]
                slots.append(k % n)
                run_infos.append(info)
        return self.obs, out_rewards, out_dones, infos

    def _end(
        self,
        ended: NDArray[np.intp],
        cells: NDArray[np.int8],
        truncated: NDArray[np.bool_],
        last: NDArray[Any],
    ) -> list[dict[str, Any]]:
        """The copies ``ended`` ended their episodes on ``cells``: their infos (as NativeVecEnv
        and TeamMonitor give them), then each copy's reset, drawn from its generator."""
        fixed = self.fixed[ended]
        grid = self.grid
        grid.pos[ended] = np.where(fixed, self._start[ended], grid.pos[ended])
        grid.t[ended] = 0
        now = time.time()
        infos = []
        rows = zip(
            ended.tolist(),
            cells.tolist(),
            truncated.tolist(),
            fixed.tolist(),
            self.returns[ended].tolist(),
            self.lengths[ended].tolist(),
            strict=True,
        )
        for i, (k, cell, cut, is_fixed, ret, length) in enumerate(rows):
            info: dict[str, Any] = {
                "is_success": cell == GOAL,
                "fell_in_hole": cell == HOLE,
                "TimeLimit.truncated": cut,
                "terminal_observation": last[i],
            }
            core = grid.cores[k]
            if not is_fixed:
                layout, starts = core.draw_start(self.envs[k]._np_random)
                grid.place(k, layout, starts[0])
                info.update(core.reset_info())
            s = k // self.slots
            info["episode"] = {"r": ret, "l": length, "t": round(now - self._t_start[s], 6)}
            self.monitors[s].episode_count += 1
            infos.append(info)
        self.returns[ended] = 0
        self.lengths[ended] = 0
        return infos

    def _step_each(
        self, actions: NDArray[Any], full_infos: bool
    ) -> tuple[NDArray[Any], NDArray[np.float32], NDArray[np.bool_], list[Any]]:
        """The per-copy path: each run's own vec env."""
        S, n = self.S, self.slots
        obs = np.empty((S, n, *self.obs_shape), dtype=self.dtype)
        rewards = np.empty((S, n), dtype=np.float32)
        dones = np.empty((S, n), dtype=bool)
        out: list[Any] = []
        for s, venv in enumerate(self.monitors):
            o, r, d, infos = venv.step(actions[s])
            obs[s], rewards[s], dones[s] = o, r, d
            if full_infos:
                out.append(infos)
            else:
                ended = np.flatnonzero(d).tolist()
                out.append((ended, [infos[i] for i in ended]))
        self.obs = obs
        return obs, rewards, dones, out

    # -- the batch ----------------------------------------------------------------------------

    def keep(self, runs: list[int]) -> None:
        """Go on with the runs ``runs`` alone (in that order; e.g. after others ended)."""
        self.monitors = [self.monitors[s] for s in runs]
        self.natives = [self.natives[s] for s in runs]
        self.obs = self.obs[runs]
        self.critic_obs = self.critic_obs[runs]
        old_S, self.S = self.S, len(runs)
        if not self.arrays:
            return
        n = self.slots
        copies = np.array([s * n + j for s in runs for j in range(n)], dtype=np.intp)
        self.envs = [self.envs[k] for k in copies]
        self._t_start = [self._t_start[s] for s in runs]
        self.grid.keep(copies)
        self.fixed, self._start = self.fixed[copies], self._start[copies]
        self.returns, self.lengths = self.returns[copies], self.lengths[copies]
        assert old_S >= self.S


def _running_info() -> dict[str, Any]:
    """The info of a one-agent slot whose episode goes on (as the env gives it)."""
    return {"is_success": False, "fell_in_hole": False, "TimeLimit.truncated": False}
