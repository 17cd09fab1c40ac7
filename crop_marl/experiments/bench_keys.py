"""The bench's vocabulary: its stable JSON keys, the project's performance targets on them, and
the budgets of the quick and full modes (the list of keys is :mod:`crop_marl.experiments.bench`'s
docstring).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.

VIEWS = ("parallel", "aec", "gym")


ENVS = ("HoleyGrid", "Maze11", "Mazes11")


OBS = ("full", "radius", "action", "object", "rad")


MULTI_ENV = "HoleyGrid_4a"


VEC_COPIES = 4


EVAL_ENV = "Mazes7"


EVAL_BUDGET = 200_000


FAST = "native_fast_torch"  # the native vec env with RunConfig.fast_torch


VEC_KEYS = {"supersuit": "supersuit_path", "native": "native"}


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


EVAL_JOINT_RUNS = 8


EVAL_JOINT_KEY = f"eval_joint_speedup.{EVAL_ENV}.{EVAL_JOINT_RUNS}"


EVAL_JOINT_SECONDS_KEY = f"eval_joint_seconds.{EVAL_ENV}.{EVAL_JOINT_RUNS}"


EVAL_ALONE_SECONDS_KEY = f"eval_alone_seconds.{EVAL_ENV}.{EVAL_JOINT_RUNS}"


BATCHED_RUNS = (1, 8, 32)


BATCHED_OBS = "radius"


WALL_RUNS = 8
"""Runs of the bench's wall-clock workload (``train_batched.wall_seconds.*``)."""


def batched_speedup_key(runs: int) -> str:
    """The batched trainer's rate at ``runs`` runs over SB3's (8 runs: no suffix)."""
    return "train_batched_speedup" + ("" if runs == 8 else f"_{runs}")


MAPPO_RATIO_KEY = "train_batched.mappo_time_ratio"
"""CPU time of 8 MAPPO runs over 8 shared-parameter PPO runs, batched, in the same round."""


def batched_key(figure: str, runs: int | str) -> str:
    """A batched-trainer figure (``steps_per_second``, ``update_share``,
    ``update_ms_per_minibatch``, ``wall_seconds``, ``wall_steps_per_second``) at ``runs`` runs
    (``sb3`` for SB3's)."""
    return f"train_batched.{figure}.{runs}"


def numerics_key(figure: str, setting: str | None = None) -> str:
    """A figure of the numerics section (``bmm_us``, ``train_batched.steps_per_second``,
    ``portable_time_ratio``) under one of its settings (``native``, ``portable``, …)."""
    return f"numerics.{figure}" + ("" if setting is None else f".{setting}")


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
    batched_speedup_key(8): ("batched trainer, 8 runs / SB3 native+fast_torch", ">=", 12.0),
    MAPPO_RATIO_KEY: ("batched trainer, 8 MAPPO runs / 8 PPO runs (time)", "<=", 1.5),
    batched_key("update_share", 8): ("batched trainer, 8 runs: share of CPU in updates", ">=", 0.7),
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
