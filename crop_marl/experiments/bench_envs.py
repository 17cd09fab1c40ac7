"""Bench sections of the environments alone: env steps per second through each view, the
observation functions' cost per call and the vector envs' slot-steps per second (CPU time,
medians of interleaved samples).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from ..gridworld.core import GridCore
from ..gridworld.grid import AGENT, free_cells
from ..gridworld.gym_env import GridEnv
from ..gridworld.parallel_env import GridParallelEnv
from ..gridworld.parallel_env import env as aec_env
from ..rl.choices import VEC_BACKENDS as BACKENDS
from .bench_keys import (
    AGENT_STEPS_KEY,
    ENVS,
    MULTI_ENV,
    MULTI_KEY,
    OBS,
    VEC_COPIES,
    VIEWS,
    Budget,
    env_key,
    obs_key,
    vec_key,
)

cpu: Callable[[], float] = time.process_time


def median_rates(samplers: dict[str, Callable[[], float]], reps: int) -> dict[str, float]:
    """Median of ``reps`` samples of each sampler, taken in interleaved rounds."""
    samples: dict[str, list[float]] = {k: [] for k in samplers}
    for _ in range(reps):
        for key, sample in samplers.items():
            samples[key].append(sample())
    return {k: statistics.median(v) for k, v in samples.items()}


def timed(run: Callable[[int], int], seconds: float, chunk: int) -> float:
    """Calls ``run(chunk)`` (which returns the work done) until ``seconds`` of CPU time passed."""
    done, t0 = 0, cpu()
    while True:
        done += run(chunk)
        elapsed = cpu() - t0
        if elapsed >= seconds:
            return done / elapsed


def _actions(n: int = 4096, seed: int = 0) -> list[int]:
    return np.random.default_rng(seed).integers(0, 4, size=n).tolist()


def _parallel_runner(env_name: str, obs: str, count_agents: bool = False) -> Callable[[int], int]:
    env = GridParallelEnv(env_name, observation=obs)
    acts, k = _actions(), 0
    env.reset(seed=0)

    def run(n: int) -> int:
        nonlocal k
        agent_steps = 0
        for _ in range(n):
            if not env.agents:
                env.reset()
            agents = env.agents
            agent_steps += len(agents)
            env.step({a: acts[(k + j) & 4095] for j, a in enumerate(agents)})
            k += 7
        return agent_steps if count_agents else n

    return run


def _aec_runner(env_name: str, obs: str) -> Callable[[int], int]:
    env = aec_env(env_name, observation=obs)
    acts, k = _actions(), 0
    env.reset(seed=0)

    def run(n: int) -> int:
        nonlocal k
        done = 0
        while done < n:
            if not env.agents:
                env.reset()
                continue
            _, _, term, trunc, _ = env.last()
            if term or trunc:
                env.step(None)
                continue
            env.step(acts[k & 4095])
            k += 1
            done += 1
        return done

    return run


def _gym_runner(env_name: str, obs: str) -> Callable[[int], int]:
    env = GridEnv(env_name, observation=obs)
    acts, k = _actions(), 0
    env.reset(seed=0)
    finished = False

    def run(n: int) -> int:
        nonlocal k, finished
        for _ in range(n):
            if finished:
                env.reset()
            _, _, term, trunc, _ = env.step(acts[k & 4095])
            finished = term or trunc
            k += 1
        return n

    return run


def bench_envs(budget: Budget) -> dict[str, float]:
    makers = {"parallel": _parallel_runner, "aec": _aec_runner, "gym": _gym_runner}
    samplers: dict[str, Callable[[], float]] = {}
    for view in VIEWS:
        for env_name in ENVS:
            for obs in OBS:
                run = makers[view](env_name, obs)
                run(200)  # warm caches
                samplers[env_key(view, env_name, obs)] = sampler(run, budget.env_seconds)
    for count, key in ((False, MULTI_KEY), (True, AGENT_STEPS_KEY)):
        run = _parallel_runner(MULTI_ENV, "radius", count_agents=count)
        run(200)
        samplers[key] = sampler(run, budget.env_seconds)
    return median_rates(samplers, budget.reps)


def sampler(run: Callable[[int], int], seconds: float, chunk: int = 500) -> Callable[[], float]:
    return lambda: timed(run, seconds, chunk)


def bench_obs(budget: Budget) -> dict[str, float]:
    """µs per call of each observation function, cycling over HoleyGrid's free cells."""
    samplers = {}
    for obs in OBS:
        core = GridCore("HoleyGrid", obs)
        base = core.layouts[0].grid
        cells = [tuple(int(v) for v in c) for c in free_cells(base)]
        grids = []
        for cell in cells:
            grid = base.copy()
            grid[cell] = AGENT
            grids.append(grid)
        observe, rng = core.observation.observe, np.random.default_rng(0)
        pairs = list(zip(grids, cells, strict=True))

        def run(n: int, observe=observe, rng=rng, pairs=pairs) -> int:
            for grid, cell in pairs * (n // len(pairs)):
                observe(grid, cell, rng)
            return len(pairs) * (n // len(pairs))

        run(len(pairs))
        samplers[obs_key(obs)] = sampler(run, budget.env_seconds, chunk=10 * len(pairs))
    rates = median_rates(samplers, budget.reps)
    return {k: 1e6 / v for k, v in rates.items()}


def make_project_vec(env_options: dict[str, Any], backend: str, seed: int = 0) -> Any:
    from ..rl.vec import make_vec_env

    return make_vec_env(env_options, VEC_COPIES, seed, backend=backend)


def _dummy_gym(obs: str) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    return VecMonitor(DummyVecEnv([lambda: GridEnv("HoleyGrid", observation=obs)] * VEC_COPIES))


def vec_runner(venv: Any) -> Callable[[int], int]:
    venv.reset()
    acts = np.random.default_rng(0).integers(0, 4, size=(1024, venv.num_envs))
    k = 0

    def run(n: int) -> int:
        nonlocal k
        for _ in range(n):
            venv.step(acts[k & 1023])
            k += 1
        return n * venv.num_envs

    return run


def bench_vec(budget: Budget) -> dict[str, float]:
    options = {"env": "HoleyGrid", "observation": "full"}
    venvs = {vec_key(b): make_project_vec(options, b) for b in BACKENDS}
    venvs[vec_key("dummy_gym")] = _dummy_gym("full")
    samplers = {}
    for key, venv in venvs.items():
        run = vec_runner(venv)
        run(100)
        samplers[key] = sampler(run, budget.vec_seconds, chunk=200)
    return median_rates(samplers, budget.reps)
