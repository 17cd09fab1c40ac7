"""One training run with the paper's protocol: config → vector env → PPO/A2C → run directory.

The run directory's files and every read and write of them are :mod:`crop_marl.rl.rundir`'s
(config.json, metrics.csv, tb/, model.zip, summary.json, and ``done`` written last). A config is
checked whole before anything is written (:meth:`RunConfig.validate`): field types and bounds,
hyperparameter types against the algorithm's signature and a trial construction of the model,
every evaluating env built, and the rollout buffer's size against this machine's memory.

Evaluation (:class:`ProtocolEval`) runs at the start, every ``eval_every`` steps and at the end,
without training: the Validation Return on the training env and the Evaluation Return on each of
its evaluating envs, with each env's protocol (holey grids: one greedy episode; mazes: the mean of
100 sampled ones) unless the config overrides it.
"""

from __future__ import annotations

import contextlib
import csv
import inspect
import math
import os
import platform
import time
import types
import typing
from collections.abc import Callable, Iterator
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
from ..env.parallel_env import GridParallelEnv
from ..env.registry import Protocol, get_spec
from . import schedules
from .choices import ALGOS, EVAL_TIMINGS, TRAINERS
from .evaluate import EvalResult, Recorder, run_episodes, sb3_policy
from .rundir import RunBusy, RunDir, check_name, finite, named_errors
from .rundir import is_finished as is_finished  # re-exported: the run-dir API lives in rundir
from .rundir import write_atomic as write_atomic
from .vec import BACKENDS, make_vec_env

ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = dict(zip(ALGOS, (PPO, A2C), strict=True))
"""The SB3 class of each ``RunConfig.algo``."""
EVAL_SEED = 1_000_003
"""Evaluation episodes of a run with seed s reset with seeds EVAL_SEED·(s+1) + e."""
MAX_SEED = 2**32 - 1
"""numpy's global seeding (which SB3 does) takes seeds below 2**32."""
MAX_N_ENVS = 1024
"""Env copies a run may step (the paper: 4); each is stepped in turn by one process."""
MAX_THREADS = 1024
MAX_EVAL_EPISODES = 100_000
"""Episodes per evaluation (the protocols use 1 and 100)."""
MEMORY_SHARE = 0.5
"""A run's rollout buffer may take at most this share of the machine's memory."""


@dataclass
class EvalTarget:
    """An env a run is evaluated on: a registered name or layout path, optionally altered."""

    env: str
    n_agents: int | None = None
    random_start: bool | None = None

    @property
    def label(self) -> str:
        """The metrics prefix: the env's name (a layout file's stem) and its options."""
        label = _env_label(self.env)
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


