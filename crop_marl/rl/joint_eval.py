"""The evaluations of many runs at once: one actor pass a step for every episode of all of them.

The runs of a batch (:mod:`crop_marl.rl.batched`) evaluate at the same steps, each on its training
env and its evaluating envs (:class:`~crop_marl.rl.protocol.ProtocolEval`). One evaluation of one
run on one env is a :class:`EvalJob`; :func:`play_jobs` plays any number of them side by side,
the episodes of every job stepped as :class:`~crop_marl.rl.canvas.Canvases` (one per observation
type) and the actors of all runs applied in one stacked torch pass per step, on a copy of the
stack's parameters, where :func:`~crop_marl.rl.evaluate.run_episodes` makes one policy call per
job and step (at 100 maze episodes per job, that call is most of an evaluation's cost).

Each job is what ``run_episodes(policy, env_options, episodes, deterministic, seed)`` plays:
episode ``e`` resets with ``seed + e`` (starts memoised, since every evaluation replays them),
the policy sees the job's observations in the same order (episodes going on, then those begun),
and a sampled job draws from a torch generator of its own seeded with ``seed`` (``run_episodes``
seeds torch's global one the same way) exactly what ``torch.multinomial`` would draw from it. So
the outcomes are ``run_episodes``'s up to rounding: the stacked products and tanh (as the update
computes it, :func:`crop_marl.rl.fused.tanh_rows`) differ from SB3's layers by float32 ulps, and a
draw that close to a tie can take the neighbouring action (tests/test_joint_eval.py). The batched
trainer plays jobs this way where its rollouts run in numpy (``deterministic = "off"`` on the CPU);
portable runs keep ``run_episodes``, whose bits are SB3's layers'.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from ..gridworld.augment import Rad
from ..gridworld.core import GridCore
from ..gridworld.grid import GOAL, HOLE
from . import fused
from .canvas import REWARD_ON, Canvases, arrays_fit
from .evaluate import MAX_PARALLEL, EvalResult, eval_cores, options_key, start_episode


@dataclass(frozen=True)
class EvalJob:
    """One evaluation: network ``net`` of the actors plays ``episodes`` episodes of the env
    ``env_options``, greedy or sampled, episode ``e`` reset with ``seed + e``."""

    net: int
    env_options: dict[str, Any]
    episodes: int
    deterministic: bool
    seed: int


class StackedActors:
    """The actors of S stacked actor-critics, for one evaluation point.

    Args:
        w1: (S, D + 1, H) the first layers (last row: biases), float32.
        w2: (S, H + 1, H) the second layers; w3: (S, H + 1, A) the action heads.
    """

    def __init__(self, w1: torch.Tensor, w2: torch.Tensor, w3: torch.Tensor):
        self.w1, self.w2, self.w3 = w1, w2, w3
        self.S, self.D, self.A = w1.shape[0], w1.shape[1] - 1, w3.shape[2]

    @classmethod
    def of(cls, stack: Any) -> StackedActors:
        """The actor halves of a CPU :class:`~crop_marl.rl.stacked.StackedActorCritic`, copied:
        the evaluation reads them while nothing trains."""
        S, H = stack.S, stack.H
        w1 = stack.w1[..., :H]  # with a critic input of its own, w1 is the actors' alone
        return cls(*(w.detach().contiguous().clone() for w in (w1, stack.w2[:S], stack.w3[:S])))

    @torch.inference_mode()
    def probabilities(self, obs: NDArray[Any], nets: NDArray[np.int64]) -> NDArray[np.float32]:
        """(R, A) action probabilities of R observations (R, *obs_shape), row i through network
        ``nets[i]``, normalised as torch's ``Categorical`` does (logits minus their logsumexp,
        then softmax). Each network's rows are padded into one (S, n, D + 1) batch; the products
        are torch's, so they run on the threads torch is given (numpy's BLAS would start its
        own, beside a sweep's other workers)."""
        R = len(obs)
        counts = np.bincount(nets, minlength=self.S)
        first = np.zeros(self.S, dtype=np.int64)
        np.cumsum(counts[:-1], out=first[1:])
        order = np.argsort(nets, kind="stable")
        rank = np.empty(R, dtype=np.int64)
        rank[order] = np.arange(R) - first[nets[order]]
        x = np.ones((self.S, int(counts.max()), self.D + 1), dtype=np.float32)
        x[nets, rank, : self.D] = obs.reshape(R, -1)
        h = _tanh_with_ones(torch.bmm(torch.from_numpy(x), self.w1))
        h = _tanh_with_ones(torch.bmm(h, self.w2))
        logits = torch.bmm(h, self.w3)[torch.from_numpy(nets), torch.from_numpy(rank)]
        return torch.softmax(logits - logits.logsumexp(-1, keepdim=True), -1).numpy()


