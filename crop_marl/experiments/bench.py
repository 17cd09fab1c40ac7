"""``crop-marl bench``: how fast the envs, the vector envs, training, evaluation and sweeps run.

Everything is measured in one process, side by side, so the *ratios* can be trusted on a machine
that other jobs share: every figure is the median of ``reps`` samples taken in interleaved rounds
(round 1 of every configuration, then round 2, …), and rates are counted against this process's
CPU time (``time.process_time``), which other processes do not inflate. Only the sweep scaling,
which is about parallelism, uses wall time.

Keys of the JSON (stable; every rate in steps per second, CPU time):

- ``env.{parallel,aec,gym}.{HoleyGrid,Maze11,Mazes11}.{full,radius,action,object,rad}``: one env,
  random actions, resets included.
- ``env.parallel.HoleyGrid_4a.radius`` (env steps/s) and
  ``agent_steps.parallel.HoleyGrid_4a.radius`` (agent-steps/s: living agents summed over steps).
- ``obs_us.{full,radius,action,object,rad}``: µs per call of each observation function on a
  HoleyGrid full observation, agent cell given (as the envs call it).
- ``vec.supersuit_path``, ``vec.native``, ``vec.dummy_gym``: slot-steps/s of
  :func:`crop_marl.rl.vec.make_vec_env` (4 copies of HoleyGrid, Full) with each backend, and of
  SB3's ``DummyVecEnv`` over 4 Gymnasium views (with ``VecMonitor``).
- ``train.ceiling.{obs}``, ``train.supersuit.{obs}``, ``train.native.{obs}``: PPO (SB3 defaults,
  MlpPolicy, 4 envs, 1 torch thread) timesteps/s on HoleyGrid, the ceiling being the same PPO on
  a do-nothing env with the same observation space in a ``DummyVecEnv``.
- ``train_ratio_to_ceiling.{obs}``: native backend / ceiling;
  ``train_ratio_to_ceiling_supersuit.{obs}``: the supersuit backend (the default) / ceiling.
- ``train_rollout_ratio.{native,supersuit}.{obs}``: the same ratio charging the env only with the
  difference of the rollout phases (the update phase is identical work in both runs, so its
  difference is the machine's noise): a steadier estimate on a shared machine.
- ``train_profile.obs_to_float_us``, ``train_profile.policy_forward_us``,
  ``train_profile.env_step_us.{ceiling,supersuit,native}``: one PPO rollout step in its parts
  (HoleyGrid Full, 4 envs): int8 → float tensor, the policy's forward pass (sampling included)
  and a step of each vector env (the ceiling's do-nothing DummyVecEnv, each backend).
- ``train_batched_speedup``, ``train_batched_speedup_32`` (and ``_1``): timesteps/s of the
  batched trainer (:mod:`crop_marl.rl.batched`) training 8 (32, 1) runs at once over SB3's PPO
  with the native vec env and fast_torch (what ``crop-marl train --vec native`` runs), the same
  PPO settings and budget per run, HoleyGrid Radius, taken within interleaved rounds;
  ``train_batched.steps_per_second.{sb3,1,8,32}`` the rates (the batched ones summed over the
  runs), ``train_batched.update_share.{1,8,32}`` the share of the batched trainer's CPU time in
  updates (the rest: rollouts), ``train_batched.update_ms_per_minibatch.{1,8,32}`` one minibatch
  step of all the runs.
- ``eval_share.Mazes7``: share of a short :func:`crop_marl.rl.train.train` run's wall time spent in
  evaluation (Radius, 100 stochastic episodes on Mazes7 and Maze7 every 8192 steps);
  ``eval_share.Mazes7_projected_200k``: the same costs projected to the protocol's 200k budget.
- ``sweep_scaling``: time(1 worker) / time(2 workers) for the same small set of identical runs;
  ``sweep_seconds.1``, ``sweep_seconds.2``: the wall times.

``meta`` says which mode, machine, load and versions; ``targets`` compares figures with the
project's performance targets.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium.spaces import Discrete

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from ..env.core import GridCore
from ..env.grid import AGENT, free_cells
from ..env.gym_env import GridEnv
from ..env.parallel_env import GridParallelEnv
from ..env.parallel_env import env as aec_env
from ..rl.choices import VEC_BACKENDS as BACKENDS
from . import sweep

VIEWS = ("parallel", "aec", "gym")
ENVS = ("HoleyGrid", "Maze11", "Mazes11")
OBS = ("full", "radius", "action", "object", "rad")
MULTI_ENV = "HoleyGrid_4a"
VEC_COPIES = 4
EVAL_ENV = "Mazes7"
EVAL_BUDGET = 200_000
FAST = "native_fast_torch"  # the native vec env with RunConfig.fast_torch
VEC_KEYS = {"supersuit": "supersuit_path", "native": "native"}

# -- each figure's key, spelled once for the measurements, the targets and the tables


def env_key(view: str, env: str, obs: str) -> str:
    """Steps/s of one env view (``parallel``, ``aec``, ``gym``) with one observation."""
    return f"env.{view}.{env}.{obs}"


def obs_key(obs: str) -> str:
    """µs per call of an observation function."""
    return f"obs_us.{obs}"


def vec_key(path: str) -> str:
    """Slot-steps/s of a vector env: a backend of ``BACKENDS`` or ``dummy_gym``."""
    return f"vec.{VEC_KEYS.get(path, path)}"


def train_key(name: str, obs: str) -> str:
    """PPO timesteps/s on ``name``: ``ceiling``, a backend, or ``FAST``."""
    return f"train.{name}.{obs}"


def ratio_key(name: str, obs: str) -> str:
    """``name``'s PPO rate over the ceiling's (the native backend's key has no suffix)."""
    return f"train_ratio_to_ceiling{'' if name == 'native' else '_' + name}.{obs}"


def rollout_ratio_key(backend: str, obs: str) -> str:
    """The same ratio with only the rollouts' difference charged to the env."""
    return f"train_rollout_ratio.{backend}.{obs}"


def step_us_key(name: str) -> str:
    """µs of one vector-env step per slot in a PPO rollout (``ceiling`` or a backend)."""
    return f"train_profile.env_step_us.{name}"


MULTI_KEY = env_key("parallel", MULTI_ENV, "radius")
AGENT_STEPS_KEY = f"agent_steps.parallel.{MULTI_ENV}.radius"
OBS_TO_FLOAT_KEY = "train_profile.obs_to_float_us"
FORWARD_KEY = "train_profile.policy_forward_us"
EVAL_SHARE_KEY = f"eval_share.{EVAL_ENV}"
EVAL_PROJECTED_KEY = f"eval_share.{EVAL_ENV}_projected_200k"
EVAL_SECONDS_KEY = f"eval_seconds_per_evaluation.{EVAL_ENV}"
BATCHED_RUNS = (1, 8, 32)
BATCHED_OBS = "radius"


def batched_speedup_key(runs: int) -> str:
    """The batched trainer's rate at ``runs`` runs over SB3's (8 runs: no suffix)."""
    return "train_batched_speedup" + ("" if runs == 8 else f"_{runs}")


def batched_key(figure: str, runs: int | str) -> str:
    """A batched-trainer figure (``steps_per_second``, ``update_share``,
    ``update_ms_per_minibatch``) at ``runs`` runs (``sb3`` for SB3's rate)."""
    return f"train_batched.{figure}.{runs}"


TARGETS: dict[str, tuple[str, str, float]] = {  # key: (what, ">=" or "<=", bound)
    **{
        env_key("parallel", "HoleyGrid", o): (
            f"parallel HoleyGrid {o}",
            ">=",
            150e3 if o == "full" else 100e3,
        )
        for o in OBS
    },
    **{env_key("gym", "HoleyGrid", o): (f"gym HoleyGrid {o}", ">=", 200e3) for o in OBS},
    **{env_key("aec", "HoleyGrid", o): (f"AEC HoleyGrid {o}", ">=", 50e3) for o in OBS},
    MULTI_KEY: ("4-agent HoleyGrid radius (env steps)", ">=", 50e3),
    **{ratio_key("native", o): (f"PPO {o}, native vec / ceiling", ">=", 0.95) for o in OBS},
    "sweep_scaling": ("sweep, 2 workers / 1 worker", ">=", 1.8),
    EVAL_PROJECTED_KEY: (f"evaluation share, {EVAL_ENV} 200k run", "<=", 0.10),
    batched_speedup_key(8): ("batched trainer, 8 runs / SB3 native+fast_torch", ">=", 4.0),
}


@dataclass(frozen=True)
class Budget:
    """How long each measurement runs.

    Attributes:
        mode: "quick" or "full" (a test may make its own).
        reps: samples per figure (the figure is their median); ``train_reps`` for training.
        env_seconds: CPU seconds per env-rate sample.
        vec_seconds: CPU seconds per vector-env sample.
        train_steps: PPO timesteps per training sample.
        train_hyper: PPO overrides (quick mode shortens the rollout; full mode uses the defaults).
        eval_steps, eval_hyper: budget and PPO overrides of the evaluation-share run (SB3's
            defaults unless a test shrinks them).
        sweep_runs, sweep_steps: how many identical runs the sweep measurement trains, each budget.
        sweep_rounds: 1- and 2-worker sweeps timed, each; the figures are the means.
    """

    mode: str
    reps: int
    env_seconds: float
    vec_seconds: float
    train_reps: int
    train_steps: int
    train_hyper: dict[str, Any] = field(default_factory=dict)
    eval_steps: int = 8192
    eval_hyper: dict[str, Any] = field(default_factory=dict)
    sweep_runs: int = 4
    sweep_steps: int = 2048
    sweep_rounds: int = 1


QUICK = Budget(
    "quick",
    reps=3,
    env_seconds=0.04,
    vec_seconds=0.08,
    train_reps=2,
    train_steps=1024,
    # a shortened PPO iteration: rollouts weigh more than with the defaults, so the quick
    # ratios to the ceiling are lower bounds of the full mode's
    train_hyper={"n_steps": 256, "batch_size": 64, "n_epochs": 4},
    eval_steps=8192,
    sweep_runs=2,
    sweep_steps=1024,
)
FULL = Budget(
    "full",
    reps=3,
    env_seconds=0.3,
    vec_seconds=0.6,
    # a one-iteration sample's ratio to the ceiling is noisy (medians of 3 rounds moved by up to
    # 0.13 between full runs: RAD 0.986 and 0.855), so the median of 5
    train_reps=5,
    train_steps=8192,
    eval_steps=40960,
    sweep_runs=4,
    sweep_steps=16384,
    sweep_rounds=2,
)

_cpu: Callable[[], float] = time.process_time


def _median_rates(samplers: dict[str, Callable[[], float]], reps: int) -> dict[str, float]:
    """Median of ``reps`` samples of each sampler, taken in interleaved rounds."""
    samples: dict[str, list[float]] = {k: [] for k in samplers}
    for _ in range(reps):
        for key, sample in samplers.items():
            samples[key].append(sample())
    return {k: statistics.median(v) for k, v in samples.items()}


def _timed(run: Callable[[int], int], seconds: float, chunk: int) -> float:
    """Calls ``run(chunk)`` (which returns the work done) until ``seconds`` of CPU time passed."""
    done, t0 = 0, _cpu()
    while True:
        done += run(chunk)
        elapsed = _cpu() - t0
        if elapsed >= seconds:
            return done / elapsed


# --------------------------------------------------------------------------- one env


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
                samplers[env_key(view, env_name, obs)] = _sampler(run, budget.env_seconds)
    for count, key in ((False, MULTI_KEY), (True, AGENT_STEPS_KEY)):
        run = _parallel_runner(MULTI_ENV, "radius", count_agents=count)
        run(200)
        samplers[key] = _sampler(run, budget.env_seconds)
    return _median_rates(samplers, budget.reps)


def _sampler(run: Callable[[int], int], seconds: float, chunk: int = 500) -> Callable[[], float]:
    return lambda: _timed(run, seconds, chunk)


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
        samplers[obs_key(obs)] = _sampler(run, budget.env_seconds, chunk=10 * len(pairs))
    rates = _median_rates(samplers, budget.reps)
    return {k: 1e6 / v for k, v in rates.items()}


# --------------------------------------------------------------------------- vector envs


def _make_project_vec(env_options: dict[str, Any], backend: str, seed: int = 0) -> Any:
    from ..rl.vec import make_vec_env

    return make_vec_env(env_options, VEC_COPIES, seed, backend=backend)


def _dummy_gym(obs: str) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    return VecMonitor(DummyVecEnv([lambda: GridEnv("HoleyGrid", observation=obs)] * VEC_COPIES))


def _vec_runner(venv: Any) -> Callable[[int], int]:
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
    venvs = {vec_key(b): _make_project_vec(options, b) for b in BACKENDS}
    venvs[vec_key("dummy_gym")] = _dummy_gym("full")
    samplers = {}
    for key, venv in venvs.items():
        run = _vec_runner(venv)
        run(100)
        samplers[key] = _sampler(run, budget.vec_seconds, chunk=200)
    return _median_rates(samplers, budget.reps)


# --------------------------------------------------------------------------- training


def _nothing_env(space: Any, max_steps: int) -> Any:
    """A Gymnasium env with ``space`` as observation space that does nothing, fast."""

    class DoNothing(gymnasium.Env):
        def __init__(self) -> None:
            self.observation_space = space
            self.action_space = Discrete(4)
            self._obs = np.zeros(space.shape, dtype=space.dtype)
            self._t = 0

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
            super().reset(seed=seed)
            self._t = 0
            return self._obs, {}

        def step(self, action: Any):
            self._t += 1
            return self._obs, 0.0, False, self._t >= max_steps, {}

    return DoNothing()


def _ceiling_vec(space: Any, max_steps: int) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv

    return DummyVecEnv([lambda: _nothing_env(space, max_steps)] * VEC_COPIES)


def bench_train(budget: Budget) -> dict[str, float]:
    """PPO timesteps/s of each backend and of the ceiling, per observation type.

    Each round trains the ceiling and both backends back to back (in alternating order, so a
    drift in the machine's load cancels), and a ratio is taken within the round; the figures
    are medians over rounds.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    samples: dict[str, list[float]] = {}
    try:
        for rnd in range(budget.train_reps):
            for obs in OBS:
                env = GridParallelEnv("HoleyGrid", observation=obs)
                space, max_steps = env.observation_space("agent_0"), env.core.max_steps
                options = {"env": "HoleyGrid", "observation": obs}
                makers: dict[str, tuple[Callable[[], Any], bool]] = {
                    "ceiling": (lambda sp=space, ms=max_steps: _ceiling_vec(sp, ms), False),
                    **{
                        b: (lambda b=b, o=options: _make_project_vec(o, b), False) for b in BACKENDS
                    },
                    # what crop-marl train runs with --vec native (fast_torch is its default)
                    FAST: (lambda o=options: _make_project_vec(o, "native"), True),
                }
                order = list(makers) if rnd % 2 == 0 else list(reversed(makers))
                runs = {name: _train_sample(*makers[name], budget) for name in order}
                ceiling = runs["ceiling"]
                for name, run in runs.items():
                    samples.setdefault(train_key(name, obs), []).append(run.rate)
                    if name != "ceiling":
                        ratio = run.rate / ceiling.rate
                        samples.setdefault(ratio_key(name, obs), []).append(ratio)
                for backend in BACKENDS:
                    # the update phase is the same work in both runs, so its difference is noise:
                    # this ratio charges only the rollouts' difference to the env
                    extra = runs[backend].rollout_seconds - ceiling.rollout_seconds
                    rollout_ratio = ceiling.seconds / (ceiling.seconds + extra)
                    samples.setdefault(rollout_ratio_key(backend, obs), []).append(rollout_ratio)
        result = {k: statistics.median(v) for k, v in samples.items()}
        result.update(_train_profile(budget))
    finally:
        torch.set_num_threads(threads)
    return result


@dataclass(frozen=True)
class _TrainRun:
    rate: float  # timesteps per CPU second
    seconds: float  # CPU seconds of learn()
    rollout_seconds: float  # of which collecting rollouts


def _train_sample(make_venv: Callable[[], Any], fast_torch: bool, budget: Budget) -> _TrainRun:
    from stable_baselines3 import PPO

    from ..rl.train import fast_torch_kwargs, fast_torch_learning

    venv = make_venv()
    hyper = fast_torch_kwargs("ppo", fast_torch, budget.train_hyper)
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **hyper)
    timer = _rollout_timer()
    with fast_torch_learning(model, fast_torch):
        t0 = _cpu()
        model.learn(total_timesteps=budget.train_steps, callback=timer)
        took = _cpu() - t0
    venv.close()
    return _TrainRun(model.num_timesteps / took, took, timer.seconds)


def _rollout_timer() -> Any:
    """An SB3 callback summing the CPU seconds between each rollout's start and end."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutTimer(BaseCallback):
        seconds = 0.0
        _start = 0.0

        def _on_rollout_start(self) -> None:
            self._start = _cpu()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.seconds += _cpu() - self._start

    return RolloutTimer()


def _train_profile(budget: Budget) -> dict[str, float]:
    """µs of the parts of one PPO rollout step (HoleyGrid Full, 4 envs): obs → float tensor,
    the policy's forward pass (sampling included), and a step of each vector env."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import obs_as_tensor

    options = {"env": "HoleyGrid", "observation": "full"}
    venvs = {b: _make_project_vec(options, b) for b in BACKENDS}
    env = GridParallelEnv(**options)
    venvs["ceiling"] = _ceiling_vec(env.observation_space("agent_0"), env.core.max_steps)
    model = PPO("MlpPolicy", venvs["native"], seed=0, device="cpu", verbose=0)
    obs = venvs["native"].reset()
    policy = model.policy
    tensor = obs_as_tensor(obs, policy.device)

    def to_float(n: int) -> int:
        for _ in range(n):
            obs_as_tensor(obs, policy.device).float()
        return n

    def forward(n: int) -> int:
        with torch.no_grad():
            for _ in range(n):
                policy(tensor)
        return n

    samplers = {
        OBS_TO_FLOAT_KEY: _sampler(to_float, budget.vec_seconds, 200),
        FORWARD_KEY: _sampler(forward, budget.vec_seconds, 200),
    }
    for name, venv in venvs.items():
        run = _vec_runner(venv)
        per_slot = venv.num_envs
        samplers[step_us_key(name)] = lambda run=run, n=per_slot: (
            _timed(run, budget.vec_seconds, 200) / n
        )
    return {k: 1e6 / v for k, v in _median_rates(samplers, budget.reps).items()}


# --------------------------------------------------------------------------- batched trainer


def _batched_sample(n_runs: int, budget: Budget) -> tuple[float, float, float]:
    """(timesteps/s summed over the runs, update share, ms a minibatch step) of the batched
    trainer training ``n_runs`` seeds of HoleyGrid Radius, ``budget.train_steps`` each."""
    import torch

    from ..rl.batched import BatchTrainer, make_run
    from ..rl.train import RunConfig

    runs = [
        make_run(
            RunConfig(
                env="HoleyGrid",
                observation=BATCHED_OBS,
                seed=seed,
                steps=budget.train_steps,
                n_envs=VEC_COPIES,
                hyperparams=dict(budget.train_hyper),
                trainer="batched",
            )
        )
        for seed in range(n_runs)
    ]
    trainer = BatchTrainer(runs, torch.device("cpu"))
    t0 = _cpu()
    trainer.train()
    took = _cpu() - t0
    model = runs[0].model
    minibatches = model._n_updates * -(-model.n_steps * model.env.num_envs // model.batch_size)
    update = trainer.seconds["update"]
    return n_runs * model.num_timesteps / took, update / took, 1e3 * update / max(minibatches, 1)


def bench_batched(budget: Budget) -> dict[str, float]:
    """The batched trainer at 1, 8 and 32 runs against SB3 (native vec env, fast_torch), PPO on
    HoleyGrid Radius with the same settings and budget per run, in interleaved rounds (order
    reversed every other round); speed-ups are taken within a round, figures are medians."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    options = {"env": "HoleyGrid", "observation": BATCHED_OBS}
    samples: dict[str, list[float]] = {}
    try:
        for rnd in range(budget.train_reps):
            order: list[int | str] = ["sb3", *BATCHED_RUNS]
            rates: dict[int | str, float] = {}
            for what in order if rnd % 2 == 0 else reversed(order):
                if what == "sb3":
                    run = _train_sample(lambda: _make_project_vec(options, "native"), True, budget)
                    rates["sb3"] = run.rate
                    continue
                rate, share, ms = _batched_sample(int(what), budget)
                rates[what] = rate
                samples.setdefault(batched_key("update_share", what), []).append(share)
                samples.setdefault(batched_key("update_ms_per_minibatch", what), []).append(ms)
            for what, rate in rates.items():
                samples.setdefault(batched_key("steps_per_second", what), []).append(rate)
            for n in BATCHED_RUNS:
                samples.setdefault(batched_speedup_key(n), []).append(rates[n] / rates["sb3"])
    finally:
        torch.set_num_threads(threads)
    return {k: statistics.median(v) for k, v in samples.items()}


# --------------------------------------------------------------------------- evaluation share


def bench_eval(budget: Budget) -> dict[str, float]:
    from ..rl.train import RunConfig, train

    config = RunConfig(
        env=EVAL_ENV,
        observation="radius",
        seed=0,
        steps=budget.eval_steps,
        hyperparams=dict(budget.eval_hyper),
    )
    with tempfile.TemporaryDirectory(prefix="crop-marl-bench-") as tmp:
        summary = train(config, Path(tmp) / "run", force=True)
        rows = (Path(tmp) / "run" / "metrics.csv").read_text().count("\n") - 1
    wall, evals = summary["wall_seconds"], summary["eval_seconds"]
    per_eval = evals / max(rows, 1)
    per_step = (wall - evals) / max(summary["steps"], 1)
    rollout = config.n_envs * int(config.hyperparams.get("n_steps", 2048))
    total = math.ceil(EVAL_BUDGET / rollout) * rollout
    n_evals = total // config.eval_every + 1
    projected = n_evals * per_eval / (n_evals * per_eval + total * per_step)
    return {
        EVAL_SHARE_KEY: summary["eval_share"],
        EVAL_PROJECTED_KEY: projected,
        EVAL_SECONDS_KEY: per_eval,
    }


# --------------------------------------------------------------------------- sweeps


def _sweep_spec(budget: Budget, workers: int) -> Any:
    from .sweep_spec import parse_spec

    return parse_spec(
        {
            "name": f"bench-{workers}-workers",
            "seeds": list(range(budget.sweep_runs)),
            "defaults": {"hyperparams": dict(budget.train_hyper)},
            "experiment": [{"env": "HoleyGrid", "steps": budget.sweep_steps}],
            "method": [{"observation": "radius"}],
        },
        source="<bench>",
    )


def bench_sweep(budget: Budget) -> dict[str, float]:
    """Wall time of :func:`crop_marl.experiments.sweep.run_sweep`, same runs, 1 and 2 workers."""
    from rich.console import Console

    # Start the sweep's worker server (forkserver, which preloads torch) before timing, so that
    # neither measurement pays for it.
    context = getattr(sweep, "_context", None)
    if context is not None:
        ctx = context(start=True)
        warm = ctx.Process(target=os.getpid)
        warm.start()
        warm.join()
    # Rounds alternate the order (1 then 2 workers, then 2 then 1), so a drift in the machine's
    # speed cancels; single pairs vary by more than the sweep_scaling target's margin.
    seconds: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory(prefix="crop-marl-bench-") as tmp:
        for rnd in range(budget.sweep_rounds):
            for workers in (1, 2) if rnd % 2 == 0 else (2, 1):
                t0 = time.perf_counter()
                result = sweep.run_sweep(
                    _sweep_spec(budget, workers),
                    Path(tmp) / f"r{rnd}w{workers}",
                    workers=workers,
                    console=Console(file=io.StringIO()),
                )
                seconds[workers].append(time.perf_counter() - t0)
                if result.exit_code != 0:
                    raise RuntimeError(
                        f"the bench sweep with {workers} workers failed: {result.outcomes}"
                    )
    one, two = statistics.mean(seconds[1]), statistics.mean(seconds[2])
    return {"sweep_scaling": one / two, "sweep_seconds.1": one, "sweep_seconds.2": two}


# --------------------------------------------------------------------------- the whole bench

SECTIONS: dict[str, Callable[[Budget], dict[str, float]]] = {
    "env": bench_envs,
    "obs": bench_obs,
    "vec": bench_vec,
    "train": bench_train,
    "batched": bench_batched,
    "eval": bench_eval,
    "sweep": bench_sweep,
}


def _meta(budget: Budget) -> dict[str, Any]:
    from ..rl.train import cpu_model, versions

    return {
        "mode": budget.mode,
        "budget": dict(budget.__dict__),
        "cpu": cpu_model(),
        "timer": "process_time (CPU seconds of this process); sweep: wall time",
        "statistic": (
            f"median of {budget.reps} interleaved samples ({budget.train_reps} paired rounds "
            "for training)"
        ),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "load_average_start": list(os.getloadavg()),
        "versions": versions(),
    }


def run_bench(
    quick: bool, sections: list[str] | None = None, log: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring for the keys).

    Args:
        quick: the CI mode (about a minute) instead of the full one (several minutes).
        sections: a subset of ``SECTIONS`` (default: all).
        log: called with a line as each section starts.
    """
    budget = QUICK if quick else FULL
    chosen = list(SECTIONS) if sections is None else sections
    unknown = set(chosen) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown bench sections {sorted(unknown)}; known: {list(SECTIONS)}")
    result: dict[str, Any] = {"meta": _meta(budget)}
    t0 = time.perf_counter()
    for name in chosen:
        if log:
            log(f"bench: {name} …")
        s0 = time.perf_counter()
        result.update(SECTIONS[name](budget))
        result["meta"][f"seconds.{name}"] = round(time.perf_counter() - s0, 2)
    result["meta"]["seconds"] = round(time.perf_counter() - t0, 2)
    result["meta"]["load_average_end"] = list(os.getloadavg())
    result["targets"] = {
        key: {
            "what": what,
            "direction": op,
            "target": bound,
            "value": result[key],
            "met": result[key] >= bound if op == ">=" else result[key] <= bound,
        }
        for key, (what, op, bound) in TARGETS.items()
        if key in result
    }
    return result


# --------------------------------------------------------------------------- output


def _rate(value: float) -> str:
    return f"{value / 1e3:,.1f}k" if value >= 1e3 else f"{value:,.0f}"


@dataclass(frozen=True)
class TableData:
    """One table of the bench's output: what :func:`print_tables` draws (columns after the first
    right-aligned when ``numbers``)."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    caption: str = ""
    numbers: bool = True


