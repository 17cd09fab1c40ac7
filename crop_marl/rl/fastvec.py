"""A native SB3 vector env over :class:`~crop_marl.gridworld.parallel_env.GridParallelEnv` copies.

``make_vec_env(..., backend="native")`` builds it; it does in one class what the supersuit stack
of :mod:`crop_marl.rl.vec` does in four (``KeepEndedAgents`` → ``pettingzoo_env_to_vec_env_v1`` →
``concat_vec_envs_v1`` → ``SeededSB3VecEnv``), with the same results:

- slots are copies × agents, copy-major: slot ``k · n_agents + j`` is agent ``j`` of copy ``k``;
- an agent that has ended reports, until its episode ends, a zero observation, reward 0,
  ``done=True`` and an info holding only ``TimeLimit.truncated=False`` (the project's
  KeepEndedAgents, a correct black death); a copy resets once all its agents have ended, and then
  every slot of the copy gets ``info["terminal_observation"]``;
- ``info["TimeLimit.truncated"]`` is set on every slot: truncated by the step limit and not
  terminated, so SB3 bootstraps there;
- ``seed(s)`` applies at the next reset, copy ``k`` getting ``s + k``; without a seed the first
  reset draws one from OS entropy, so copies never share a random state.

- with ``critic="state"`` or ``"full"`` (the batched trainer's critics, see
  :data:`~crop_marl.rl.choices.CRITICS`) it also keeps :attr:`NativeVecEnv.critic_obs`, what each
  slot's critic reads after the last reset or step: ``state()`` of the slot's copy flattened, then
  the agent's one-hot index (``"state"``); or the agent's full observation flattened (``"full"``,
  zeros once the agent has ended, as its observation). Where ``terminal_observation`` is set, the
  info also holds ``terminal_critic_observation``, the critic's input at the episode's end.

Same seed and actions give the same observations, rewards, dones and infos as the supersuit stack
(tests/test_fastvec.py); it is only faster, because it steps each copy once through its Parallel
API and writes straight into the batch, with none of supersuit's per-step space dispatch, dict
conversions and AEC-free-but-general concatenation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from ..gridworld.parallel_env import GridParallelEnv
from .choices import CRITICS
from .seeding import ResetSeeds


class NativeVecEnv(VecEnv):
    """``n_envs`` copies of ``GridParallelEnv(**env_options)`` as one SB3 VecEnv of
    ``n_envs · n_agents`` slots (see the module docstring for the semantics).

    Args:
        env_options: keyword arguments of
            :class:`~crop_marl.gridworld.parallel_env.GridParallelEnv`.
        n_envs: env copies.
        critic: ``"observation"`` (no critic input kept) or ``"state"`` / ``"full"``: keep
            :attr:`critic_obs` ((slots, critic_dim) int8, overwritten by each reset and step).
    """

    def __init__(self, env_options: dict[str, Any], n_envs: int, critic: str = "observation"):
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if critic not in CRITICS:
            raise ValueError(f"critic must be one of {CRITICS}, got {critic!r}")
        self.envs = [GridParallelEnv(**env_options) for _ in range(n_envs)]
        first = self.envs[0]
        self.agents = first.possible_agents
        self.n_agents = len(self.agents)
        self._slots = n_envs * self.n_agents  # VecEnv.__init__ asks get_attr before num_envs
        space = first.observation_space(self.agents[0])
        super().__init__(self._slots, space, first.action_space(self.agents[0]))
        self._shape = (self.num_envs, *space.shape)
        self._dtype = space.dtype
        self._zeros = np.zeros(space.shape, dtype=space.dtype)
        self._actions: list[int] = []
        self._seeds = ResetSeeds(n_envs)
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        self.critic = critic
        core = first.core
        if critic == "state":
            self._state_size = int(np.prod(core.state_space.shape))
            self.critic_dim = self._state_size + self.n_agents
        elif critic == "full":
            self.critic_dim = int(np.prod(core.full_space.shape))
        else:
            self.critic_dim = 0
        self.critic_obs = np.zeros((self.num_envs, self.critic_dim), dtype=np.int8)
        if critic == "state":  # the one-hot agent index: constant per slot
            for k in range(n_envs):
                for j in range(self.n_agents):
                    self.critic_obs[k * self.n_agents + j, self._state_size + j] = 1

    # -- the critic's inputs ------------------------------------------------------------------

    def _observe_critic(self, k: int) -> None:
        """Write copy ``k``'s critic inputs into its rows of :attr:`critic_obs`."""
        env, n = self.envs[k], self.n_agents
        rows = self.critic_obs[k * n : (k + 1) * n]
        if self.critic == "state":
            rows[:, : self._state_size] = env.core.state().reshape(1, -1)
        else:
            world = env.core.world
            for j in range(n):
                if world.alive[j]:
                    rows[j] = world.full_observation(j).reshape(-1)
                else:
                    rows[j] = 0

    def _critic_terminal(self, k: int, infos: list[dict[str, Any]]) -> None:
        """Copy ``k``'s critic inputs at its episode's end, into its slots' infos."""
        self._observe_critic(k)
        n = self.n_agents
        for j in range(n):
            infos[k * n + j]["terminal_critic_observation"] = self.critic_obs[k * n + j].copy()

    # -- seeding and reset --------------------------------------------------------------------

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Remember ``seed`` for the next reset (copy k gets ``seed + k``); returns those seeds."""
        return self._seeds.seed(seed)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> np.ndarray:
        base = self._seeds.take(seed)
        obs = np.empty(self._shape, dtype=self._dtype)
        n, agents = self.n_agents, self.agents
        infos: list[dict[str, Any]] = []
        for k, env in enumerate(self.envs):
            first, reset_infos = env.reset(seed=None if base is None else base + k, options=options)
            for j, agent in enumerate(agents):
                obs[k * n + j] = first[agent]
                infos.append(reset_infos.get(agent, {}))
            if self.critic_dim:
                self._observe_critic(k)
        self.reset_infos = infos
        return obs

    # -- stepping -----------------------------------------------------------------------------

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs).tolist()

    def step_wait(self):
        actions, n, agents = self._actions, self.n_agents, self.agents
        critic = self.critic_dim > 0
        obs = np.empty(self._shape, dtype=self._dtype)
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict[str, Any]] = [{}] * self.num_envs
        for k, env in enumerate(self.envs):
            base = k * n
            if n == 1:  # the common case, without the loops over agents
                agent = agents[0]
                o, r, te, tr, inf = env.step({agent: actions[base]})
                info = inf[agent]
                terminated, truncated = te[agent], tr[agent]
                rewards[base] = r[agent]
                if terminated or truncated:
                    dones[base] = True
                    info["terminal_observation"] = o[agent]
                    if critic:
                        self._observe_critic(k)
                        info["terminal_critic_observation"] = self.critic_obs[base].copy()
                    first, reset_infos = env.reset()
                    info.update(reset_infos.get(agent, {}))  # supersuit merges them in too
                    obs[base] = first[agent]
                else:
                    obs[base] = o[agent]
                info["TimeLimit.truncated"] = truncated and not terminated
                infos[base] = info
                if critic:
                    self._observe_critic(k)
                continue
            o, r, te, tr, inf = env.step(
                {a: actions[base + env.agent_index[a]] for a in env.agents}
            )
            episode_over = not env.agents
            cut = [False] * n
            for j, agent in enumerate(agents):
                slot = base + j
                if agent in o:
                    info = inf[agent]
                    terminated, truncated = te[agent], tr[agent]
                    cut[j] = truncated and not terminated
                    rewards[slot] = r[agent]
                    dones[slot] = terminated or truncated
                    last = o[agent]
                else:  # ended earlier in this episode
                    info = {}
                    dones[slot] = True
                    last = self._zeros.copy()
                if episode_over:
                    info["terminal_observation"] = last
                else:
                    obs[slot] = last
                infos[slot] = info
            if episode_over and critic:
                self._critic_terminal(k, infos)
            if episode_over:
                first, reset_infos = env.reset()
                for j, agent in enumerate(agents):
                    obs[base + j] = first[agent]
                    infos[base + j].update(reset_infos.get(agent, {}))
            for j in range(n):
                infos[base + j]["TimeLimit.truncated"] = cut[j]
            if critic:
                self._observe_critic(k)
        return obs, rewards, dones, infos

    # -- the rest of SB3's VecEnv interface ----------------------------------------------------

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _slot_indices(self, indices: VecEnvIndices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the copy each slot belongs to."""
        n = self.n_agents
        slots = range(self._slots) if indices is None else self._slot_indices(indices)
        return [getattr(self.envs[i // n], attr_name) for i in slots]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for k in sorted({i // self.n_agents for i in self._slot_indices(indices)}):
            setattr(self.envs[k], attr_name, value)

    def env_method(
        self,
        method_name: str,
        *method_args: Any,
        indices: VecEnvIndices = None,
        **method_kwargs: Any,
    ) -> list[Any]:
        """Calls the method once per copy; each slot gets its copy's result."""
        results: dict[int, Any] = {}
        out = []
        for i in self._slot_indices(indices):
            k = i // self.n_agents
            if k not in results:
                results[k] = getattr(self.envs[k], method_name)(*method_args, **method_kwargs)
            out.append(results[k])
        return out

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._slot_indices(indices))


__all__ = ["NativeVecEnv"]
