"""crop_marl: CROP (Compact Reshaped Observation Processing) for multi-agent gridworlds.

Environments::

    import crop_marl
    par = crop_marl.parallel_env("HoleyGrid", observation="radius")   # PettingZoo Parallel
    aec = crop_marl.env("Mazes7", observation="object")                # PettingZoo AEC
    gym = gymnasium.make("crop_marl/Maze7-v0", observation="action")   # Gymnasium, one agent
    venv = crop_marl.make_vec_env({"env": "HoleyGrid_2a"}, n_envs=4)  # SB3 (crop-marl[train])
"""

from __future__ import annotations

from typing import Any

from .gridworld.augment import Rad
from .gridworld.crop import Action, Full, Object, Radius
from .gridworld.grid import Layout, LayoutError, load_layout, parse_layout
from .gridworld.gym_env import GridEnv, register_all
from .gridworld.observations import Composed, make_observation
from .gridworld.parallel_env import GridParallelEnv, env, parallel_env, raw_env
from .gridworld.registry import EnvSpec, get_spec, names
from .gridworld.wrappers import KeepEndedAgents

__version__ = "0.1.0"

GYM_IDS = register_all()

__all__ = [
    "Action",
    "Composed",
    "EnvSpec",
    "Full",
    "GYM_IDS",
    "GridEnv",
    "GridParallelEnv",
    "KeepEndedAgents",
    "Layout",
    "LayoutError",
    "Object",
    "Rad",
    "Radius",
    "env",
    "get_spec",
    "make_vec_env",
    "load_layout",
    "make_observation",
    "names",
    "parallel_env",
    "parse_layout",
    "raw_env",
]


def __getattr__(name: str) -> Any:
    # make_vec_env needs the training extra (SB3, supersuit, torch): imported on first use, so
    # `import crop_marl` stays the environment suite alone
    if name == "make_vec_env":
        try:
            from .rl.vec import make_vec_env
        except ModuleNotFoundError as err:
            raise ModuleNotFoundError(
                "crop_marl.make_vec_env needs the training extra: pip install 'crop-marl[train]'",
                name=err.name,
            ) from err
        return make_vec_env
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