def _tanh_with_ones(pre: torch.Tensor) -> torch.Tensor:
    """tanh of (S, n, H), with a last column of ones (the next layer's bias input), as the
    update's forward pass computes it (:func:`crop_marl.rl.fused.tanh_rows`)."""
    S, n, H = pre.shape
    out = np.ones((S, n, H + 1), dtype=np.float32)
    fused.tanh_rows(*fused.tanh_rows_of(pre.numpy(), out))
    return torch.from_numpy(out)


def jobs_fit(jobs: list[EvalJob]) -> bool:
    """Whether :func:`play_jobs` can play ``jobs``: each env one agent with a deterministic
    observation or RAD (:func:`~crop_marl.rl.canvas.arrays_fit`)."""
    return all(arrays_fit(eval_cores(options, 1)[0]) for options, _, _ in _by_env(jobs))


@dataclass
class _Job:
    """A job in progress: its copies (slots of its group's Canvases) and outcomes so far."""

    job: EvalJob
    key: tuple[Any, ...]  # its env options, as the start memo's key
    copies: int  # its copies in the group's Canvases (consecutive)
    generator: torch.Generator | None
    next_episode: int
    returns: NDArray[np.float64]
    success: NDArray[np.bool_]
    holes: NDArray[np.bool_]
    lengths: NDArray[np.int64]

    def result(self) -> EvalResult:
        collisions = np.zeros(self.job.episodes, dtype=np.int64)  # one agent: never blocked
        return EvalResult(self.returns, self.success, self.holes, collisions, self.lengths)


def play_jobs(actors: StackedActors, jobs: list[EvalJob]) -> list[EvalResult]:
    """Every job's :class:`~crop_marl.rl.evaluate.EvalResult`, in the order of ``jobs``.

    Raises:
        ValueError: a job that does not fit (:func:`jobs_fit`), a network out of range, or an
            episode count below 1.
    """
    for job in jobs:
        if job.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {job.episodes}")
        if not 0 <= job.net < actors.S:
            raise ValueError(f"job network {job.net} is not one of the {actors.S} actors")
    groups: dict[Any, list[int]] = {}  # observation type → its jobs: one Canvases each
    cores_of: dict[int, list[GridCore]] = {}
    keys: dict[int, tuple[Any, ...]] = {}
    for options, key, indices in _by_env(jobs):
        # one core per env serves all its copies: the copies' state lives in the Canvases, and
        # a core only resets (for a start not yet memoised) and describes the env
        core = eval_cores(options, 1)[0]
        if not arrays_fit(core):
            raise ValueError(f"env {options.get('env')!r} does not fit Canvases")
        for i in indices:
            cores_of[i] = [core] * min(jobs[i].episodes, MAX_PARALLEL)
            keys[i] = key
        groups.setdefault(core.observation, []).extend(indices)
    results: dict[int, EvalResult] = {}
    for indices in groups.values():
        indices.sort()
        played = _play_group(
            actors,
            [jobs[i] for i in indices],
            [keys[i] for i in indices],
            [cores_of[i] for i in indices],
        )
        results.update(zip(indices, played, strict=True))
    return [results[i] for i in range(len(jobs))]


def _by_env(jobs: list[EvalJob]) -> list[tuple[dict[str, Any], tuple[Any, ...], list[int]]]:
    """The jobs by env, in first-seen order: its options, their key
    (:func:`~crop_marl.rl.evaluate.options_key`) and the indices of its jobs."""
    out: dict[tuple[Any, ...], tuple[dict[str, Any], tuple[Any, ...], list[int]]] = {}
    for i, job in enumerate(jobs):
        key = options_key(job.env_options)
        out.setdefault(key, (job.env_options, key, []))[2].append(i)
    return list(out.values())


