"""Bench sections that train: PPO through each vector env against a do-nothing ceiling, one
rollout step in its parts, the batched trainer against SB3, the evaluation's share of a run and
the sweep's scaling over workers.
"""

from __future__ import annotations

import io
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium.spaces import Discrete

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from ..gridworld.parallel_env import GridParallelEnv
from ..rl.choices import VEC_BACKENDS as BACKENDS
from . import sweep
from .bench_envs import cpu, make_project_vec, median_rates, sampler, timed, vec_runner
from .bench_keys import (
    BATCHED_OBS,
    BATCHED_RUNS,
    EVAL_ALONE_SECONDS_KEY,
    EVAL_BUDGET,
    EVAL_ENV,
    EVAL_JOINT_KEY,
    EVAL_JOINT_RUNS,
    EVAL_JOINT_SECONDS_KEY,
    EVAL_PROJECTED_KEY,
    EVAL_SECONDS_KEY,
    EVAL_SHARE_KEY,
    FAST,
    FORWARD_KEY,
    MAPPO_RATIO_KEY,
    OBS,
    OBS_TO_FLOAT_KEY,
    VEC_COPIES,
    WALL_RUNS,
    Budget,
    batched_key,
    batched_speedup_key,
    ratio_key,
    rollout_ratio_key,
    step_us_key,
    train_key,
)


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
                    **{b: (lambda b=b, o=options: make_project_vec(o, b), False) for b in BACKENDS},
                    # what crop-marl train runs with --vec native (fast_torch is its default)
                    FAST: (lambda o=options: make_project_vec(o, "native"), True),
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

    from ..rl.algorithms import fast_torch_kwargs, fast_torch_learning

    venv = make_venv()
    hyper = fast_torch_kwargs("ppo", fast_torch, budget.train_hyper)
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **hyper)
    timer = _rollout_timer()
    with fast_torch_learning(model, fast_torch):
        t0 = cpu()
        model.learn(total_timesteps=budget.train_steps, callback=timer)
        took = cpu() - t0
    venv.close()
    return _TrainRun(model.num_timesteps / took, took, timer.seconds)


def _rollout_timer() -> Any:
    """An SB3 callback summing the CPU seconds between each rollout's start and end."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutTimer(BaseCallback):
        seconds = 0.0
        _start = 0.0

        def _on_rollout_start(self) -> None:
            self._start = cpu()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.seconds += cpu() - self._start

    return RolloutTimer()


def _train_profile(budget: Budget) -> dict[str, float]:
    """µs of the parts of one PPO rollout step (HoleyGrid Full, 4 envs): obs → float tensor,
    the policy's forward pass (sampling included), and a step of each vector env."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import obs_as_tensor

    options = {"env": "HoleyGrid", "observation": "full"}
    venvs = {b: make_project_vec(options, b) for b in BACKENDS}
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
        OBS_TO_FLOAT_KEY: sampler(to_float, budget.vec_seconds, 200),
        FORWARD_KEY: sampler(forward, budget.vec_seconds, 200),
    }
    for name, venv in venvs.items():
        run = vec_runner(venv)
        per_slot = venv.num_envs
        samplers[step_us_key(name)] = lambda run=run, n=per_slot: (
            timed(run, budget.vec_seconds, 200) / n
        )
    return {k: 1e6 / v for k, v in median_rates(samplers, budget.reps).items()}


