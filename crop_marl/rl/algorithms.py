"""The SB3 algorithms a run trains (PPO, A2C): their hyperparameters checked against SB3's own
signatures, the rollout buffer sized against this machine's memory, a model built from a config
without an env, and fast_torch's optimizer and distribution settings.

Below :mod:`crop_marl.rl.config` (which validates a config with these) and above nothing of the run:
a config arrives as an argument.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import os
import types
import typing
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from torch.distributions import Distribution

from ..gridworld.parallel_env import GridParallelEnv
from . import schedules
from .checks import is_int
from .choices import ALGOS

if TYPE_CHECKING:
    from .config import RunConfig

ALGORITHMS: dict[str, type[OnPolicyAlgorithm]] = dict(zip(ALGOS, (PPO, A2C), strict=True))
"""The SB3 class of each ``RunConfig.algo``."""
MEMORY_SHARE = 0.5
"""A run's rollout buffer may take at most this share of the machine's memory."""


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
        return is_int(value)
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
        if key in _COUNTS and is_int(value) and value < 1:
            raise ValueError(f"hyperparams {key!r} must be >= 1, got {value!r}")


def hyperparam_value(config: RunConfig, key: str) -> Any:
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
    n_steps = hyperparam_value(config, "n_steps")
    values = int(np.prod(observation_space.shape))
    need = n_steps * slots * (values + 8) * 4
    normalized = config.algo == "ppo" and hyperparam_value(config, "normalize_advantage")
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


class AgentModels:
    """One SB3 model per agent index: a run trained with ``shared_parameters = false``
    (:meth:`crop_marl.rl.rundir.RunDir.load_model` gives one). ``models[j]`` acts for agent j;
    each is an ordinary SB3 model (``models[0]`` is model.zip's). Where one model is expected
    (:func:`crop_marl.rl.evaluate.sb3_policy`, spaces), this stands for all of them.

    Args:
        models: the agents' models, in agent order, all on one observation and action space.
    """

    def __init__(self, models: list[Any]):
        if not models:
            raise ValueError("AgentModels needs at least one model")
        self.models = list(models)

    @property
    def n_agents(self) -> int:
        return len(self.models)

    @property
    def observation_space(self) -> Any:
        return self.models[0].observation_space

    @property
    def action_space(self) -> Any:
        return self.models[0].action_space

    @property
    def num_timesteps(self) -> int:
        return int(self.models[0].num_timesteps)

    def __repr__(self) -> str:
        return f"AgentModels({self.n_agents} x {type(self.models[0]).__name__})"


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