def report_items(result: dict[str, Any]) -> list[TableData | str]:
    """The tables and one-line figures of a bench result, in print order, as plain data.

    Only the sections present in ``result`` appear (``--only`` runs some).
    """
    items: list[TableData | str] = []
    meta = result["meta"]
    if any(k.startswith("env.") for k in result):
        rows = [
            [f"{view} {env}", *(_rate(result[env_key(view, env, o)]) for o in OBS)]
            for view in VIEWS
            for env in ENVS
        ]
        multi = f"{_rate(result[MULTI_KEY])} ({_rate(result[AGENT_STEPS_KEY])} agent-steps)"
        rows.append([f"parallel {MULTI_ENV}", *(multi if o == "radius" else "" for o in OBS)])
        if obs_key("full") in result:
            rows.append(["obs function (µs/call)", *(f"{result[obs_key(o)]:.2f}" for o in OBS)])
        items.append(TableData("one env, random actions (steps/s)", ["view / env", *OBS], rows))
    elif obs_key("full") in result:
        items.append("obs µs/call: " + ", ".join(f"{o} {result[obs_key(o)]:.2f}" for o in OBS))
    dummy = vec_key("dummy_gym")
    if dummy in result:
        rows = [
            [key[len("vec.") :], _rate(value), f"{value / result[dummy]:.2f}"]
            for key, value in result.items()
            if key.startswith("vec.")
        ]
        title = f"vector env, {VEC_COPIES} copies of HoleyGrid Full (slot-steps/s)"
        items.append(TableData(title, ["path", "steps/s", "× dummy_gym"], rows))
    if train_key("ceiling", "full") in result:
        short = {"supersuit": "ss", "native": "native"}
        columns = ["obs", "ceiling", *BACKENDS, *(f"{short[b]} ratio" for b in BACKENDS)]
        columns += [*(f"{short[b]} rollout ratio" for b in BACKENDS), "native+fast_torch ratio"]
        rows = [
            [
                obs,
                *(f"{result[train_key(n, obs)]:,.0f}" for n in ("ceiling", *BACKENDS)),
                *(f"{result[ratio_key(b, obs)]:.3f}" for b in BACKENDS),
                *(f"{result[rollout_ratio_key(b, obs)]:.3f}" for b in BACKENDS),
                f"{result[ratio_key(FAST, obs)]:.3f}",
            ]
            for obs in OBS
        ]
        caption = (
            "ratio: whole learn(); rollout ratio: only the rollout phases' difference charged to "
            "the env (ss = supersuit); native+fast_torch: crop-marl's training path (fused Adam, "
            "no distribution checks) against the same SB3-default ceiling"
        )
        title = "PPO on HoleyGrid (timesteps/s) and ratios to the do-nothing ceiling"
        items.append(TableData(title, columns, rows, caption))
        steps = ", ".join(f"{n} {result[step_us_key(n)]:.1f}" for n in ("ceiling", *BACKENDS))
        items.append(
            "one PPO rollout step, in µs (HoleyGrid Full, 4 envs): "
            f"obs→float {result[OBS_TO_FLOAT_KEY]:.1f}, "
            f"policy forward {result[FORWARD_KEY]:.1f}, vec env step: {steps}"
        )
    if batched_speedup_key(8) in result:
        rows = [["SB3 native+fast_torch", _rate(result[batched_key("steps_per_second", "sb3")])]]
        rows[0] += ["1", "", ""]
        rows += [
            [
                f"batched, {n} run{'s' if n > 1 else ''}",
                _rate(result[batched_key("steps_per_second", n)]),
                f"{result[batched_speedup_key(n)]:.2f}",
                f"{result[batched_key('update_share', n)]:.0%}",
                f"{result[batched_key('update_ms_per_minibatch', n)]:.2f}",
            ]
            for n in BATCHED_RUNS
        ]
        title = f"batched trainer, PPO on HoleyGrid {BATCHED_OBS} (timesteps/s, summed over runs)"
        columns = ["trainer", "steps/s", "× SB3", "in updates", "ms a minibatch step"]
        caption = "× SB3: the median over rounds of the ratio within each round"
        items.append(TableData(title, columns, rows, caption))
    if EVAL_SHARE_KEY in result:
        items.append(
            f"evaluation share of a {meta['budget']['eval_steps']:,}-step {EVAL_ENV} run: "
            f"{result[EVAL_SHARE_KEY]:.1%} ({result[EVAL_SECONDS_KEY]:.2f} s an evaluation; "
            f"projected to 200k steps: {result[EVAL_PROJECTED_KEY]:.1%})"
        )
    if "sweep_scaling" in result:
        items.append(
            f"sweep: {meta['budget']['sweep_runs']} runs, mean of "
            f"{meta['budget']['sweep_rounds']} round(s): "
            f"1 worker {result['sweep_seconds.1']:.1f} s, "
            f"2 workers {result['sweep_seconds.2']:.1f} s → scaling {result['sweep_scaling']:.2f}×"
        )
    if result.get("targets"):
        rows = []
        for target in result["targets"].values():
            fmt = (lambda v: f"{v:.3f}") if target["target"] < 10 else _rate
            needed = {">=": "≥ ", "<=": "≤ "}[target["direction"]] + fmt(target["target"])
            met = "[green]yes[/]" if target["met"] else "[red]no[/]"
            rows.append([target["what"], fmt(target["value"]), needed, met])
        items.append(
            TableData("targets", ["target", "figure", "needed", "met"], rows, numbers=False)
        )
    return items