def batched_sample(
    n_runs: int, budget: Budget, algo: str = "ppo", deterministic: str = "off"
) -> tuple[float, float, float]:
    """(timesteps/s summed over the runs, update share, ms a minibatch step) of the batched
    trainer training ``n_runs`` seeds of HoleyGrid Radius, ``budget.train_steps`` each, with
    ``algo`` (``"mappo"``: PPO with the centralised critic) and ``deterministic`` (``"portable"``
    needs this process started pinned, :mod:`crop_marl.rl.determinism`)."""
    import torch

    from ..rl.batched import BatchTrainer, make_run

    configs = [_batched_config(seed, budget, algo, deterministic) for seed in range(n_runs)]
    runs = [make_run(config) for config in configs]
    trainer = BatchTrainer(runs, torch.device("cpu"))
    t0 = cpu()
    trainer.train()
    took = cpu() - t0
    model = runs[0].model
    minibatches = model._n_updates * -(-model.n_steps * model.env.num_envs // model.batch_size)
    update = trainer.seconds["update"]
    return n_runs * model.num_timesteps / took, update / took, 1e3 * update / max(minibatches, 1)


def _batched_config(
    seed: int, budget: Budget, algo: str = "ppo", deterministic: str = "off"
) -> Any:
    from ..rl.config import RunConfig

    return RunConfig(
        env="HoleyGrid",
        observation=BATCHED_OBS,
        algo=algo,
        seed=seed,
        steps=budget.train_steps,
        n_envs=VEC_COPIES,
        hyperparams=dict(budget.train_hyper),
        trainer="batched",
        deterministic=deterministic,
    )


def _wall_workload(budget: Budget) -> dict[str, float]:
    """Wall seconds of one fixed workload end to end: :data:`WALL_RUNS` runs of HoleyGrid Radius,
    ``budget.train_steps`` each, built (vec envs, SB3 models) and trained, by the batched trainer
    in one batch and by SB3 (native vec env, fast_torch) one run after another."""
    import torch
    from stable_baselines3 import PPO

    from ..rl.algorithms import fast_torch_kwargs, fast_torch_learning
    from ..rl.batched import BatchTrainer, make_run

    options = {"env": "HoleyGrid", "observation": BATCHED_OBS}
    t0 = time.perf_counter()
    runs = [make_run(_batched_config(seed, budget)) for seed in range(WALL_RUNS)]
    BatchTrainer(runs, torch.device("cpu")).train()
    batched = time.perf_counter() - t0
    steps = sum(r.model.num_timesteps for r in runs)
    t0 = time.perf_counter()
    sb3_steps = 0
    for seed in range(WALL_RUNS):
        venv = make_project_vec(options, "native", seed)
        hyper = fast_torch_kwargs("ppo", True, budget.train_hyper)
        model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **hyper)
        with fast_torch_learning(model, True):
            model.learn(total_timesteps=budget.train_steps)
        sb3_steps += model.num_timesteps
        venv.close()
    sb3 = time.perf_counter() - t0
    return {
        batched_key("wall_seconds", WALL_RUNS): batched,
        batched_key("wall_seconds", "sb3"): sb3,
        batched_key("wall_steps_per_second", WALL_RUNS): steps / batched,
        batched_key("wall_steps_per_second", "sb3"): sb3_steps / sb3,
    }


