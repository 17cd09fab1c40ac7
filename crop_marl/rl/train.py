"""One training run with the paper's protocol: config → vector env → PPO/A2C → run directory.

A run directory holds::

    config.json    everything needed to rerun it (package versions and seed included)
    metrics.csv    one row per evaluation: steps, wall time, every return
    tb/            TensorBoard events (SB3's logger plus the evaluation returns)
    model.zip      the final model
    summary.json   final figures (returns, steps to threshold, time spent evaluating)
    done           written last: a directory without it is unfinished and is redone

Evaluation (:class:`ProtocolEval`) runs at the start, every ``eval_every`` steps and at the end,
without training: the Validation Return on the training env and the Evaluation Return on each of
its evaluating envs, with each env's protocol (holey grids: one greedy episode; mazes: the mean of
100 sampled ones) unless the config overrides it.
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import json
import math
import os
import platform
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from torch.distributions import Distribution

from ..env.augment import Rad
from ..env.core import GridCore
from ..env.crop import Composed, ObservationType, make_observation, observation_params
from ..env.engine import STEP_LIMITS
from ..env.registry import Protocol, get_spec
from . import schedules
from .choices import ALGOS, EVAL_TIMINGS
from .evaluate import EvalResult, run_episodes, sb3_policy
from .vec import BACKENDS, make_vec_env

ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = dict(zip(ALGOS, (PPO, A2C), strict=True))
"""The SB3 class of each ``RunConfig.algo``."""
EVAL_SEED = 1_000_003
"""Evaluation episodes of a run with seed s reset with seeds EVAL_SEED·(s+1) + e."""


@dataclass
class EvalTarget:
    """An env a run is evaluated on: a registered name or layout path, optionally altered."""

    env: str
    n_agents: int | None = None
    random_start: bool | None = None

    @property
    def label(self) -> str:
        label = self.env
        if self.n_agents is not None:
            label += f"@{self.n_agents}a"
        if self.random_start is not None:
            label += "@random" if self.random_start else "@fixed"
        return label

    @classmethod
    def parse(cls, value: str | dict[str, Any] | EvalTarget) -> EvalTarget:
        """``"Maze11"``, ``"HoleyGrid:n_agents=4"``, ``"HoleyGrid:random_start=1"`` or a dict."""
        if isinstance(value, EvalTarget):
            return value
        if isinstance(value, dict):
            unknown = set(value) - {"env", "n_agents", "random_start"}
            if unknown or "env" not in value:
                raise ValueError(
                    f"eval env {value!r}: needs 'env' and may have n_agents, random_start"
                )
            return cls(**value)
        name, _, rest = str(value).partition(":")
        kwargs: dict[str, Any] = {}
        for item in filter(None, rest.split(",")):
            key, _, v = item.partition("=")
            if key == "n_agents" and v.isdigit():
                kwargs[key] = int(v)
            elif key == "random_start" and v in ("0", "1", "true", "false"):
                kwargs[key] = v in ("1", "true")
            else:
                raise ValueError(
                    f"eval env {value!r}: options are n_agents=N and random_start=0|1, got {item!r}"
                )
        return cls(name, **kwargs)


@dataclass
class RunConfig:
    """Everything one run depends on; saved as config.json.

    Attributes:
        env: training env (registered name or layout file).
        observation: observation spec (name, dict, or list), see :func:`make_observation`.
        algo: "ppo" or "a2c", SB3 defaults unless ``hyperparams`` overrides them.
        seed: seeds env resets, RAD draws, SB3, numpy and torch.
        steps: training budget in SB3 timesteps (transitions, summed over env copies and agents).
        stop: stop once the Validation Return reaches this (None: train the whole budget).
        n_envs: env copies (the paper: 4).
        n_agents, random_start, max_steps: env options of the training env.
        step_limit: ``"truncate"`` (Gymnasium's meaning, bootstrapped) or ``"terminate"`` (the
            paper's code: the step limit ends an episode as a termination, not bootstrapped);
            applies to the training and the evaluation envs.
        eval_envs: evaluating envs; None takes the registry's ``evaluate_on``.
        eval_every: steps between evaluations (the paper: 8192).
        eval_episodes, eval_deterministic: override every env's protocol when set.
        eval_timing: ``"after_update"`` or ``"before_update"`` (the paper's), see EVAL_TIMINGS.
        rad_eval_augment: evaluate RAD runs on augmented observations (the paper's code does).
        hyperparams: keyword overrides for the SB3 algorithm; ``learning_rate`` and ``ent_coef``
            may be schedules (:mod:`crop_marl.rl.schedules`).
        threads: torch threads (1 is fastest for these small networks).
        vec: vector-env backend, ``"supersuit"`` (the reference stack) or ``"native"`` (same
            results, faster); see :func:`crop_marl.rl.vec.make_vec_env`.
        fast_torch: the same algorithm, faster (PPO; bench keys ``train.native_fast_torch.*``
            against ``train.native.*``): torch's fused Adam kernel and no argument checks in
            ``torch.distributions``; see :func:`use_fused_adam` and :func:`distribution_checks`.
    """

    env: str = "HoleyGrid"
    observation: Any = "full"
    algo: str = "ppo"
    seed: int = 0
    steps: int = 1_000_000
    stop: float | None = None
    n_envs: int = 4
    n_agents: int | None = None
    random_start: bool = False
    max_steps: int | None = None
    step_limit: str = "truncate"
    eval_envs: list[Any] | None = None
    eval_every: int = 8192
    eval_episodes: int | None = None
    eval_deterministic: bool | None = None
    eval_timing: str = "after_update"
    rad_eval_augment: bool = True
    hyperparams: dict[str, Any] = field(default_factory=dict)
    threads: int = 1
    vec: str = "supersuit"
    fast_torch: bool = True

    def validate(self) -> None:
        """Raises ValueError naming the first bad field."""
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        for name in ("steps", "n_envs", "eval_every", "threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.fast_torch, bool):
            raise ValueError(f"fast_torch must be true or false, got {self.fast_torch!r}")
        if self.vec not in BACKENDS:
            raise ValueError(f"vec must be one of {BACKENDS}, got {self.vec!r}")
        if self.step_limit not in STEP_LIMITS:
            raise ValueError(f"step_limit must be one of {STEP_LIMITS}, got {self.step_limit!r}")
        if self.eval_timing not in EVAL_TIMINGS:
            raise ValueError(f"eval_timing must be one of {EVAL_TIMINGS}, got {self.eval_timing!r}")
        if not isinstance(self.hyperparams, dict):
            raise ValueError(f"hyperparams must be a mapping, got {self.hyperparams!r}")
        accepted = _algo_parameters(self.algo)
        unknown = sorted(set(self.hyperparams) - accepted)
        if unknown:
            raise ValueError(
                f"hyperparams {unknown} are not {self.algo.upper()} arguments; "
                f"known: {', '.join(sorted(accepted))}"
            )
        for name, value in self.hyperparams.items():
            if schedules.is_schedule(value):
                schedules.parse_schedule(name, value)
        if self.eval_episodes is not None and self.eval_episodes < 1:
            raise ValueError(f"eval_episodes must be >= 1, got {self.eval_episodes!r}")
        make_observation(self.observation)
        get_spec(self.env)
        for target in self.targets():
            get_spec(target.env)

    def targets(self) -> list[EvalTarget]:
        names = get_spec(self.env).evaluate_on if self.eval_envs is None else self.eval_envs
        return [EvalTarget.parse(t) for t in names]

    @property
    def method(self) -> str:
        """Short method label for run names and plots: e.g. ``radius-ppo``."""
        obs = make_observation(self.observation)
        return f"{_obs_label(obs)}-{self.algo}"

    @property
    def run_name(self) -> str:
        """``env__method__seed`` (cleanrl's convention)."""
        return f"{Path(self.env).stem}__{self.method}__s{self.seed}"

    def env_options(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "observation": self.observation,
            "n_agents": self.n_agents,
            "max_steps": self.max_steps,
            "random_start": self.random_start,
            "step_limit": self.step_limit,
        }

    def eval_observation(self) -> Any:
        """The observation for evaluation envs: the training one, RAD optionally un-augmented."""
        obs = make_observation(self.observation)
        if self.rad_eval_augment:
            return obs
        return _without_augmentation(obs)

    def target_options(self, target: EvalTarget) -> dict[str, Any]:
        options = {**self.env_options(), "env": target.env, "observation": self.eval_observation()}
        options["max_steps"] = None  # each env's own limit
        if target.n_agents is not None:
            options["n_agents"] = target.n_agents
        elif target.env != self.env:
            options["n_agents"] = None
        if target.random_start is not None:
            options["random_start"] = target.random_start
        return options

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RunConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown run config keys {sorted(unknown)}; known: {sorted(known)}")
        return cls(**data)


def _algo_parameters(algo: str) -> set[str]:
    """The keyword arguments an SB3 algorithm takes, less those a run sets itself."""
    return set(inspect.signature(ALGORITHMS[algo].__init__).parameters) - {
        "self",
        "policy",
        "env",
        "seed",
        "device",
        "verbose",
        "_init_setup_model",
    }


def use_fused_adam(policy: Any) -> bool:
    """Rebuild ``policy.optimizer`` with torch's fused kernel if it is a fresh Adam; say if it did.

    Fused Adam is the same update as torch's default per-tensor loop, done in one kernel; with the
    tiny networks here that loop's per-tensor dispatch is a large share of a PPO update. The new
    optimizer takes every setting of the old one (SB3's eps = 1e-5 included), so it must be called
    before the first step. A2C's RMSprop has no fused kernel (its ``foreach`` variant measured no
    faster), so A2C keeps its optimizer.
    """
    optimizer = policy.optimizer
    if type(optimizer) is not torch.optim.Adam or optimizer.defaults.get("fused"):
        return False
    if optimizer.state or optimizer.defaults.get("differentiable"):
        return False
    settings = {k: v for k, v in optimizer.defaults.items() if k != "foreach"}
    policy.optimizer = torch.optim.Adam(policy.parameters(), **{**settings, "fused": True})
    return True


@contextlib.contextmanager
def distribution_checks(enabled: bool) -> Iterator[None]:
    """Turn ``torch.distributions`` argument checks on or off for the block, then restore them.

    The checks validate every action distribution's logits on each forward pass, a share of PPO's
    time that the bench shows (``train.native_fast_torch.*`` against ``train.native.*``). Without
    them a diverging run still fails loudly: sampling from NaN logits raises
    in ``torch.multinomial`` during the next rollout (tested).
    """
    previous = Distribution._validate_args
    Distribution.set_default_validate_args(enabled)
    try:
        yield
    finally:
        Distribution.set_default_validate_args(previous)


@contextlib.contextmanager
def fast_torch_learning(model: Any, enabled: bool) -> Iterator[None]:
    """What ``RunConfig.fast_torch`` does around ``model.learn()``: fused Adam (call this before
    the first update) and no distribution checks when ``enabled``; SB3's defaults otherwise."""
    if enabled:
        use_fused_adam(model.policy)
    with distribution_checks(not enabled):
        yield


def _obs_label(obs: ObservationType) -> str:
    if isinstance(obs, Composed):
        return "+".join(_obs_label(p) for p in obs.parts)
    return obs.name


def _without_augmentation(obs: ObservationType) -> ObservationType:
    if isinstance(obs, Rad):
        return Rad(obs.crop, obs.cutout, augment=False)
    if isinstance(obs, Composed):
        return Composed(tuple(_without_augmentation(p) for p in obs.parts))
    return obs


def versions() -> dict[str, str]:
    pkgs = [
        "crop-marl",
        "numpy",
        "torch",
        "stable-baselines3",
        "supersuit",
        "pettingzoo",
        "gymnasium",
    ]
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in pkgs:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, so no reader sees half of it."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def is_finished(run_dir: str | Path) -> bool:
    return (Path(run_dir) / "done").is_file()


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


class ProtocolEval(BaseCallback):
    """Evaluates at the start, every ``eval_every`` steps and at the end; writes metrics.csv.

    Stops training once the Validation Return reaches ``stop`` (when set).
    """

    def __init__(
        self,
        config: RunConfig,
        run_dir: Path,
        model_space: Any,
        verbose: int = 0,
        targets: list[ResolvedTarget] | None = None,
    ):
        """``targets``: the training env's, then the evaluating envs' (resolved here if None)."""
        super().__init__(verbose)
        self.config, self.run_dir = config, run_dir
        self.seed = EVAL_SEED * (config.seed + 1)
        if targets is None:
            targets = resolve_targets(config)
        self.targets: list[ResolvedTarget] = targets[:1]
        self.skipped: dict[str, str] = {}
        for target in targets[1:]:
            reason = target.unfit(model_space)
            if reason:
                self.skipped[target.label] = reason
            else:
                self.targets.append(target)
        self.next_eval = 0
        self._fresh = self._stop = False
        self.rows: list[dict[str, float]] = []
        self.eval_seconds = 0.0
        self.start_time = time.perf_counter()
        self.stopped_early = False
        self._csv: Any = None

    def evaluate_all(self) -> dict[str, float]:
        t0 = time.perf_counter()
        policy = sb3_policy(self.model)
        row: dict[str, float] = {"steps": float(self.num_timesteps)}
        for target in self.targets:
            result: EvalResult = run_episodes(
                policy, target.options, target.episodes, target.deterministic, self.seed
            )
            for key, value in result.summary().items():
                row[f"{target.label}/{key}"] = value
        took = time.perf_counter() - t0
        self.eval_seconds += took
        row["wall_time"] = time.perf_counter() - self.start_time
        row["eval_seconds"] = took
        self._write(row)
        for key, value in row.items():
            if "/" in key:
                self.logger.record(f"eval/{key}", value)
        self.logger.dump(self.num_timesteps)
        self.rows.append(row)
        return row

    def _write(self, row: dict[str, float]) -> None:
        if self._csv is None:
            self._file = (self.run_dir / "metrics.csv").open("w", newline="", encoding="utf-8")
            self._csv = csv.DictWriter(self._file, fieldnames=list(row))
            self._csv.writeheader()
        self._csv.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        self._file.flush()

    # after_update: SB3 calls on_rollout_start after each update, so evaluating there scores the
    # model that exists at that step count. before_update (the paper's code): _on_step sees the
    # step count reach the next evaluation while the rollout's update is still to come, so it
    # scores the same model one rollout later, and a False from it skips that update.
    def _on_training_start(self) -> None:
        self.start_time = time.perf_counter()
        self.evaluate_all()
        self._fresh = True
        self._stop = False
        self.next_eval = self.config.eval_every
        self._before_update = self.config.eval_timing == "before_update"

    def _due(self) -> bool:
        if self.num_timesteps < self.next_eval:
            return False
        while self.next_eval <= self.num_timesteps:
            self.next_eval += self.config.eval_every
        return True

    def _evaluate_and_check_stop(self) -> None:
        row = self.evaluate_all()
        self._fresh = True
        if self.config.stop is not None and row["validation/return"] >= self.config.stop:
            self.stopped_early = self._stop = True

    def _on_rollout_start(self) -> None:
        if not self._before_update and self._due():
            self._evaluate_and_check_stop()

    def _on_step(self) -> bool:
        if self._before_update and self._due():
            self._evaluate_and_check_stop()
        return not self._stop  # False ends learn() before the next update

    def _on_rollout_end(self) -> None:
        self._fresh = False  # an update follows

    def _on_training_end(self) -> None:
        # The end of training: score the final model, unless that row exists. Before-update
        # timing scores the model before the last update at the final step count and, as the
        # paper's code, leaves it at that (the saved model then has that one update more).
        if self._before_update:
            if self.rows[-1]["steps"] < self.num_timesteps:
                self.evaluate_all()
        elif not self._fresh:
            self.evaluate_all()
        if self._csv is not None:
            self._file.close()


def steps_to_threshold(rows: list[dict[str, float]], key: str, threshold: float) -> float | None:
    """First evaluation step at which ``key`` reached ``threshold`` (None if never)."""
    for row in rows:
        if row.get(key, -math.inf) >= threshold:
            return row["steps"]
    return None


def train(
    config: RunConfig, run_dir: str | Path, progress_bar: bool = False, force: bool = False
) -> dict[str, Any]:
    """Train one run into ``run_dir`` and return its summary.

    A finished ``run_dir`` (with ``done``) is left alone and its summary returned, unless
    ``force``; an unfinished one is cleared and run from scratch.

    Raises:
        ValueError: a bad config (naming the field).
    """
    config.validate()
    run_dir = Path(run_dir)
    if is_finished(run_dir) and not force:
        return json.loads((run_dir / "summary.json").read_text())
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True)
    targets = resolve_targets(config)
    obs_type = targets[0].observation
    write_atomic(
        run_dir / "config.json",
        json.dumps(
            {
                "config": config.to_json(),
                "run_name": config.run_name,
                "method": config.method,
                "observation": obs_type.describe(),
                "observation_params": observation_params(obs_type),
                "targets": [t.to_json() for t in targets],
                "versions": versions(),
            },
            indent=2,
            default=str,
        ),
    )
    torch.set_num_threads(config.threads)
    venv = make_vec_env(config.env_options(), config.n_envs, config.seed, backend=config.vec)
    kwargs, per_update = schedules.resolve(config.hyperparams, config.steps)
    model = ALGORITHMS[config.algo](
        "MlpPolicy", venv, seed=config.seed, device="cpu", verbose=0, **kwargs
    )
    model.set_logger(configure(str(run_dir / "tb"), ["tensorboard"]))
    callback = ProtocolEval(config, run_dir, model.observation_space, targets=targets)
    callbacks = [schedules.ScheduleCallback(per_update, config.steps)] if per_update else []
    with fast_torch_learning(model, config.fast_torch):
        t0 = time.perf_counter()
        model.learn(
            total_timesteps=config.steps,
            callback=CallbackList([*callbacks, callback]),
            progress_bar=progress_bar,
        )
        wall = time.perf_counter() - t0
    tmp_model = run_dir / ".model.tmp.zip"
    model.save(tmp_model)
    os.replace(tmp_model, run_dir / "model.zip")
    final = callback.rows[-1]
    threshold = targets[0].threshold
    summary = {
        "run_name": config.run_name,
        "method": config.method,
        "env": config.env,
        "seed": config.seed,
        "steps": int(model.num_timesteps),
        "wall_seconds": wall,
        "eval_seconds": callback.eval_seconds,
        "eval_share": callback.eval_seconds / wall if wall > 0 else 0.0,
        "train_steps_per_second": model.num_timesteps / max(wall - callback.eval_seconds, 1e-9),
        "stopped_early": callback.stopped_early,
        "threshold": threshold,
        "steps_to_threshold": steps_to_threshold(callback.rows, "validation/return", threshold),
        "final": {k: v for k, v in final.items() if "/" in k},
        "skipped_eval_envs": callback.skipped,
    }
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2))
    venv.close()
    write_atomic(run_dir / "done", time.strftime("%Y-%m-%dT%H:%M:%S\n"))
    return summary


def load_run(run_dir: str | Path) -> tuple[RunConfig, Any]:
    """The config and final model of a finished run.

    Raises:
        FileNotFoundError: not a finished run directory.
    """
    run_dir = Path(run_dir)
    if not is_finished(run_dir):
        raise FileNotFoundError(f"{run_dir} is not a finished run (no 'done' marker)")
    data = json.loads((run_dir / "config.json").read_text())
    config = RunConfig.from_json(data["config"])
    model = ALGORITHMS[config.algo].load(run_dir / "model.zip", device="cpu")
    return config, model


def evaluate_run(
    run_dir: str | Path,
    target: str | EvalTarget,
    episodes: int | None = None,
    deterministic: bool | None = None,
    seed: int = 0,
) -> EvalResult:
    """Evaluate a finished run's final policy on any env.

    Raises:
        ValueError: the env's observation space does not match the policy's (e.g. Full
            Observation on another grid size), said in so many words.
    """
    config, model = load_run(run_dir)
    resolved = resolve_target(config, target)
    reason = resolved.unfit(model.observation_space)
    if reason:
        raise ValueError(
            f"cannot evaluate {Path(run_dir).name} on {resolved.label}: {reason} "
            f"(the run observes {config.method}; only size-independent observations transfer "
            "across grid sizes)"
        )
    protocol = resolved.protocol  # the env's own, not the run's overrides
    return run_episodes(
        sb3_policy(model),
        resolved.options,
        episodes or protocol.episodes,
        protocol.deterministic if deterministic is None else deterministic,
        seed,
    )
