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
import json
import math
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

VIEWS = ("parallel", "aec", "gym")
ENVS = ("HoleyGrid", "Maze11", "Mazes11")
OBS = ("full", "radius", "action", "object", "rad")
MULTI_ENV = "HoleyGrid_4a"
VEC_COPIES = 4
EVAL_ENV = "Mazes7"
EVAL_BUDGET = 200_000
BACKENDS = ("supersuit", "native")  # crop_marl.rl.vec.BACKENDS, without importing SB3 for the CLI
FAST = "native_fast_torch"  # the native vec env with RunConfig.fast_torch
VEC_KEYS = {"supersuit": "supersuit_path", "native": "native"}

TARGETS: dict[str, tuple[str, str, float]] = {  # key: (what, ">=" or "<=", bound)
    **{
        f"env.parallel.HoleyGrid.{o}": (
            f"parallel HoleyGrid {o}",
            ">=",
            150e3 if o == "full" else 100e3,
        )
        for o in OBS
    },
    **{f"env.gym.HoleyGrid.{o}": (f"gym HoleyGrid {o}", ">=", 200e3) for o in OBS},
    **{f"env.aec.HoleyGrid.{o}": (f"AEC HoleyGrid {o}", ">=", 50e3) for o in OBS},
    f"env.parallel.{MULTI_ENV}.radius": ("4-agent HoleyGrid radius (env steps)", ">=", 50e3),
    **{f"train_ratio_to_ceiling.{o}": (f"PPO {o}, native vec / ceiling", ">=", 0.95) for o in OBS},
    "sweep_scaling": ("sweep, 2 workers / 1 worker", ">=", 1.8),
    f"eval_share.{EVAL_ENV}_projected_200k": (f"evaluation share, {EVAL_ENV} 200k run", "<=", 0.10),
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
    # a shortened PPO iteration: rollouts weigh ~3x more than with the defaults, so the quick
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
    from ..env.parallel_env import GridParallelEnv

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
    from ..env.parallel_env import env as aec_env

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
    from ..env.gym_env import GridEnv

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
                samplers[f"env.{view}.{env_name}.{obs}"] = _sampler(run, budget.env_seconds)
    for count, key in ((False, "env"), (True, "agent_steps")):
        run = _parallel_runner(MULTI_ENV, "radius", count_agents=count)
        run(200)
        samplers[f"{key}.parallel.{MULTI_ENV}.radius"] = _sampler(run, budget.env_seconds)
    return _median_rates(samplers, budget.reps)


def _sampler(run: Callable[[int], int], seconds: float, chunk: int = 500) -> Callable[[], float]:
    return lambda: _timed(run, seconds, chunk)


def bench_obs(budget: Budget) -> dict[str, float]:
    """µs per call of each observation function, cycling over HoleyGrid's free cells."""
    from ..env.core import GridCore
    from ..env.grid import AGENT, free_cells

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
        samplers[f"obs_us.{obs}"] = _sampler(run, budget.env_seconds, chunk=10 * len(pairs))
    rates = _median_rates(samplers, budget.reps)
    return {k: 1e6 / v for k, v in rates.items()}


# --------------------------------------------------------------------------- vector envs


def _make_project_vec(env_options: dict[str, Any], backend: str, seed: int = 0) -> Any:
    from ..rl.vec import make_vec_env

    return make_vec_env(env_options, VEC_COPIES, seed, backend=backend)


def _dummy_gym(obs: str) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from ..env.gym_env import GridEnv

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
    venvs = {f"vec.{VEC_KEYS[b]}": _make_project_vec(options, b) for b in BACKENDS}
    venvs["vec.dummy_gym"] = _dummy_gym("full")
    samplers = {}
    for key, venv in venvs.items():
        run = _vec_runner(venv)
        run(100)
        samplers[key] = _sampler(run, budget.vec_seconds, chunk=200)
    return _median_rates(samplers, budget.reps)


# --------------------------------------------------------------------------- training


def _nothing_env(space: Any, max_steps: int) -> Any:
    """A Gymnasium env with ``space`` as observation space that does nothing, fast."""
    import gymnasium
    from gymnasium.spaces import Discrete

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

    from ..env.parallel_env import GridParallelEnv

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
                    samples.setdefault(f"train.{name}.{obs}", []).append(run.rate)
                samples.setdefault(f"train_ratio_to_ceiling_{FAST}.{obs}", []).append(
                    runs[FAST].rate / ceiling.rate
                )
                for backend in BACKENDS:
                    suffix = "" if backend == "native" else "_supersuit"
                    ratio = runs[backend].rate / ceiling.rate
                    samples.setdefault(f"train_ratio_to_ceiling{suffix}.{obs}", []).append(ratio)
                    # the update phase is the same work in both runs, so its difference is noise:
                    # this ratio charges only the rollouts' difference to the env
                    extra = runs[backend].rollout_seconds - ceiling.rollout_seconds
                    rollout_ratio = ceiling.seconds / (ceiling.seconds + extra)
                    samples.setdefault(f"train_rollout_ratio.{backend}.{obs}", []).append(
                        rollout_ratio
                    )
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

    from ..rl.train import fast_torch_learning

    venv = make_venv()
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **budget.train_hyper)
    collect = model.collect_rollouts
    rollout = 0.0

    def timed_collect(*args: Any, **kwargs: Any) -> Any:
        nonlocal rollout
        t0 = _cpu()
        try:
            return collect(*args, **kwargs)
        finally:
            rollout += _cpu() - t0

    model.collect_rollouts = timed_collect  # type: ignore[method-assign]
    with fast_torch_learning(model, fast_torch):
        t0 = _cpu()
        model.learn(total_timesteps=budget.train_steps)
        took = _cpu() - t0
    venv.close()
    return _TrainRun(model.num_timesteps / took, took, rollout)


