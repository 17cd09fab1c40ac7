"""Wrappers around a Parallel env for trainers that need every agent in every step.

:class:`KeepEndedAgents` (a correct "black death") keeps an agent that has reached a goal or a hole
in the step dicts until the whole episode ends: what SB3's vector envs (through supersuit) and
libraries with a fixed set of agents per step need. TorchRL (``done_on_any=False,
use_mask=True``) and RLlib (agents leave an episode) handle leaving agents themselves
(examples/torchrl_ppo.py, examples/rllib_ppo.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper


class KeepEndedAgents(BaseParallelWrapper):
    """Keeps every agent in the dicts until the whole episode ends (a correct black death).

    An agent that has ended reports, at every later step, a zero observation, reward 0 and
    ``terminated=True`` — so its real last step is the one marked done, no value is bootstrapped
    through the zeros, and the width of a vector env stays fixed. Its actions are ignored. The
    episode ends (``agents`` empty) when every agent has ended; ``state()`` is the env's.
    """

    def __init__(self, env: ParallelEnv):
        super().__init__(env)
        self._zeros = {a: np.zeros_like(env.observation_space(a).low) for a in env.possible_agents}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.agents = self.env.possible_agents[:]
        return obs, infos

    def step(self, actions: dict[str, Any]):
        live = self.env.agents
        obs, rew, term, trunc, infos = self.env.step({a: actions[a] for a in live})
        for agent in self.possible_agents:
            if agent not in obs:
                obs[agent] = self._zeros[agent]
                rew[agent], term[agent], trunc[agent], infos[agent] = 0.0, True, False, {}
        self.agents = self.possible_agents[:] if self.env.agents else []
        return obs, rew, term, trunc, infos