def _play_group(
    actors: StackedActors,
    jobs: list[EvalJob],
    keys: list[tuple[Any, ...]],
    cores: list[list[GridCore]],
) -> list[EvalResult]:
    """The jobs of one observation type (their envs' option keys, their copies' cores), their
    copies in one Canvases."""
    state: list[_Job] = []
    starts: list[_Start] = []
    for job, key, job_cores in zip(jobs, keys, cores, strict=True):
        starts += [_start_of(core, key, e, job.seed) for e, core in enumerate(job_cores)]
        generator = None
        if not job.deterministic:
            generator = torch.Generator().manual_seed(job.seed)
        n = job.episodes
        state.append(
            _Job(
                job,
                key,
                len(job_cores),
                generator,
                len(job_cores),
                np.zeros((n, 1)),
                np.zeros((n, 1), dtype=bool),
                np.zeros((n, 1), dtype=bool),
                np.zeros(n, dtype=np.int64),
            )
        )
    all_cores = [core for job_cores in cores for core in job_cores]
    for core in {id(core): core for core in all_cores}.values():
        if not hasattr(core.world, "positions"):  # never reset: Canvases read a current state
            start_episode(core, 0, 0, None)
    rad = starts[0].draws is not None  # one observation type: every start has draws or none
    grid = Canvases(all_cores, draws=[start.draws for start in starts] if rad else None)
    for k, start in enumerate(starts):
        grid.place(k, start.layout, start.cell)
    job_of = np.concatenate([np.full(s.copies, j) for j, s in enumerate(state)])
    net_of_job = np.array([job.net for job in jobs], dtype=np.int64)
    slot_episode = np.concatenate([np.arange(s.copies) for s in state])
    slot_return = np.zeros(len(all_cores))
    order = np.arange(len(all_cores))  # playing slots: job by job, each in its policy order
    batch = np.stack([start.obs for start in starts])
    while len(order):
        jobs_now = job_of[order]
        probs = actors.probabilities(batch, net_of_job[jobs_now])
        actions = _actions(probs, jobs_now, state)
        cells, terminated, truncated = grid.move(actions, order)
        slot_return[order] += REWARD_ON[cells]
        ended = terminated | truncated
        started, begun = [], []
        for k, cell in zip(order[ended].tolist(), cells[ended].tolist(), strict=True):
            s = state[job_of[k]]
            e = slot_episode[k]
            s.returns[e, 0], s.lengths[e] = slot_return[k], grid.t[k]
            s.success[e, 0], s.holes[e, 0] = cell == GOAL, cell == HOLE
            if s.next_episode < s.job.episodes:
                start = _start_of(grid.cores[k], s.key, s.next_episode, s.job.seed)
                begun.append(start.obs)
                grid.place(k, start.layout, start.cell)
                if start.draws is not None:
                    grid.set_draws(k, start.draws)
                slot_episode[k], slot_return[k] = s.next_episode, 0.0
                started.append(k)
                s.next_episode += 1
        going = order[~ended]
        candidates = np.concatenate([going, np.array(started, dtype=going.dtype)])
        parts = [grid.observe(going)] + ([np.stack(begun)] if begun else [])
        regroup = np.argsort(job_of[candidates], kind="stable")  # each job: going on, then begun
        order = candidates[regroup]
        batch = np.concatenate(parts)[regroup] if len(order) else batch[:0]
    return [s.result() for s in state]


@dataclass(frozen=True)
class _Start:
    """What an episode's reset gives the arrays: its layout, the agent's cell, its first
    observation and (RAD) the draws of the augmentations it gives the observations after the
    steps, (max_steps, 8), row t − 1 for step t (the episode's generator serves nothing else,
    so they can be drawn at once)."""

    layout: Any
    cell: tuple[int, int]
    obs: NDArray[Any]
    draws: NDArray[np.float64] | None


def _start_of(core: GridCore, key: tuple[Any, ...], e: int, seed: int) -> _Start:
    """Episode ``e``'s start (``run_episodes``'s reset with ``seed + e``), memoised: every
    evaluation of a run replays the same starts, and a reset (a generator seeded, a layout and
    cell drawn, an observation) is a large share of a 100-episode evaluation's cost."""
    memo = (key, seed + e)
    start = _STARTS.get(memo)
    if start is None:
        episode = start_episode(core, e, seed, None)
        # eight doubles per step in a row: random((T, 8)) gives T calls of random(8)'s numbers
        table = None
        if isinstance(core.observation, Rad):
            table = episode.rng.random((core.world.max_steps, 8))
        cell = tuple(int(v) for v in core.world.positions[0])
        start = _Start(core.layout, (cell[0], cell[1]), episode.obs[0], table)
        if len(_STARTS) >= _STARTS_KEPT:
            _STARTS.clear()
        _STARTS[memo] = start
    return start


_STARTS: dict[tuple[tuple[Any, ...], int], _Start] = {}
_STARTS_KEPT = 200_000  # a batch's runs × their envs × 100 episodes, many times over


def _actions(
    probs: NDArray[np.float32], jobs_now: NDArray[np.int64], state: list[_Job]
) -> NDArray[np.int64]:
    """Greedy actions, or each sampled job's rows drawn from its own generator as one
    ``torch.multinomial(p, 1)`` call would draw them (``jobs_now``: the job of each row, rows
    grouped by job)."""
    if all(s.generator is None for s in state):
        return probs.argmax(-1)
    # torch.multinomial(p, 1) is argmax(p / q) with q ~ Exp(1) drawn like p: the same draws
    # from each job's generator, one division and argmax for all rows (greedy rows: q = 1)
    q = np.ones_like(probs)
    counts = np.bincount(jobs_now, minlength=len(state))
    ends = np.cumsum(counts)
    for j, s in enumerate(state):
        if s.generator is not None and counts[j]:
            rows = slice(int(ends[j] - counts[j]), int(ends[j]))
            torch.from_numpy(q[rows]).exponential_(generator=s.generator)
    return (probs / q).argmax(-1)


__all__ = ["EvalJob", "StackedActors", "jobs_fit", "play_jobs"]
