"""The paper's evaluation protocol, batched: many episodes in lock-step, one policy call a step.

SB3's ``evaluate_policy`` runs one vector slot per episode and counts agent slots as episodes;
here every episode is one env (all its agents), episodes run side by side in as many env copies
as needed, and the observations of every agent still acting in any of them go through the policy
in one batch. 100 stochastic maze episodes thus cost at most ``max_steps`` policy calls.

Episode ``e`` of an evaluation is reset with seed ``seed + e``, and sampled actions are drawn from
torch's generator seeded with ``seed`` (its state restored afterwards, so evaluating never shifts
a training run's own draws): an evaluation is reproducible and every evaluation point of a run
sees the same draws.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .engine import BLOCKED_BY_AGENT, FELL_IN_HOLE, REACHED_GOAL
from .parallel_env import GridParallelEnv

Policy = Callable[[NDArray[Any], bool], NDArray[np.int64]]
"""(batch of observations, deterministic) → (batch,) actions."""

MAX_PARALLEL = 128


def sb3_policy(model: Any) -> Policy:
    """The greedy/sampled action function of an SB3 model."""

    def act(obs: NDArray[Any], deterministic: bool) -> NDArray[np.int64]:
        actions, _ = model.predict(obs, deterministic=deterministic)
        return np.asarray(actions).reshape(-1)

    return act


@dataclass
class EvalResult:
    """Per-episode outcomes of one evaluation.

    Attributes:
        returns: (episodes, n_agents) undiscounted return of each agent.
        success: (episodes, n_agents) whether each agent reached a goal.
        holes: (episodes, n_agents) whether each agent fell in a hole.
        collisions: (episodes,) agent-steps in which a move was blocked by another agent.
        lengths: (episodes,) env steps of each episode.
    """

    returns: NDArray[np.float64]
    success: NDArray[np.bool_]
    holes: NDArray[np.bool_]
    collisions: NDArray[np.int64]
    lengths: NDArray[np.int64]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mean_return(self) -> float:
        """Mean over episodes of the mean over agents."""
        return float(self.returns.mean())

    @property
    def agent_returns(self) -> NDArray[np.float64]:
        """(n_agents,) each agent's mean return."""
        return self.returns.mean(axis=0)

    @property
    def success_rate(self) -> float:
        return float(self.success.mean())

    @property
    def hole_rate(self) -> float:
        return float(self.holes.mean())

    @property
    def collisions_per_episode(self) -> float:
        return float(self.collisions.mean())

    def summary(self) -> dict[str, float]:
        """Flat figures for a metrics row: return, success, holes, collisions, per-agent returns."""
        row = {
            "return": self.mean_return,
            "success": self.success_rate,
            "holes": self.hole_rate,
            "collisions": self.collisions_per_episode,
            "length": float(self.lengths.mean()),
        }
        if self.returns.shape[1] > 1:
            row.update({f"return_agent{i}": float(r) for i, r in enumerate(self.agent_returns)})
        return row


def run_episodes(
    policy: Policy,
    env_options: dict[str, Any],
    episodes: int,
    deterministic: bool,
    seed: int = 0,
    options: list[dict[str, Any]] | None = None,
) -> EvalResult:
    """Play ``episodes`` episodes of ``GridParallelEnv(**env_options)`` with ``policy``.

    Args:
        policy: batched action function (:func:`sb3_policy`).
        env_options: the env's keyword arguments (as for training).
        episodes: how many; run up to ``MAX_PARALLEL`` at a time.
        deterministic: greedy actions (True) or sampled ones.
        seed: episode ``e`` resets with ``seed + e``.
        options: optional reset options per episode (e.g. start cells), ``len == episodes``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if options is not None and len(options) != episodes:
        raise ValueError(f"options has {len(options)} entries for {episodes} episodes")
    import torch  # SB3 samples actions from torch's global generator

    with torch.random.fork_rng(devices=[]):
        torch.random.default_generator.manual_seed(seed)
        return _play(policy, env_options, episodes, deterministic, seed, options)


def _play(
    policy: Policy,
    env_options: dict[str, Any],
    episodes: int,
    deterministic: bool,
    seed: int,
    options: list[dict[str, Any]] | None,
) -> EvalResult:
    first = GridParallelEnv(**env_options)
    n_agents = first.core.n_agents
    copies = [first] + [
        GridParallelEnv(**env_options) for _ in range(min(episodes, MAX_PARALLEL) - 1)
    ]
    returns = np.zeros((episodes, n_agents))
    success = np.zeros((episodes, n_agents), dtype=bool)
    holes = np.zeros((episodes, n_agents), dtype=bool)
    collisions = np.zeros(episodes, dtype=np.int64)
    lengths = np.zeros(episodes, dtype=np.int64)

    running: dict[int, tuple[GridParallelEnv, dict[str, Any]]] = {}  # episode -> (env, obs)
    next_episode = 0

    def start(env: GridParallelEnv) -> None:
        nonlocal next_episode
        e = next_episode
        next_episode += 1
        obs, _ = env.reset(seed=seed + e, options=None if options is None else options[e])
        running[e] = (env, obs)

    for env in copies:
        start(env)
    while running:
        keys = [(e, agent) for e, (env, _) in running.items() for agent in env.agents]
        batch = np.stack([running[e][1][agent] for e, agent in keys])
        actions = policy(batch, deterministic)
        joint: dict[int, dict[str, int]] = {}
        for (e, agent), a in zip(keys, actions, strict=True):
            joint.setdefault(e, {})[agent] = int(a)
        for e in list(running):
            env, _ = running[e]
            obs, rewards, _, _, _ = env.step(joint[e])
            world = env.core.world
            lengths[e] += 1
            for agent, r in rewards.items():
                i = env.agent_index[agent]
                returns[e, i] += r
                event = world.events[i]
                success[e, i] |= event == REACHED_GOAL
                holes[e, i] |= event == FELL_IN_HOLE
                collisions[e] += event == BLOCKED_BY_AGENT
            if env.agents:
                running[e] = (env, obs)
            else:
                del running[e]
                if next_episode < episodes:
                    start(env)
    return EvalResult(returns, success, holes, collisions, lengths)
