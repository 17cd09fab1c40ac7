"""The Gymnasium single-agent view of the same engine, registered as ``crop_marl/<Name>-v0``.

```python
import gymnasium, crop_marl
env = gymnasium.make("crop_marl/Mazes7-v0", observation="radius")
```
Arguments, observation, action, rewards and infos are those of the PettingZoo form
(:mod:`crop_marl.env.parallel_env`) with one agent. The ids are registered with the env's step limit
as ``max_episode_steps``; to raise it pass both: ``make(id, max_steps=150, max_episode_steps=150)``
(Gymnasium's TimeLimit would otherwise cut the episode at the registered limit).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.spaces import Discrete

from . import registry
from . import render as _render
from .core import GridCore
from .crop import ObservationSpec
from .grid import GOAL_REWARD, HOLE_REWARD, STEP_REWARD
from .parallel_env import RENDER_MODES
from .registry import EnvSpec

NAMESPACE = "crop_marl"


class GridEnv(gymnasium.Env):
    """One agent on a holey gridworld or maze; the rules: :mod:`crop_marl.env.parallel_env`."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 4}
    reward_range = (STEP_REWARD + HOLE_REWARD, STEP_REWARD + GOAL_REWARD)

    def __init__(
        self,
        env: str | EnvSpec = "HoleyGrid",
        observation: ObservationSpec = None,
        max_steps: int | None = None,
        random_start: bool = False,
        render_mode: str | None = None,
        step_limit: str = "truncate",
    ):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode must be one of {RENDER_MODES} or None, got {render_mode!r}"
            )
        self.core = GridCore(env, observation, 1, max_steps, random_start, step_limit)
        self.render_mode = render_mode
        self.observation_space = self.core.observation_space
        self.action_space = Discrete(4)
        self._finished = True
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._rng = self.np_random  # this episode's generator, read once (the property costs)
        (first,) = self.core.reset(self._rng, options)
        self._finished = False
        return first, {}

    def step(self, action: Any):
        if self._finished:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        # a 0-d integer array (what SB3's predict returns) is an action too, as in Discrete
        a = action[()] if isinstance(action, np.ndarray) and action.shape == () else action
        if not (isinstance(a, (int, np.integer)) and 0 <= a < 4):
            raise ValueError(f"action must be an integer in 0..3, got {action!r}")
        core = self.core
        reward, terminated, truncated, obs = core.step_one(int(a), self._rng)
        self._finished = terminated or truncated
        return obs, reward, terminated, truncated, core.info(0, terminated, truncated)

    def render(self) -> str | np.ndarray | None:
        if self.render_mode == "ansi":
            return _render.ansi(self.core.world)
        if self.render_mode == "rgb_array":
            return _render.rgb_array(self.core.world)
        return None


def register_all() -> list[str]:
    """Register ``crop_marl/<Name>-v0`` for every one-agent environment of the registry."""
    ids = []
    for name in registry.names():
        entry = registry.entry(name)
        if registry.entry_n_agents(name) != 1:
            continue
        env_id = f"{NAMESPACE}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="crop_marl.env.gym_env:GridEnv",
                kwargs={"env": name},
                max_episode_steps=int(entry.get("max_steps", 100)),
                reward_threshold=registry.threshold(name),
            )
        ids.append(env_id)
    return ids