def _train_profile(budget: Budget) -> dict[str, float]:
    """µs of the parts of one PPO rollout step (HoleyGrid Full, 4 envs): obs → float tensor,
    the policy's forward pass (sampling included), and a step of each vector env."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import obs_as_tensor

    from ..env.parallel_env import GridParallelEnv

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
        "train_profile.obs_to_float_us": _sampler(to_float, budget.vec_seconds, 200),
        "train_profile.policy_forward_us": _sampler(forward, budget.vec_seconds, 200),
    }
    for name, venv in venvs.items():
        run = _vec_runner(venv)
        per_slot = venv.num_envs
        samplers[f"train_profile.env_step_us.{name}"] = lambda run=run, n=per_slot: (
            _timed(run, budget.vec_seconds, 200) / n
        )
    return {k: 1e6 / v for k, v in _median_rates(samplers, budget.reps).items()}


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
        f"eval_share.{EVAL_ENV}": summary["eval_share"],
        f"eval_share.{EVAL_ENV}_projected_200k": projected,
        f"eval_seconds_per_evaluation.{EVAL_ENV}": per_eval,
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
    import io

    from rich.console import Console

    from . import sweep

    # Start the sweep's worker server (forkserver, which preloads torch) before timing, so that
    # neither measurement pays for it.
    context = getattr(sweep, "_context", None)
    if context is not None:
        ctx = context(start=True)
        warm = ctx.Process(target=os.getpid)
        warm.start()
        warm.join()
    # Rounds alternate the order (1 then 2 workers, then 2 then 1), so a drift in the machine's
    # speed cancels; single pairs measured 1.75x to 2.06x here.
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
    "eval": bench_eval,
    "sweep": bench_sweep,
}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _meta(budget: Budget) -> dict[str, Any]:
    from ..rl.train import versions

    return {
        "mode": budget.mode,
        "budget": dict(budget.__dict__),
        "cpu": _cpu_model(),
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


def print_tables(result: dict[str, Any], console: Any = None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    meta = result["meta"]
    console.print(
        f"[bold]crop-marl bench[/] ({meta['mode']} mode, {meta['statistic']}, CPU-time rates; "
        f"{meta['cpu_count']} CPUs, load {meta['load_average_start'][0]:.2f} → "
        f"{meta.get('load_average_end', [math.nan])[0]:.2f}, {meta.get('seconds', 0):.0f} s)"
    )
    if any(k.startswith("env.") for k in result):
        table = Table(title="one env, random actions (steps/s)")
        table.add_column("view / env")
        for obs in OBS:
            table.add_column(obs, justify="right")
        for view in VIEWS:
            for env_name in ENVS:
                table.add_row(
                    f"{view} {env_name}",
                    *(_rate(result[f"env.{view}.{env_name}.{o}"]) for o in OBS),
                )
        key = f"parallel.{MULTI_ENV}.radius"
        table.add_row(
            f"parallel {MULTI_ENV}",
            "",
            f"{_rate(result['env.' + key])} ({_rate(result['agent_steps.' + key])} agent-steps)",
            "",
            "",
            "",
        )
        if "obs_us.full" in result:
            table.add_row("obs function (µs/call)", *(f"{result[f'obs_us.{o}']:.2f}" for o in OBS))
        console.print(table)
    elif "obs_us.full" in result:
        console.print("obs µs/call: " + ", ".join(f"{o} {result[f'obs_us.{o}']:.2f}" for o in OBS))
    if "vec.dummy_gym" in result:
        table = Table(title=f"vector env, {VEC_COPIES} copies of HoleyGrid Full (slot-steps/s)")
        table.add_column("path")
        table.add_column("steps/s", justify="right")
        table.add_column("× dummy_gym", justify="right")
        for key in [k for k in result if k.startswith("vec.")]:
            table.add_row(
                key[4:], _rate(result[key]), f"{result[key] / result['vec.dummy_gym']:.2f}"
            )
        console.print(table)
    if "train.ceiling.full" in result:
        table = Table(
            title="PPO on HoleyGrid (timesteps/s) and ratios to the do-nothing ceiling",
            caption="ratio: whole learn(); rollout ratio: only the rollout phases' difference "
            "charged to the env (ss = supersuit); native+fast_torch: crop-marl's training path "
            "(fused Adam, no distribution checks) against the same SB3-default ceiling",
        )
        columns = ["obs", "ceiling", "supersuit", "native", "ss ratio", "native ratio"]
        columns += ["ss rollout ratio", "native rollout ratio", "native+fast_torch ratio"]
        for col in columns:
            table.add_column(col, justify="right" if col != "obs" else "left")
        for obs in OBS:
            suffix = {"native": "", "supersuit": "_supersuit"}
            table.add_row(
                obs,
                f"{result[f'train.ceiling.{obs}']:,.0f}",
                *(f"{result[f'train.{b}.{obs}']:,.0f}" for b in BACKENDS),
                *(f"{result[f'train_ratio_to_ceiling{suffix[b]}.{obs}']:.3f}" for b in BACKENDS),
                *(f"{result[f'train_rollout_ratio.{b}.{obs}']:.3f}" for b in BACKENDS),
                f"{result[f'train_ratio_to_ceiling_{FAST}.{obs}']:.3f}",
            )
        console.print(table)
        console.print(
            "one PPO rollout step, in µs (HoleyGrid Full, 4 envs): "
            f"obs→float {result['train_profile.obs_to_float_us']:.1f}, "
            f"policy forward {result['train_profile.policy_forward_us']:.1f}, vec env step: "
            + ", ".join(
                f"{b} {result[f'train_profile.env_step_us.{b}']:.1f}"
                for b in ("ceiling", *BACKENDS)
            )
        )
    if f"eval_share.{EVAL_ENV}" in result:
        console.print(
            f"evaluation share of a {meta['budget']['eval_steps']:,}-step {EVAL_ENV} run: "
            f"{result[f'eval_share.{EVAL_ENV}']:.1%} "
            f"({result[f'eval_seconds_per_evaluation.{EVAL_ENV}']:.2f} s an evaluation; "
            f"projected to 200k steps: {result[f'eval_share.{EVAL_ENV}_projected_200k']:.1%})"
        )
    if "sweep_scaling" in result:
        console.print(
            f"sweep: {meta['budget']['sweep_runs']} runs, mean of "
            f"{meta['budget']['sweep_rounds']} round(s): "
            f"1 worker {result['sweep_seconds.1']:.1f} s, "
            f"2 workers {result['sweep_seconds.2']:.1f} s → scaling {result['sweep_scaling']:.2f}×"
        )
    if result.get("targets"):
        table = Table(title="targets")
        for col in ("target", "figure", "needed", "met"):
            table.add_column(col)
        for t in result["targets"].values():
            fmt = (lambda v: f"{v:.3f}") if t["target"] < 10 else _rate
            table.add_row(
                t["what"],
                fmt(t["value"]),
                {">=": "≥ ", "<=": "≤ "}[t["direction"]] + fmt(t["target"]),
                "[green]yes[/]" if t["met"] else "[red]no[/]",
            )
        console.print(table)


def cmd_bench(args: argparse.Namespace) -> int:
    import sys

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


__all__ = ["add_parser", "run_bench", "print_tables", "SECTIONS", "QUICK", "FULL"]