def bench_batched(budget: Budget) -> dict[str, float]:
    """The batched trainer at 1, 8 and 32 runs against SB3 (native vec env, fast_torch), PPO on
    HoleyGrid Radius with the same settings and budget per run, in interleaved rounds (order
    reversed every other round); speed-ups are taken within a round, figures are medians; then
    one wall-clock timing of a fixed workload (:func:`_wall_workload`)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    options = {"env": "HoleyGrid", "observation": BATCHED_OBS}
    samples: dict[str, list[float]] = {}
    try:
        for rnd in range(budget.train_reps):
            order: list[int | str] = ["sb3", *BATCHED_RUNS, "mappo"]
            rates: dict[int | str, float] = {}
            for what in order if rnd % 2 == 0 else reversed(order):
                if what == "sb3":
                    run = _train_sample(lambda: make_project_vec(options, "native"), True, budget)
                    rates["sb3"] = run.rate
                    continue
                if what == "mappo":
                    rates["mappo"] = batched_sample(8, budget, algo="mappo")[0]
                    continue
                rate, share, ms = batched_sample(int(what), budget)
                rates[what] = rate
                samples.setdefault(batched_key("update_share", what), []).append(share)
                samples.setdefault(batched_key("update_ms_per_minibatch", what), []).append(ms)
            for what, rate in rates.items():
                samples.setdefault(batched_key("steps_per_second", what), []).append(rate)
            # equal budgets: the time ratio is the inverse ratio of the summed rates
            samples.setdefault(MAPPO_RATIO_KEY, []).append(rates[8] / rates["mappo"])
            for n in BATCHED_RUNS:
                samples.setdefault(batched_speedup_key(n), []).append(rates[n] / rates["sb3"])
        result = {k: statistics.median(v) for k, v in samples.items()}
        result.update(_wall_workload(budget))
    finally:
        torch.set_num_threads(threads)
    return result


def bench_eval(budget: Budget) -> dict[str, float]:
    from ..rl.config import RunConfig
    from ..rl.rundir import RunDir
    from ..rl.train import train

    config = RunConfig(
        env=EVAL_ENV,
        observation="radius",
        seed=0,
        steps=budget.eval_steps,
        hyperparams=dict(budget.eval_hyper),
    )
    with tempfile.TemporaryDirectory(prefix="crop-marl-bench-") as tmp:
        summary = train(config, Path(tmp) / "run", force=True)
        rows = len(RunDir(Path(tmp) / "run").read_metrics()["steps"])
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
        **bench_joint_eval(budget),
    }


def bench_joint_eval(budget: Budget) -> dict[str, float]:
    """CPU seconds of one evaluation point of a batch of ``EVAL_JOINT_RUNS`` Radius runs on
    ``EVAL_ENV`` and its evaluating env (the protocol's 100 sampled episodes each, fresh
    policies): each run's evaluations played alone (``run_episodes``, what portable batches
    and SB3 runs do) and all of them together (:mod:`crop_marl.rl.joint_eval`, native CPU
    batches), medians over interleaved rounds after one of each to build cores and starts."""
    import torch

    from ..rl.batched import make_run
    from ..rl.config import RunConfig
    from ..rl.evaluate import run_episodes, sb3_policy
    from ..rl.joint_eval import EvalJob, StackedActors, play_jobs
    from ..rl.stacked import StackedActorCritic
    from ..rl.targets import resolve_targets

    configs = [
        RunConfig(env=EVAL_ENV, observation="radius", seed=s, steps=64, trainer="batched")
        for s in range(EVAL_JOINT_RUNS)
    ]
    models = [make_run(c).model for c in configs]
    targets = resolve_targets(configs[0])
    space = models[0].observation_space
    stack = StackedActorCritic(len(models), int(np.prod(space.shape)), 4, "cpu")
    for s, model in enumerate(models):
        stack.load_sb3(s, model.policy, seed=s)
    jobs = [
        EvalJob(s, t.options, t.episodes, t.deterministic, 1000 * (s + 1))
        for s in range(len(models))
        for t in targets
    ]

    def alone() -> None:
        for job in jobs:
            policy = sb3_policy(models[job.net])
            run_episodes(policy, job.env_options, job.episodes, job.deterministic, job.seed)

    def together() -> None:
        play_jobs(StackedActors.of(stack), jobs)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seconds: dict[str, list[float]] = {"alone": [], "together": []}
        for _ in range(1 + budget.train_reps):
            for name, play in (("alone", alone), ("together", together)):
                t0 = time.process_time()
                play()
                seconds[name].append(time.process_time() - t0)
    finally:
        torch.set_num_threads(threads)
    alone_s = statistics.median(seconds["alone"][1:])
    together_s = statistics.median(seconds["together"][1:])
    return {
        EVAL_ALONE_SECONDS_KEY: alone_s,
        EVAL_JOINT_SECONDS_KEY: together_s,
        EVAL_JOINT_KEY: alone_s / together_s,
    }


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
