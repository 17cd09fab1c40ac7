"""Vector envs for stable-baselines3 through supersuit, with thin fixes for its known faults.

The stack, one function for training and evaluation alike (:func:`make_vec_env`)::

    GridParallelEnv ─ KeepEndedAgents ─ pettingzoo_env_to_vec_env_v1 ─ concat_vec_envs_v1
        ─ SeededSB3VecEnv ─ TeamMonitor

Every agent of every copy is one slot of the vector env and all slots share one policy
(parameter sharing). Each class below exists because supersuit 3.11.0 (with SB3 2.9 and
PettingZoo 1.27) gets something wrong; each has a test that fails without it (tests/test_vec.py):

- :class:`~crop_marl.gridworld.wrappers.KeepEndedAgents` (the env layer's, so that other
  libraries can use it too) replaces ``black_death_v3``, which tests ``terminations & truncations``
  where it means OR: it adds an all-zero step to every episode and never marks the real last one.
- :class:`SeededSB3VecEnv` replaces supersuit's SB3 wrapper, whose ``seed()`` calls a method the
  concatenated env lacks (so ``PPO(seed=0)`` crashes), which lets copies cloned from one env share
  one random state, and which folds truncation into ``dones`` without ``TimeLimit.truncated``
  (so PPO never bootstraps at the step limit).
- :class:`TeamMonitor` replaces VecMonitor, which counts one episode per agent slot.

``make_vec_env(..., backend="native")`` gives the same vector env without supersuit
(:class:`crop_marl.rl.fastvec.NativeVecEnv` under the same TeamMonitor): same slots, seeding,
observations, rewards, dones and infos, several times faster (bench keys ``vec.native`` and
``vec.supersuit_path``). supersuit stays the default and the
reference that the native backend is tested against (tests/test_fastvec.py).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import supersuit
from stable_baselines3.common.vec_env import VecMonitor
from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper

from ..gridworld.parallel_env import GridParallelEnv
from ..gridworld.wrappers import KeepEndedAgents
from .choices import VEC_BACKENDS as BACKENDS
from .fastvec import NativeVecEnv
from .seeding import ResetSeeds

__all__ = ["KeepEndedAgents", "SeededSB3VecEnv", "TeamMonitor", "make_vec_env"]


class SeededSB3VecEnv(SB3VecEnvWrapper):
    """supersuit's SB3 adapter with working seeding and truncation.

    - ``seed(s)`` is remembered and applied at the next reset, copy i getting ``s + i``; without
      one the first reset draws a seed from OS entropy (:class:`~crop_marl.rl.seeding.ResetSeeds`).
    - Every step sets ``info["TimeLimit.truncated"]`` for slots cut by the step limit (and not
      terminated), so SB3 bootstraps from ``info["terminal_observation"]``.
    """

    def __init__(self, venv: Any):
        super().__init__(venv)
        self._seeds = ResetSeeds(self.num_envs)

    def seed(self, seed: int | None = None) -> list[int | None]:
        return self._seeds.seed(seed)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        base = self._seeds.take(seed)
        observations, self.reset_infos = self.venv.reset(seed=base, options=options)
        return observations

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        # The gymnasium vector env below has no get_attr; SB3 asks for render_mode at start-up.
        if attr_name == "render_mode":
            return [self.render_mode] * self.num_envs
        return super().get_attr(attr_name, indices)

    def step_wait(self):
        observations, rewards, terminations, truncations, infos = self.venv.step_wait()
        dones = np.logical_or(terminations, truncations)
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
        return observations, rewards, dones, infos


class TeamMonitor(VecMonitor):
    """VecMonitor that counts env episodes, not agent slots.

    Slots come in groups of ``agents_per_env`` (one group per env copy). A group's episode ends
    when all its slots are done at once (with :class:`KeepEndedAgents`, exactly when the env's
    episode ends); its ``info["episode"]`` (on the group's first slot) then holds the mean return
    over the agents ``r``, the length in env steps ``l``, and the time ``t``.

    SB3's ``evaluate_policy`` and ``EvalCallback`` wait for an episode on every slot, so on a
    multi-agent vec env they never return: evaluate with :mod:`crop_marl.rl.evaluate` instead.
    """

    def __init__(self, venv: Any, agents_per_env: int):
        super().__init__(venv)
        if venv.num_envs % agents_per_env:
            raise ValueError(f"{venv.num_envs} slots do not split into groups of {agents_per_env}")
        self.agents_per_env = agents_per_env

    def reset(self, seed: int | None = None):
        """SB3's reset; a ``seed`` (gymnasium's spelling) calls ``seed(seed)`` first."""
        if seed is not None:
            self.seed(seed)
        return super().reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.episode_returns += rewards
        self.episode_lengths += 1
        n = self.agents_per_env
        new_infos = list(infos)
        for start in range(0, self.num_envs, n):
            group = slice(start, start + n)
            if not dones[group].all():
                continue
            info = dict(infos[start])
            info["episode"] = {
                "r": float(np.mean(self.episode_returns[group])),
                "l": int(self.episode_lengths[start]),
                "t": round(time.time() - self.t_start, 6),
            }
            new_infos[start] = info
            self.episode_count += 1
            self.episode_returns[group] = 0
            self.episode_lengths[group] = 0
        return obs, rewards, dones, new_infos


def make_vec_env(
    env_options: dict[str, Any],
    n_envs: int = 4,
    seed: int | None = None,
    backend: str = "supersuit",
    critic: str = "observation",
) -> TeamMonitor:
    """The SB3 vector env of ``n_envs`` copies of ``GridParallelEnv(**env_options)``.

    Public as ``crop_marl.make_vec_env``: PettingZoo's own SB3 recipe (supersuit's
    ``pettingzoo_env_to_vec_env_v1`` + ``black_death_v3``) fails on these envs (see the module
    docstring); this is the same stack with those faults fixed, or the native one. Every agent of
    every copy is a slot, and all slots share one policy::

        venv = crop_marl.make_vec_env({"env": "HoleyGrid_2a", "observation": "radius"}, 4, seed=0)
        PPO("MlpPolicy", venv).learn(10_000)

    Args:
        env_options: keyword arguments of
            :class:`~crop_marl.gridworld.parallel_env.GridParallelEnv`.
        n_envs: env copies; the vector env has ``n_envs · n_agents`` slots.
        seed: copy i is reset with ``seed + i`` at the first reset (SB3's ``seed()`` overrides).
        backend: ``"supersuit"`` (the reference) or ``"native"`` (same results, faster).
        critic: ``"state"`` or ``"full"``: the native env also keeps each slot's critic input
            (:class:`~crop_marl.rl.fastvec.NativeVecEnv`'s ``critic_obs``; the batched trainer).
    """
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if critic != "observation" and backend != "native":
        raise ValueError(f"critic {critic!r} needs backend 'native', got backend {backend!r}")
    if backend == "native":
        native = NativeVecEnv(env_options, n_envs, critic=critic)
        if seed is not None:
            native.seed(seed)
        return TeamMonitor(native, agents_per_env=native.n_agents)
    par = GridParallelEnv(**env_options)
    venv = supersuit.pettingzoo_env_to_vec_env_v1(KeepEndedAgents(par))
    venv = supersuit.concat_vec_envs_v1(venv, n_envs, num_cpus=0, base_class="gymnasium")
    sb3 = SeededSB3VecEnv(venv)
    if seed is not None:
        sb3.seed(seed)
    return TeamMonitor(sb3, agents_per_env=par.core.n_agents)
