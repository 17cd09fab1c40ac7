"""The paper's evaluation protocol, batched: many episodes in lock-step, one policy call a step.

SB3's ``evaluate_policy`` runs one vector slot per episode and counts agent slots as episodes;
here every episode is one env (all its agents), episodes run side by side in as many env copies
as needed, and the observations of every agent still acting in any of them go through the policy
in one batch. 100 stochastic maze episodes thus cost at most ``max_steps`` policy calls.

Episode ``e`` of an evaluation is reset with seed ``seed + e``, and sampled actions are drawn from
torch's generator seeded with ``seed`` (its state restored afterwards, so evaluating never shifts
a training run's own draws): an evaluation is reproducible and every evaluation point of a run
sees the same draws.

Episodes are played on :class:`~crop_marl.gridworld.core.GridCore` copies, the state and
observation logic the Parallel env wraps, without its per-step dicts and infos: the same episodes as
through ``GridParallelEnv``'s API (its generator seeded the same way and drawn from in the same
order;
tests/test_evaluate.py checks them against a plain loop over that API), about twice as fast. With
one agent, a deterministic observation or RAD, and no recorder, the cores are only
reset: the episodes step as :class:`~crop_marl.rl.canvas.Canvases`, all of them in a few numpy
operations a step, with the same policy batches in the same order, so the same draws and outcomes
(tests/test_evaluate.py); on 100 maze episodes that is most of an evaluation's time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium.utils import seeding
from numpy.typing import NDArray

from ..gridworld.core import GridCore
from ..gridworld.engine import BLOCKED_BY_AGENT, FELL_IN_HOLE, REACHED_GOAL, GridWorld
from ..gridworld.grid import GOAL, HOLE
from .canvas import REWARD_ON, Canvases, arrays_fit

Policy = Callable[[NDArray[Any], bool], NDArray[np.int64]]
"""(batch of observations, deterministic) → (batch,) actions. A policy with an ``n_agents``
attribute (:func:`sb3_policy` of :class:`~crop_marl.rl.algorithms.AgentModels`) acts per agent
and is called with a third argument, the (batch,) agent index of each observation."""
Recorder = Callable[[int, GridWorld], None]
"""Called with (episode index, world) after each reset and each step, e.g. to make a video."""

MAX_PARALLEL = 128


def sb3_policy(model: Any) -> Policy:
    """The greedy/sampled action function of an SB3 actor-critic model.

    The same actions, from the same torch draws, as ``model.predict`` on a batch, through the
    policy's public ``get_distribution``: ``predict``'s per-call space checks and reshapes were a
    large share of a 100-episode batch (bench key ``eval_seconds_per_evaluation.Mazes7``). Making
    it puts the policy in evaluation mode.
    """
    from .algorithms import AgentModels

    if isinstance(model, AgentModels):
        return _agent_policy([sb3_policy(m) for m in model.models])
    policy = model.policy
    policy.set_training_mode(False)  # as predict() does; nothing trains while this is in use
    device = policy.device
    layers = _mlp_actor(policy)
    if layers is not None:
        return _lean_act(layers, device)

    def act(obs: NDArray[Any], deterministic: bool) -> NDArray[np.int64]:
        with torch.no_grad():
            dist = policy.get_distribution(torch.as_tensor(obs, device=device))
            actions = dist.get_actions(deterministic=deterministic)
        return actions.cpu().numpy().reshape(-1)

    return act


def _mlp_actor(policy: Any) -> list[tuple[torch.Tensor, torch.Tensor, bool]] | None:
    """The actor of an SB3 ``MlpPolicy`` over a flat Box observation with Discrete actions as
    (weight, bias, tanh after it) per Linear layer; None for any other policy (which then acts
    through ``get_distribution``)."""
    from gymnasium.spaces import Box, Discrete
    from stable_baselines3.common.torch_layers import FlattenExtractor

    fits = (
        isinstance(policy.action_space, Discrete)
        and isinstance(policy.observation_space, Box)
        and type(policy.pi_features_extractor) is FlattenExtractor
        and isinstance(policy.action_net, torch.nn.Linear)
    )
    if not fits:
        return None
    modules = list(policy.mlp_extractor.policy_net) + [policy.action_net]
    layers: list[tuple[torch.Tensor, torch.Tensor, bool]] = []
    for module in modules:
        if isinstance(module, torch.nn.Linear) and module.bias is not None:
            layers.append((module.weight, module.bias, False))
        elif type(module) is torch.nn.Tanh and layers and not layers[-1][2]:
            layers[-1] = (*layers[-1][:2], True)
        else:
            return None
    return layers


def _lean_act(
    layers: list[tuple[torch.Tensor, torch.Tensor, bool]], device: torch.device
) -> Policy:
    """``get_distribution(obs).get_actions(deterministic)`` of an MLP actor with the same torch
    operations in the same order — ``obs.float()`` (SB3's preprocessing of a Box), the Linear and
    Tanh layers, torch's ``Categorical``: logits normalised by their logsumexp, softmax, then
    argmax or one multinomial draw per row — without the module calls and distribution objects
    around them, so the same bits and draws (tests/test_evaluate.py) at a fraction of the cost:
    an evaluation's policy calls carry ~100 rows each, where that overhead is most of a call."""

    def act(obs: NDArray[Any], deterministic: bool) -> NDArray[np.int64]:
        with torch.no_grad():
            x = torch.as_tensor(obs, device=device).float().flatten(1)
            for weight, bias, tanh in layers:
                x = torch.nn.functional.linear(x, weight, bias)
                if tanh:
                    x = torch.tanh(x)
            probs = torch.softmax(x - x.logsumexp(dim=-1, keepdim=True), dim=-1)
            if deterministic:
                actions = torch.argmax(probs, dim=1)
            else:
                actions = torch.multinomial(probs, 1, True).T
        return actions.cpu().numpy().reshape(-1)

    return act


def _agent_policy(acts: list[Policy]) -> Policy:
    """A per-agent policy: agent j's observations go through ``acts[j]``."""

    def act(obs: NDArray[Any], deterministic: bool, agents: NDArray[np.int64]) -> NDArray[np.int64]:
        out = np.zeros(len(obs), dtype=np.int64)
        for j, agent_act in enumerate(acts):
            rows = np.flatnonzero(agents == j)
            if len(rows):
                out[rows] = agent_act(obs[rows], deterministic)
        return out

    act.n_agents = len(acts)  # type: ignore[attr-defined]
    return act


def policy_agents(policy: Policy) -> int | None:
    """The agent count a per-agent policy was trained for (None: one policy for any count)."""
    return getattr(policy, "n_agents", None)


def check_agent_count(policy: Policy, n_agents: int, where: str) -> None:
    """A per-agent policy acts only with its own agent count.

    Raises:
        ValueError: naming both counts.
    """
    trained = policy_agents(policy)
    if trained is not None and trained != n_agents:
        raise ValueError(
            f"{where} has {n_agents} agent(s), but the policy has one network per agent for "
            f"{trained} (trained with shared_parameters false); evaluate it with {trained} agents"
        )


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
    record: Recorder | None = None,
) -> EvalResult:
    """Play ``episodes`` episodes of ``GridParallelEnv(**env_options)`` with ``policy``.

    Args:
        policy: batched action function (:func:`sb3_policy`).
        env_options: the env's keyword arguments (as for training).
        episodes: how many; run up to ``MAX_PARALLEL`` at a time.
        deterministic: greedy actions (True) or sampled ones.
        seed: episode ``e`` resets with ``seed + e``.
        options: optional reset options per episode (e.g. start cells), ``len == episodes``.
        record: sees every episode's world after its reset and after each of its steps
            (:class:`crop_marl.rl.video.EpisodeRecorder`); it must not change the world.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if options is not None and len(options) != episodes:
        raise ValueError(f"options has {len(options)} entries for {episodes} episodes")
    with torch.random.fork_rng(devices=[]):  # SB3 samples actions from torch's global generator
        torch.random.default_generator.manual_seed(seed)
        return _play(policy, env_options, episodes, deterministic, seed, options, record)


@dataclass
class _Episode:
    """One episode in progress on its own core: who still acts, what each of them sees, and the
    outcome so far (Python lists: numpy item updates cost more than the step itself)."""

    index: int
    core: GridCore
    rng: np.random.Generator
    acting: list[int]
    obs: list[NDArray[Any]]  # one per acting agent, in the order of ``acting``
    returns: list[float]
    success: list[bool]
    holes: list[bool]
    collisions: int = 0
    length: int = 0


def start_episode(
    core: GridCore, e: int, seed: int, options: list[dict[str, Any]] | None
) -> _Episode:
    """Reset ``core`` for episode ``e`` exactly as ``GridParallelEnv.reset(seed=seed + e)``."""
    rng, _ = seeding.np_random(seed + e)
    obs = core.reset(rng, None if options is None else options[e])
    n = core.n_agents
    return _Episode(e, core, rng, list(range(n)), obs, [0.0] * n, [False] * n, [False] * n)


def eval_cores(env_options: dict[str, Any], count: int) -> list[GridCore]:
    """``count`` cores of the env, kept between evaluations: a reset rebuilds all of a core's
    episode state, and building 100 of them is a cost every evaluation would pay again (bench key
    ``eval_seconds_per_evaluation.Mazes7``)."""
    key = options_key(env_options)
    cores = _CORES.pop(key, [])
    core_options = {k: v for k, v in env_options.items() if k != "render_mode"}
    cores += [GridCore(**core_options) for _ in range(count - len(cores))]
    _CORES[key] = cores
    while len(_CORES) > _CORES_KEPT:
        _CORES.pop(next(iter(_CORES)))
    return cores[:count]


def options_key(env_options: dict[str, Any]) -> tuple[Any, ...]:
    """An env's options as a hashable key (unhashable values by their repr): equal options,
    equal keys."""
    return tuple((k, v if _hashable(v) else repr(v)) for k, v in sorted(env_options.items()))


def _hashable(value: Any) -> bool:
    try:
        hash(value)
    except TypeError:
        return False
    return True


_CORES: dict[tuple[Any, ...], list[GridCore]] = {}  # the most recently used last
_CORES_KEPT = 4  # a run evaluates on its training env and one or two others


def _play(
    policy: Policy,
    env_options: dict[str, Any],
    episodes: int,
    deterministic: bool,
    seed: int,
    options: list[dict[str, Any]] | None,
    record: Recorder | None = None,
) -> EvalResult:
    cores = eval_cores(env_options, min(episodes, MAX_PARALLEL))
    n_agents = cores[0].n_agents
    check_agent_count(policy, n_agents, f"env {env_options.get('env')!r}")
    per_agent = policy_agents(policy) is not None
    if record is None and arrays_fit(cores[0]):
        return _play_arrays(policy, per_agent, cores, episodes, deterministic, seed, options)
    returns = np.zeros((episodes, n_agents))
    success = np.zeros((episodes, n_agents), dtype=bool)
    holes = np.zeros((episodes, n_agents), dtype=bool)
    collisions = np.zeros(episodes, dtype=np.int64)
    lengths = np.zeros(episodes, dtype=np.int64)

    running = [start_episode(core, e, seed, options) for e, core in enumerate(cores)]
    next_episode = len(running)
    if record is not None:
        for ep in running:
            record(ep.index, ep.core.world)
    while running:
        batch = np.stack([o for ep in running for o in ep.obs])
        if per_agent:
            agents = np.array([i for ep in running for i in ep.acting], dtype=np.int64)
            actions = policy(batch, deterministic, agents).tolist()  # type: ignore[call-arg]
        else:
            actions = policy(batch, deterministic).tolist()
        k = 0
        going_on, started = [], []  # the next batch: episodes going on, then those just begun
        for ep in running:
            core, acting = ep.core, ep.acting
            joint = [0] * n_agents
            for i in acting:
                joint[i] = int(actions[k])
                k += 1
            rewards, terminated, _, left, seen = core.step(
                joint, acting, ep.rng, observe_last=False
            )
            ep.length += 1
            if record is not None:
                record(ep.index, core.world)
            events = core.world.events
            for i in acting:
                ep.returns[i] += rewards[i]
                if terminated[i]:
                    ep.success[i] = events[i] == REACHED_GOAL
                    ep.holes[i] = events[i] == FELL_IN_HOLE
                elif events[i] == BLOCKED_BY_AGENT:
                    ep.collisions += 1
            if left:
                ep.acting = left
                ep.obs = seen if len(left) == len(acting) else [seen[acting.index(i)] for i in left]
                going_on.append(ep)
                continue
            e = ep.index
            returns[e], success[e], holes[e] = ep.returns, ep.success, ep.holes
            collisions[e], lengths[e] = ep.collisions, ep.length
            if next_episode < episodes:
                started.append(start_episode(core, next_episode, seed, options))
                if record is not None:
                    record(next_episode, core.world)
                next_episode += 1
        running = going_on + started
    return EvalResult(returns, success, holes, collisions, lengths)


def _play_arrays(
    policy: Policy,
    per_agent: bool,
    cores: list[GridCore],
    episodes: int,
    deterministic: bool,
    seed: int,
    options: list[dict[str, Any]] | None,
) -> EvalResult:
    """:func:`_play` for one agent and a deterministic observation or RAD, its episodes stepped
    as :class:`Canvases`: each core only resets (and so draws its layout, start and first
    augmentation as there), later augmentations draw from the episode's generator as its core's
    steps would, and the policy sees the same batches in the same order (episodes going on, then
    those begun)."""
    returns = np.zeros((episodes, 1))
    success = np.zeros((episodes, 1), dtype=bool)
    holes = np.zeros((episodes, 1), dtype=bool)
    lengths = np.zeros(episodes, dtype=np.int64)
    first = [start_episode(core, e, seed, options) for e, core in enumerate(cores)]
    grid = Canvases(cores, rngs=[ep.rng for ep in first])  # RAD draws from each episode's
    slot_episode = np.arange(len(cores))  # the episode each slot (core) plays
    slot_return = np.zeros(len(cores))
    order = np.arange(len(cores))  # the slots still playing, in the policy batch's order
    obs = np.stack([ep.obs[0] for ep in first])
    next_episode = len(cores)
    while len(order):
        if per_agent:
            agents = np.zeros(len(order), dtype=np.int64)
            actions = policy(obs, deterministic, agents)  # type: ignore[call-arg]
        else:
            actions = policy(obs, deterministic)
        cells, terminated, truncated = grid.move(np.asarray(actions, dtype=np.int64), order)
        slot_return[order] += REWARD_ON[cells]
        ended = terminated | truncated
        started, begun = [], []  # the slots that begin their next episode, its first observation
        for k, cell in zip(order[ended].tolist(), cells[ended].tolist(), strict=True):
            e = slot_episode[k]
            returns[e, 0], lengths[e] = slot_return[k], grid.t[k]
            success[e, 0], holes[e, 0] = cell == GOAL, cell == HOLE
            if next_episode < episodes:
                core = cores[k]
                ep = start_episode(core, next_episode, seed, options)
                begun.append(ep.obs[0])
                grid.place(k, core.layout, core.world.positions[0])
                grid.rngs[k] = ep.rng
                slot_episode[k], slot_return[k] = next_episode, 0.0
                started.append(k)
                next_episode += 1
        going = order[~ended]
        order = np.concatenate([going, np.array(started, dtype=going.dtype)])
        parts = [grid.observe(going)] + ([np.stack(begun)] if begun else [])
        obs = np.concatenate(parts) if len(order) else obs[:0]
    collisions = np.zeros(episodes, dtype=np.int64)  # one agent: never blocked by another
    return EvalResult(returns, success, holes, collisions, lengths)