def _env_label(env: str) -> str:
    """A registered name as is; a layout file path by its stem (a label holds no '/')."""
    return Path(env).stem if ("/" in env or "\\" in env or Path(env).suffix) else env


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
            ``torch.distributions``; see :func:`fast_torch_kwargs` and :func:`distribution_checks`.
        trainer: ``"sb3"`` (SB3's ``learn()``, the reference) or ``"batched"`` (the same PPO/A2C
            for many runs in one process, :mod:`crop_marl.rl.batched`; it always steps the native
            vec env and ignores ``vec``).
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
    trainer: str = "sb3"

    def check_fields(self) -> None:
        """The checks that need no env: each field's type and bounds, the hyperparameters'
        names and types (against the algorithm's signature), the observation spec.

        Raises:
            ValueError: naming the first bad field, its value and what is allowed.
        """
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        if not _is_int(self.seed) or not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        bounds = {"n_envs": MAX_N_ENVS, "threads": MAX_THREADS}
        for name in ("steps", "n_envs", "eval_every", "threads"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            if value > bounds.get(name, value):
                raise ValueError(f"{name} must be at most {bounds[name]}, got {value!r}")
        if self.stop is not None and not finite(self.stop):
            raise ValueError(
                f"stop must be a finite number (the Validation Return to stop at) or None, "
                f"got {self.stop!r}"
            )
        for name in ("n_agents", "max_steps"):
            value = getattr(self, name)
            if value is not None and (not _is_int(value) or value < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {value!r}")
        if self.eval_episodes is not None and (
            not _is_int(self.eval_episodes) or not 1 <= self.eval_episodes <= MAX_EVAL_EPISODES
        ):
            raise ValueError(
                f"eval_episodes must be >= 1 (an integer, at most {MAX_EVAL_EPISODES:,}) or None, "
                f"got {self.eval_episodes!r}"
            )
        for name in ("random_start", "rad_eval_augment", "fast_torch"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.eval_deterministic is not None and not isinstance(self.eval_deterministic, bool):
            raise ValueError(
                f"eval_deterministic must be true, false or None, got {self.eval_deterministic!r}"
            )
        if self.vec not in BACKENDS:
            raise ValueError(f"vec must be one of {BACKENDS}, got {self.vec!r}")
        if self.step_limit not in STEP_LIMITS:
            raise ValueError(f"step_limit must be one of {STEP_LIMITS}, got {self.step_limit!r}")
        if self.eval_timing not in EVAL_TIMINGS:
            raise ValueError(f"eval_timing must be one of {EVAL_TIMINGS}, got {self.eval_timing!r}")
        if self.trainer not in TRAINERS:
            raise ValueError(f"trainer must be one of {TRAINERS}, got {self.trainer!r}")
        if self.eval_envs is not None and not isinstance(self.eval_envs, list):
            raise ValueError(f"eval_envs must be a list of envs or None, got {self.eval_envs!r}")
        check_hyperparams(self.algo, self.hyperparams)
        make_observation(self.observation)
        if self.trainer == "batched":
            from .batched import unsupported

            reason = unsupported(self)
            if reason:
                raise ValueError(f"trainer 'batched' cannot train this run: {reason}")

    def validate(self) -> None:
        """Everything a run needs, checked before anything is written or trained.

        :meth:`check_fields`, then: the training env and every evaluating env are built (layout
        files read, agent counts fitted), run name and eval labels checked as names, the rollout
        buffer sized against this machine's memory, and the model constructed once with the
        hyperparameters (what SB3 rejects only when it builds the networks).

        Raises:
            ValueError: naming the first bad field, its value and what is allowed.
        """
        self.check_fields()
        env = GridParallelEnv(**self.env_options())
        check_name(self.run_name, f"run name (from env {self.env!r})")
        labels = {"validation": "the training env"}
        for target in self.targets():
            label = target.label
            check_name(label, f"eval env {target.env!r} gives the label")
            if label in labels:
                raise ValueError(
                    f"eval env {target.env!r} has the label {label!r}, as {labels[label]} has; "
                    "each evaluating env needs a label of its own"
                )
            labels[label] = f"eval env {target.env!r}"
            try:
                GridParallelEnv(**self.target_options(target))
            except ValueError as err:
                raise ValueError(f"eval env {target.env!r}: {err}") from None
        space = env.core.observation_space
        check_memory(self, space, self.n_envs * env.core.n_agents)
        build_model(self, space, env.action_space(env.possible_agents[0]))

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


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def algo_class(algo: str) -> type[OnPolicyAlgorithm]:
    """The SB3 class of ``"ppo"`` or ``"a2c"`` (:data:`ALGORITHMS`)."""
    return ALGORITHMS[algo]


_SET_BY_THE_RUN = frozenset(
    {"self", "policy", "env", "seed", "device", "verbose", "_init_setup_model"}
)
_COUNTS = frozenset({"n_steps", "batch_size", "n_epochs", "stats_window_size"})
"""Integer hyperparameters that must be >= 1 (n_steps = 0 makes learn() loop forever)."""


def _algo_parameters(algo: str) -> dict[str, inspect.Parameter]:
    """The keyword arguments an SB3 algorithm takes, less those a run sets itself."""
    parameters = inspect.signature(algo_class(algo).__init__).parameters
    return {k: p for k, p in parameters.items() if k not in _SET_BY_THE_RUN}


def _accepts(annotation: Any, value: Any) -> bool | None:
    """Whether a JSON/TOML ``value`` fits a signature annotation; None when it cannot tell.

    A config value is JSON, so it is never a callable (schedules) or a class.
    """
    if annotation is inspect.Parameter.empty or isinstance(annotation, (str, typing.ForwardRef)):
        return None
    if annotation is None or annotation is type(None):
        return value is None
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        answers = [_accepts(a, value) for a in typing.get_args(annotation)]
        if any(a is True for a in answers):
            return True
        return False if all(a is False for a in answers) else None
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return _is_int(value)
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    if annotation is dict or origin is dict:
        return isinstance(value, dict)
    if annotation is list or origin is list:
        return isinstance(value, list)
    if origin is Callable or origin is type or annotation is type:
        return False
    return None


def _describe(annotation: Any) -> str:
    """What a config may give for an annotation, in words."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        parts = [_describe(a) for a in typing.get_args(annotation)]
        return " or ".join(p for p in dict.fromkeys(parts) if p)
    names = {bool: "true/false", int: "an integer", float: "a number", str: "a string"}
    if annotation in names:
        return names[annotation]
    if annotation is None or annotation is type(None):
        return "null"
    if annotation is dict or origin is dict:
        return "a table"
    if annotation is list or origin is list:
        return "a list"
    return ""


def check_hyperparams(algo: str, hyperparams: Any) -> None:
    """Names and types of SB3 keyword overrides, against the algorithm's signature.

    Integers that count (``n_steps``, ``batch_size``, ``n_epochs``) must be >= 1, numbers must be
    finite. What the signature cannot say (e.g. a ``policy_kwargs`` table's contents) is left to
    the trial construction in :meth:`RunConfig.validate`.

    Raises:
        ValueError: naming the hyperparameter, its value and what the algorithm takes.
    """
    if not isinstance(hyperparams, dict):
        raise ValueError(f"hyperparams must be a mapping, got {hyperparams!r}")
    parameters = _algo_parameters(algo)
    unknown = sorted(set(hyperparams) - set(parameters))
    if unknown:
        raise ValueError(
            f"hyperparams {unknown} are not {algo.upper()} arguments; "
            f"known: {', '.join(sorted(parameters))}"
        )
    for key, value in hyperparams.items():
        if schedules.is_schedule(value):  # a table that changes the value during the run
            schedules.parse_schedule(key, value)
            continue
        annotation = parameters[key].annotation
        if _accepts(annotation, value) is False:
            raise ValueError(
                f"hyperparams {key!r} must be {_describe(annotation) or 'another type'} "
                f"({algo.upper()}'s signature), got {value!r}"
            )
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"hyperparams {key!r} must be a finite number, got {value!r}")
        if key in _COUNTS and _is_int(value) and value < 1:
            raise ValueError(f"hyperparams {key!r} must be >= 1, got {value!r}")


def _hyperparam(config: RunConfig, key: str) -> Any:
    """The value of ``key`` a run's model gets: the override, else the algorithm's default."""
    if key in config.hyperparams:
        return config.hyperparams[key]
    return _algo_parameters(config.algo)[key].default


def physical_memory() -> int | None:
    """This machine's memory in bytes (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(config: RunConfig, observation_space: Any, slots: int) -> None:
    """Refuse a run whose rollout buffer would not fit: SB3 allocates it up front as float32,
    ``n_steps × slots × (observation values + ~8 per-step scalars)``.

    Args:
        slots: env copies × agents (the policy's batch per step).

    Raises:
        ValueError: the buffer would take more than :data:`MEMORY_SHARE` of the machine's memory.
    """
    n_steps = _hyperparam(config, "n_steps")
    values = int(np.prod(observation_space.shape))
    need = n_steps * slots * (values + 8) * 4
    normalized = config.algo == "ppo" and _hyperparam(config, "normalize_advantage")
    if normalized and n_steps * slots < 2:  # SB3 asserts this when it builds PPO on the env
        raise ValueError(
            f"n_steps x env slots must be > 1 for PPO's advantage normalisation, got "
            f"{n_steps} x {slots}"
        )
    memory = physical_memory()
    if memory is not None and need > MEMORY_SHARE * memory:
        raise ValueError(
            f"the rollout buffer would take {need / 2**30:.1f} GiB (n_steps {n_steps:,} x "
            f"{slots:,} env slots x {values:,} observation values x 4 bytes), more than "
            f"{MEMORY_SHARE:.0%} of this machine's {memory / 2**30:.1f} GiB; use fewer env "
            "copies, a smaller n_steps or a smaller observation"
        )


def build_model(config: RunConfig, observation_space: Any = None, action_space: Any = None) -> Any:
    """The run's SB3 algorithm as train() configures it, without an env, its weights not
    initialised.

    The spaces default to those of the run's training env. Used to check hyperparameters (SB3
    rejects some only when it builds the networks) and to rebuild a saved policy
    (:meth:`crop_marl.rl.rundir.RunDir.load_model`). Its rollout buffer is for one env slot.

    Raises:
        ValueError: the algorithm rejects the hyperparameters (its message quoted).
    """
    if observation_space is None or action_space is None:
        env = GridParallelEnv(**config.env_options())
        observation_space = env.core.observation_space
        action_space = env.action_space(env.possible_agents[0])
        check_memory(config, observation_space, 1)
    hyper, _ = schedules.resolve(config.hyperparams, config.steps)
    hyper = fast_torch_kwargs(config.algo, config.fast_torch, hyper)  # the optimizer train() builds
    # the weights are checked or overwritten, never used: skip the orthogonal initialisation
    # (QR decompositions, ~90% of the construction's time)
    kwargs = hyper.get("policy_kwargs")
    if kwargs is None or (isinstance(kwargs, dict) and "ortho_init" not in kwargs):
        hyper["policy_kwargs"] = {**(kwargs or {}), "ortho_init": False}
    try:
        # what SB3's own load() does: construct without an env, set the spaces, then set up
        model = algo_class(config.algo)(
            "MlpPolicy", None, device="cpu", _init_setup_model=False, **hyper
        )
        model.observation_space = observation_space
        model.action_space = action_space
        model.n_envs = 1
        model._setup_model()
    except (AssertionError, TypeError, ValueError, KeyError, RuntimeError) as err:
        # SB3 checks some arguments with assert; torch rejects bad layer sizes with TypeError
        text = str(err).strip().splitlines()
        raise ValueError(
            f"hyperparams {config.hyperparams!r} are rejected by {config.algo.upper()}: "
            f"{type(err).__name__}: {text[0] if text else ''}"
        ) from None
    return model


FUSED_ADAM = {"eps": 1e-5, "fused": True}
"""PPO's optimizer settings under fast_torch: SB3's own Adam eps (it sets 1e-5 only when given no
optimizer_kwargs at all, so it must be spelled here) and torch's fused kernel."""


def fast_torch_kwargs(algo: str, enabled: bool, kwargs: dict[str, Any]) -> dict[str, Any]:
    """The SB3 keyword arguments ``kwargs`` with fast_torch's optimizer, built by SB3 itself.

    Fused Adam is the same update as torch's default per-tensor loop, done in one kernel; with
    the tiny networks here that loop's per-tensor dispatch is a large share of a PPO update. It
    goes in as ``policy_kwargs=dict(optimizer_kwargs=FUSED_ADAM)``, so the policy is built with it
    (tests/test_train.py checks the parameters after training against torch's default Adam and
    against rebuilding the optimizer after construction). A2C's RMSprop has no fused kernel (its
    ``foreach`` variant measured no faster), and a run that sets its own optimizer keeps it.
    """
    policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
    own = "optimizer_class" in policy_kwargs or "optimizer_kwargs" in policy_kwargs
    if not enabled or algo != "ppo" or own:
        return kwargs
    return {**kwargs, "policy_kwargs": {**policy_kwargs, "optimizer_kwargs": dict(FUSED_ADAM)}}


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
    """What ``RunConfig.fast_torch`` does around ``model.learn()``: no distribution checks when
    ``enabled`` (the model itself is built with :func:`fast_torch_kwargs`)."""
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


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; elsewhere ``platform.processor()``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def versions() -> dict[str, str]:
    """What a run was made with: Python, the platform, the CPU and the packages that decide its
    numbers. Float rounding differs between CPUs, so the same seed can end elsewhere on another
    machine; the report prints these beside the runs."""
    pkgs = [
        "crop-marl",
        "numpy",
        "torch",
        "stable-baselines3",
        "supersuit",
        "pettingzoo",
        "gymnasium",
    ]
    out = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
    }
    for pkg in pkgs:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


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
        run_dir: RunDir | str | Path,
        model_space: Any,
        verbose: int = 0,
        targets: list[ResolvedTarget] | None = None,
    ):
        """``targets``: the training env's, then the evaluating envs' (resolved here if None)."""
        super().__init__(verbose)
        self.config = config
        self.run_dir = run_dir if isinstance(run_dir, RunDir) else RunDir(run_dir)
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
        path = self.run_dir.metrics_file
        with named_errors(path):  # a full disk on a write names no file by itself
            if self._csv is None:
                self._file = path.open("w", newline="", encoding="utf-8")
                self._csv = csv.DictWriter(self._file, fieldnames=list(row))
                self._csv.writeheader()
            self._csv.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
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
        self.close()

    def close(self) -> None:
        """Close metrics.csv (also when training failed)."""
        if self._csv is not None:
            with named_errors(self.run_dir.metrics_file):
                self._file.close()
            self._csv = None


def steps_to_threshold(rows: list[dict[str, float]], key: str, threshold: float) -> float | None:
    """First evaluation step at which ``key`` reached ``threshold`` (None if never)."""
    for row in rows:
        if row.get(key, -math.inf) >= threshold:
            return row["steps"]
    return None


def train(
    config: RunConfig,
    run_dir: str | Path,
    progress_bar: bool = False,
    force: bool = False,
    lock: bool = True,
) -> dict[str, Any]:
    """Train one run into ``run_dir`` and return its summary.

    A finished ``run_dir`` (with ``done``) is left alone and its summary returned, unless
    ``force``; an unfinished one is cleared of its run files and run from scratch. A folder that
    holds anything else is never touched (:meth:`crop_marl.rl.rundir.RunDir.prepare`).

    Args:
        lock: hold the run's lock (``.<name>.lock`` beside it, as sweeps do) while training;
            False when the caller holds it (a sweep worker, which keeps it to write error.txt).

    Raises:
        ValueError: a bad config (naming the field); a folder with files the run did not write.
        RunBusy: another process holds the run's lock.
        OSError: a filesystem fault (its path named).
    """
    config.validate()
    if config.trainer == "batched":
        from .batched import train_batch

        return train_batch([config], [run_dir], force=force, lock=lock)[0]
    run = RunDir(run_dir)
    if run.is_finished() and not force:
        return run.read_summary()
    held = run.lock() if lock else None
    if held is not None and not held.acquire():
        raise RunBusy(
            f"{run.path} is being written by another process (it holds {run.lock_file}); wait "
            "for it to end or choose another --out"
        )
    try:
        if run.is_finished() and not force:  # finished while we waited for the lock
            return run.read_summary()
        return _train_into(config, run, progress_bar)
    finally:
        if held is not None:
            held.release()


def _train_into(config: RunConfig, run: RunDir, progress_bar: bool) -> dict[str, Any]:
    run.prepare()
    targets = resolve_targets(config)
    write_run_config(run, config, targets)
    torch.set_num_threads(config.threads)
    venv = make_vec_env(config.env_options(), config.n_envs, config.seed, backend=config.vec)
    kwargs, per_update = schedules.resolve(config.hyperparams, config.steps)
    kwargs = fast_torch_kwargs(config.algo, config.fast_torch, kwargs)
    model = ALGORITHMS[config.algo](
        "MlpPolicy", venv, seed=config.seed, device="cpu", verbose=0, **kwargs
    )
    model.set_logger(configure(str(run.tb_dir), ["tensorboard"]))
    callback = ProtocolEval(config, run, model.observation_space, targets=targets)
    callbacks = [schedules.ScheduleCallback(per_update, config.steps)] if per_update else []
    try:
        with fast_torch_learning(model, config.fast_torch):
            t0 = time.perf_counter()
            model.learn(
                total_timesteps=config.steps,
                callback=CallbackList([*callbacks, callback]),
                progress_bar=progress_bar,
            )
            wall = time.perf_counter() - t0
    finally:
        callback.close()
        model.logger.close()  # the TensorBoard writer: its events are on disk before done
    summary = save_run(run, config, model, callback, targets, wall)
    venv.close()
    run.mark_done()
    return summary


def write_run_config(
    run: RunDir,
    config: RunConfig,
    targets: list[ResolvedTarget],
    trainer: dict[str, Any] | None = None,
) -> None:
    """The run's config.json (``trainer``: what the batched trainer records of its batch)."""
    obs_type = targets[0].observation
    data = {
        "config": config.to_json(),
        "run_name": config.run_name,
        "method": config.method,
        "observation": obs_type.describe(),
        "observation_params": observation_params(obs_type),
        "targets": [t.to_json() for t in targets],
        "versions": versions(),
    }
    if trainer is not None:
        data["trainer"] = trainer
    run.write_json(run.CONFIG, data)


def save_run(
    run: RunDir,
    config: RunConfig,
    model: Any,
    callback: ProtocolEval,
    targets: list[ResolvedTarget],
    wall: float,
) -> dict[str, Any]:
    """Save a trained run's model.zip and summary.json and return the summary (the caller then
    closes its env and marks it done)."""
    tmp_model = run.temp_model_file
    try:
        with named_errors(tmp_model):
            model.save(tmp_model)
        with named_errors(run.model_file):
            os.replace(tmp_model, run.model_file)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_model.unlink()
        raise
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
    run.write_json(run.SUMMARY, summary)
    return summary


def load_run(run_dir: str | Path, trust_pickle: bool = False) -> tuple[RunConfig, Any]:
    """The config and final model of a finished run, loaded without unpickling
    (:meth:`crop_marl.rl.rundir.RunDir.load_model`; ``trust_pickle`` uses SB3's loader instead).

    Raises:
        FileNotFoundError: not a finished run directory.
        RunDirError: an unreadable config.json or model.zip, naming the file and the reason.
    """
    return RunDir(run_dir).load_model(trust_pickle=trust_pickle)


def evaluate_run(
    run_dir: str | Path,
    target: str | EvalTarget,
    episodes: int | None = None,
    deterministic: bool | None = None,
    seed: int = 0,
    trust_pickle: bool = False,
    loaded: tuple[RunConfig, Any] | None = None,
    record: Recorder | None = None,
) -> EvalResult:
    """Evaluate a finished run's final policy on any env.

    Args:
        loaded: the run's ``(config, model)`` when already loaded (:func:`load_run`).
        record: sees every episode's world after each reset and step (for a video, see
            :class:`crop_marl.rl.video.EpisodeRecorder`).

    Raises:
        ValueError: the env's observation space does not match the policy's (e.g. Full
            Observation on another grid size), said in so many words; an env that cannot be
            built.
        RunDirError: an unreadable run (see :func:`load_run`).
    """
    config, model = loaded or load_run(run_dir, trust_pickle=trust_pickle)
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
        record=record,
    )
