"""The envs a run is evaluated on, resolved once: options, protocol, threshold and spaces."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..gridworld.core import GridCore
from ..gridworld.observation_type import ObservationType
from ..gridworld.observations import observation_params
from ..gridworld.registry import Protocol
from .config import EvalTarget, RunConfig

VALIDATION = "validation"
"""The label of the training env's evaluations (metrics columns ``validation/...``)."""


@dataclass(frozen=True)
class ResolvedTarget:
    """An env a run is evaluated on, resolved once (:func:`resolve_target`).

    Attributes:
        label: ``validation`` for the training env, else the target's label (``HoleyGrid@4a``).
        options: the env's keyword arguments (as :func:`~crop_marl.rl.evaluate.run_episodes`
            and ``GridParallelEnv`` take them).
        protocol: the env's own evaluation protocol (the registry's).
        episodes, deterministic: the run's protocol on it: the config's overrides, else the env's.
        threshold: the env's solved bar (a pool's: the mean over its layouts).
        n_agents, max_steps: the env's agent count and step limit, defaults filled in.
        step_limit: what reaching ``max_steps`` is (``truncate`` or ``terminate``).
        is_pool: the env draws its layout from a pool.
        observation: the observation type, its env-dependent defaults filled in.
        observation_space: what a policy acting on the env must take.
    """

    label: str
    options: dict[str, Any]
    protocol: Protocol
    episodes: int
    deterministic: bool
    threshold: float
    n_agents: int
    max_steps: int
    step_limit: str
    is_pool: bool
    observation: ObservationType
    observation_space: Any

    def unfit(self, model_space: Any) -> str | None:
        """None when a policy for ``model_space`` can act on this env, else the reason."""
        space = self.observation_space
        if model_space.shape != space.shape:
            return (
                f"{self.label}: observation shape {space.shape} != the policy's {model_space.shape}"
            )
        if not (
            np.array_equal(model_space.low, space.low)
            and np.array_equal(model_space.high, space.high)
        ):
            return f"{self.label}: observation bounds differ from the policy's"
        return None

    def to_json(self) -> dict[str, Any]:
        """The facts config.json records about it (``targets``), for reports to read back."""
        return {
            "label": self.label,
            "env": str(self.options["env"]),
            "n_agents": self.n_agents,
            "random_start": bool(self.options["random_start"]),
            "max_steps": self.max_steps,
            "step_limit": self.step_limit,
            "threshold": self.threshold,
            "episodes": self.episodes,
            "deterministic": self.deterministic,
            "is_pool": self.is_pool,
            "observation": self.observation.describe(),
            "observation_params": observation_params(self.observation),
        }


def resolve_target(
    config: RunConfig, target: str | dict[str, Any] | EvalTarget | None = None
) -> ResolvedTarget:
    """The env ``target`` of ``config``'s run with its options, protocol, threshold and spaces.

    Args:
        target: an evaluating env (what :meth:`EvalTarget.parse` takes); None: the training env
            (label ``validation``, the training observation).

    Raises:
        ValueError: an unknown env or a bad option (naming it).
    """
    if target is None:
        label, options = VALIDATION, config.env_options()
    else:
        parsed = EvalTarget.parse(target)
        label, options = parsed.label, config.target_options(parsed)
    core = GridCore(**options)
    protocol = core.spec.protocol
    det = config.eval_deterministic
    return ResolvedTarget(
        label=label,
        options=options,
        protocol=protocol,
        episodes=config.eval_episodes or protocol.episodes,
        deterministic=protocol.deterministic if det is None else det,
        threshold=float(core.spec.threshold),
        n_agents=core.n_agents,
        max_steps=core.max_steps,
        step_limit=core.step_limit,
        is_pool=core.spec.is_pool,
        observation=core.observation,
        observation_space=core.observation_space,
    )


def resolve_targets(config: RunConfig) -> list[ResolvedTarget]:
    """The training env's target (``validation``), then each evaluating env's, in order."""
    return [resolve_target(config), *(resolve_target(config, t) for t in config.targets())]
