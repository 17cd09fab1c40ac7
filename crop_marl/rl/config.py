"""A run's configuration (:class:`RunConfig`, saved as config.json) and its validation. A config
is checked whole before anything is written (:meth:`RunConfig.validate`): field types and bounds,
hyperparameter types against the algorithm's signature and a trial construction of the model,
every evaluating env built, and the rollout buffer's size against this machine's memory.

Both trainers (:mod:`crop_marl.rl.sb3_trainer`, :mod:`crop_marl.rl.batched`) sit above this
module; :mod:`crop_marl.rl.train` dispatches between them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ..gridworld.augment import Rad
from ..gridworld.engine import STEP_LIMITS
from ..gridworld.observation_type import ObservationType
from ..gridworld.observations import Composed, make_observation
from ..gridworld.parallel_env import GridParallelEnv
from ..gridworld.registry import get_spec, names
from .algorithms import build_model, check_hyperparams, check_memory, hyperparam_value
from .batched_options import unsupported
from .checks import check_name, finite, is_int
from .choices import (
    ALGO_ALIASES,
    ALGO_CHOICES,
    ALGOS,
    CRITICS,
    DETERMINISTIC,
    EVAL_TIMINGS,
    TRAINERS,
)
from .choices import VEC_BACKENDS as BACKENDS

EVAL_SEED = 1_000_003
"""Evaluation episodes of a run with seed s reset with seeds EVAL_SEED·(s+1) + e."""
MAX_SEED = 2**32 - 1
"""numpy's global seeding (which SB3 does) takes seeds below 2**32."""
MAX_N_ENVS = 1024
"""Env copies a run may step (the paper: 4); each is stepped in turn by one process."""
MAX_THREADS = 1024
MAX_EVAL_EPISODES = 100_000


@dataclass
class EvalTarget:
    """An env a run is evaluated on: a registered name or layout path, optionally altered."""

    env: str
    n_agents: int | None = None
    random_start: bool | None = None

    def __post_init__(self) -> None:
        self.env = absolute_env(self.env)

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


def absolute_env(env: Any) -> Any:
    """A layout file given by a relative path as its absolute path, so that a run's config.json
    names it from any folder; a registered name (or anything else) as it is."""
    if not isinstance(env, str) or env in names() or Path(env).is_absolute():
        return env
    path = Path(env)
    return str(path.absolute()) if path.is_file() else env


def _env_label(env: str) -> str:
    """A registered name as is; a layout file path by its stem (a label holds no '/')."""
    return Path(env).stem if ("/" in env or "\\" in env or Path(env).suffix) else env


