"""The Gymnasium single-agent view of the same engine, registered as ``crop_marl/<Name>-v0``.

```python
import gymnasium, crop_marl
env = gymnasium.make("crop_marl/Mazes7-v0", observation="radius")
```
Arguments, observation, action, rewards and infos are those of the PettingZoo form
(:mod:`crop_marl.gridworld.parallel_env`) with one agent; ``crop_marl/Mazes-v0`` takes the maze
family's ``size``, ``pool_size``, ``pool_seed``, ``generator`` and ``distinct``.

The step limit has one source: through ``gymnasium.make`` it is Gymnasium's ``max_episode_steps``
(registered from the registry's limit; ``Mazes-v0`` has none registered, its limit follows the
size, and the made env's ``spec.max_episode_steps`` says it: 100 for ``size=9``, 300 for 21).
``make(id, max_episode_steps=150)`` alone sets it: a registered wrapper,
:class:`StepLimitFromTimeLimit`, hands the TimeLimit's value to the env, so ``step_limit`` and the
``TimeLimit.truncated`` info keep their meaning at the new limit (``step_limit="terminate"``
terminates there instead of truncating). The env's own ``max_steps`` is for direct construction
(``GridEnv("HoleyGrid", max_steps=150)``); ``make`` refuses it.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.envs.registration import WrapperSpec
from gymnasium.spaces import Discrete
from gymnasium.utils import RecordConstructorArgs
from gymnasium.wrappers import TimeLimit

from . import registry
from . import render as _render
from .core import GridCore
from .grid import GOAL_REWARD, HOLE_REWARD, STEP_REWARD, Layout
from .observations import ObservationSpec
from .parallel_env import (
    ACTION_MEANINGS,
    HUMAN_TILE,
    RENDER_MODES,
    check_render_mode,
    maze_options,
)
from .registry import EnvSpec

NAMESPACE = "crop_marl"


class GridEnv(gymnasium.Env):
    """One agent on a holey gridworld or maze; the rules: :mod:`.parallel_env`.

    Read-only access: :attr:`layout`, :attr:`layout_index`, :attr:`agent_position`,
    :attr:`action_meanings` (through wrappers: ``env.unwrapped.layout``).
    """

    action_meanings: tuple[str, ...] = ACTION_MEANINGS
    """The actions' names in action order, ``("up", "right", "down", "left")``."""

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
        size: int | None = None,
        pool_size: int | None = None,
        pool_seed: int | None = None,
        generator: str | None = None,
        distinct: bool | None = None,
    ):
        check_render_mode(render_mode)
        mazes = maze_options(
            size=size,
            pool_size=pool_size,
            pool_seed=pool_seed,
            generator=generator,
            distinct=distinct,
        )
        self.core = GridCore(env, observation, 1, max_steps, random_start, step_limit, mazes)
        self.render_mode = render_mode
        self.observation_space = self.core.observation_space
        self.action_space = Discrete(4)
        self._finished = True
        self._rng: np.random.Generator | None = None
        self._window: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._rng = self.np_random  # this episode's generator, read once (the property costs)
        (first,) = self.core.reset(self._rng, options)
        self._finished = False
        if self.render_mode == "human":
            self.render()
        return first, self.core.reset_info()

    @property
    def layout(self) -> Layout:
        """The current episode's map (read-only ``grid`` (rows, cols) int8 and ``starts``)."""
        return self.core.layout

    @property
    def layout_index(self) -> int | None:
        """Which of the pool's layouts this episode plays; None for a fresh maze every reset."""
        return self.core.layout_index

    @property
    def agent_position(self) -> tuple[int, int] | None:
        """The agent's (row, col) while it is on the grid; None before a reset and after it left."""
        if self._rng is None or not self.core.world.alive[0]:
            return None
        return self.core.world.positions[0]

    def step(self, action: Any):
        if self._finished:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        # a 0-d integer array (what SB3's predict returns) is an action too, as in Discrete
        a = action[()] if isinstance(action, np.ndarray) and action.shape == () else action
        if not (isinstance(a, (int, np.integer)) and 0 <= a < 4):
            raise ValueError(f"action must be an integer in 0..3, got {action!r}")
        core = self.core
        assert self._rng is not None  # set by reset(), which a finished episode waits for
        reward, terminated, truncated, obs = core.step_one(int(a), self._rng)
        self._finished = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, core.info(0, terminated, truncated)

    def render(self) -> Any:
        """``"ansi"``: the map as text; ``"rgb_array"``: (rows·24, cols·24, 3) uint8;
        ``"human"``: the same in a pygame window (None)."""
        if self.render_mode == "ansi":
            return _render.ansi(self.core.world)
        if self.render_mode == "rgb_array":
            return _render.rgb_array(self.core.world)
        if self.render_mode == "human":
            if self._window is None:
                from .window import Window

                self._window = Window(self.core.spec.name, self.metadata["render_fps"])
            self._window.show(_render.rgb_array(self.core.world, HUMAN_TILE))
        return None

    def close(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None


def make_registered(env: str, **options: Any) -> GridEnv:
    """The entry point of the registered ids: :class:`GridEnv`, refusing a second step limit.

    Raises:
        ValueError: ``max_steps`` given through ``gymnasium.make`` (its limit is
            ``max_episode_steps``).
    """
    if "max_steps" in options:
        raise ValueError(
            f"max_steps={options['max_steps']!r}: through gymnasium.make the step limit is "
            f"Gymnasium's max_episode_steps, e.g. gymnasium.make('{NAMESPACE}/{env}-v0', "
            f"max_episode_steps={options['max_steps']!r})"
        )
    return GridEnv(env, **options)


class StepLimitFromTimeLimit(gymnasium.Wrapper, RecordConstructorArgs):
    """Makes the TimeLimit below it the env's step limit, so there is one source of the limit.

    ``gymnasium.make`` puts it (registered as an additional wrapper) outside its TimeLimit. It
    sets the env's own limit to the TimeLimit's ``max_episode_steps``, so the env ends the episode
    at that step by its own rule (truncated, or terminated with ``step_limit="terminate"``, with
    the ``TimeLimit.truncated`` info), and drops the TimeLimit's extra ``truncated`` flag on a step
    that terminated, as the env's own limit does. Without a TimeLimit it changes nothing.
    """

    def __init__(self, env: gymnasium.Env):
        RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)
        inner: Any = env
        while isinstance(inner, gymnasium.Wrapper):
            if isinstance(inner, TimeLimit):
                unwrapped: Any = self.unwrapped
                unwrapped.core.set_max_steps(inner._max_episode_steps)
                break
            inner = inner.env
        else:
            core = getattr(env.unwrapped, "core", None)
            if core is not None:
                self.env = TimeLimit(env, core.max_steps)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated and not terminated, info


def register_all() -> list[str]:
    """Register ``crop_marl/<Name>-v0`` for every one-agent environment of the registry.

    Builds no pool: a pool's reward threshold comes from its registry entry's ``optimal_return``.
    """
    ids = []
    wrapper = WrapperSpec("StepLimitFromTimeLimit", f"{__name__}:StepLimitFromTimeLimit", kwargs={})
    for name in registry.names():
        if registry.entry_n_agents(name) != 1:
            continue
        env_id = f"{NAMESPACE}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=f"{__name__}:make_registered",
                kwargs={"env": name},
                max_episode_steps=registry.declared_max_steps(name),
                reward_threshold=registry.declared_threshold(name),
                additional_wrappers=(wrapper,),
            )
        ids.append(env_id)
    return ids