def print_tables(result: dict[str, Any], console: Any = None) -> None:
    """Draw :func:`report_items` of ``result`` with rich, under a line on how it was measured."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    meta = result["meta"]
    console.print(
        f"[bold]crop-marl bench[/] ({meta['mode']} mode, {meta['statistic']}, CPU-time rates; "
        f"{meta['cpu_count']} CPUs, load {meta['load_average_start'][0]:.2f} → "
        f"{meta.get('load_average_end', [math.nan])[0]:.2f}, {meta.get('seconds', 0):.0f} s)"
    )
    for item in report_items(result):
        if isinstance(item, str):
            console.print(item)
            continue
        table = Table(title=item.title, caption=item.caption or None)
        for k, column in enumerate(item.columns):
            table.add_column(column, justify="right" if item.numbers and k else "left")
        for row in item.rows:
            table.add_row(*row)
        console.print(table)


def cmd_bench(args: argparse.Namespace) -> int:
    result = run_bench(args.quick, args.only, log=lambda line: print(line, file=sys.stderr))
    print_tables(result)
    if args.json:
        Path(args.json).write_text(
            json.dumps(result, indent=2, sort_keys=True) + "\n", encoding="utf-8"
        )
        print(f"wrote {args.json}")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``crop-marl bench`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "bench", help="measure env, vector-env, training, eval and sweep speed"
    )
    p.add_argument("--quick", action="store_true", help="the CI mode: about a minute")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument(
        "--only",
        action="append",
        choices=list(SECTIONS),
        default=None,
        help="run only this section (repeatable)",
    )
    p.set_defaults(func=cmd_bench)


__all__ = ["add_parser", "run_bench", "report_items", "print_tables", "SECTIONS", "QUICK", "FULL"]