@dataclass
class RunConfig:
    """Everything one run depends on; saved as config.json.

    Attributes:
        env: training env (registered name or layout file; a relative layout path is made
            absolute, so the run names it from any folder).
        observation: observation spec (name, dict, or list), see :func:`make_observation`.
        algo: "ppo" or "a2c", SB3 defaults unless ``hyperparams`` overrides them; "mappo" is
            the short name of PPO with ``critic = "state"`` (stored as those two).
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
        deterministic: ``"off"`` (the same bits on this machine: seeded, one thread) or
            ``"portable"`` (the same bits on any x86-64 CPU: torch's and MKL's kernels pinned to
            one path, no oneDNN, one thread; :mod:`crop_marl.rl.determinism`).
        critic: what the critic reads (:data:`~crop_marl.rl.choices.CRITICS`):
            ``"observation"`` (the actor's observation, SB3's actor-critic), ``"state"`` (the
            env's ``state()`` and the agent's one-hot index: MAPPO's centralised critic) or
            ``"full"`` (the agent's full observation: an asymmetric actor-critic). Only the
            batched trainer trains the last two; the critic exists only in training.
        shared_parameters: one actor and critic for all agents (True) or one per agent index
            (False, batched trainer only: the agent count is then part of the model, so every
            evaluating env must have the training env's agent count).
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
    deterministic: str = "off"
    critic: str = "observation"
    shared_parameters: bool = True

    def __post_init__(self) -> None:
        alias = ALGO_ALIASES.get(self.algo) if isinstance(self.algo, str) else None
        if alias is not None:
            algo, critic = alias
            if self.critic not in ("observation", critic):
                raise ValueError(
                    f"algo {self.algo!r} is {algo.upper()} with critic {critic!r}, got critic "
                    f"{self.critic!r}; give algo {algo!r} with that critic instead"
                )
            self.algo, self.critic = algo, critic
        self.env = absolute_env(self.env)

    def check_fields(self) -> None:
        """The checks that need no env: each field's type and bounds, the hyperparameters'
        names and types (against the algorithm's signature), the observation spec.

        Raises:
            ValueError: naming the first bad field, its value and what is allowed.
        """
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGO_CHOICES}, got {self.algo!r}")
        if self.critic not in CRITICS:
            raise ValueError(f"critic must be one of {CRITICS}, got {self.critic!r}")
        if not isinstance(self.shared_parameters, bool):
            raise ValueError(
                f"shared_parameters must be true or false, got {self.shared_parameters!r}"
            )
        if self.trainer == "sb3" and (self.critic != "observation" or not self.shared_parameters):
            what = "separate parameters"
            if self.critic != "observation":
                what = f"critic {self.critic!r}"
            raise ValueError(
                f"trainer 'sb3' cannot train {what} (SB3's critic reads the actor's observation "
                "and one network acts for every agent); use trainer 'batched'"
            )
        if not is_int(self.seed) or not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        bounds = {"n_envs": MAX_N_ENVS, "threads": MAX_THREADS}
        for name in ("steps", "n_envs", "eval_every", "threads"):
            value = getattr(self, name)
            if not is_int(value) or value < 1:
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
            if value is not None and (not is_int(value) or value < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {value!r}")
        if self.eval_episodes is not None and (
            not is_int(self.eval_episodes) or not 1 <= self.eval_episodes <= MAX_EVAL_EPISODES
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
        if self.deterministic not in DETERMINISTIC:
            raise ValueError(
                f"deterministic must be one of {DETERMINISTIC}, got {self.deterministic!r}"
            )
        if self.deterministic == "portable" and self.threads != 1:
            raise ValueError(
                f"threads must be 1 with deterministic = 'portable' (a reduction split among "
                f"threads sums in another order), got {self.threads!r}"
            )
        if self.eval_envs is not None and not isinstance(self.eval_envs, list):
            raise ValueError(f"eval_envs must be a list of envs or None, got {self.eval_envs!r}")
        check_hyperparams(self.algo, self.hyperparams)
        make_observation(self.observation)
        if self.trainer == "batched":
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
        if not self.shared_parameters:
            self._check_fixed_agents(env.core.n_agents)
        space = env.core.observation_space
        check_memory(self, space, self.n_envs * env.core.n_agents)
        self.check_budget(env.core.n_agents)
        build_model(self, space, env.action_space(env.possible_agents[0]))

    def _check_fixed_agents(self, n_agents: int) -> None:
        """Separate parameters: every evaluating env has the training env's agent count."""
        for target in self.targets():
            other = GridParallelEnv(**self.target_options(target)).core.n_agents
            if other != n_agents:
                raise ValueError(
                    f"eval env {target.env!r} has {other} agent(s), the training env {n_agents}: "
                    "with shared_parameters false the model has one policy per agent, so every "
                    "evaluating env needs the same agent count"
                )

    def check_budget(self, n_agents: int) -> None:
        """Refuse a budget below one rollout: both trainers collect whole rollouts of
        ``n_steps × n_envs × n_agents`` steps, so a smaller one would silently train a whole
        rollout (``--steps 512 --n-envs 16`` would train 32,768 steps).

        Raises:
            ValueError: naming the budget, the rollout and the fields that make it.
        """
        n_steps = hyperparam_value(self, "n_steps")
        rollout = n_steps * self.n_envs * n_agents
        if self.steps < rollout:
            raise ValueError(
                f"steps={self.steps:,} is less than one rollout of {rollout:,} steps (n_steps "
                f"{n_steps:,} x {self.n_envs:,} env copies x {n_agents} agent"
                f"{'s' * (n_agents != 1)}), which every update collects whole; give steps >= "
                f"{rollout:,}, fewer env copies or a smaller n_steps"
            )

    def targets(self) -> list[EvalTarget]:
        names = get_spec(self.env).evaluate_on if self.eval_envs is None else self.eval_envs
        return [EvalTarget.parse(t) for t in names]

    @property
    def method(self) -> str:
        """Short method label for run names and plots: e.g. ``radius-ppo``, ``radius-mappo``
        (critic "state" with PPO), ``radius-ppo-fullcritic``, ``radius-mappo-sep`` (separate
        parameters)."""
        obs = make_observation(self.observation)
        if self.critic == "state" and self.algo == "ppo":
            algo = "mappo"
        elif self.critic != "observation":
            algo = f"{self.algo}-{self.critic}critic"
        else:
            algo = self.algo
        return f"{_obs_label(obs)}-{algo}" + ("" if self.shared_parameters else "-sep")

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
