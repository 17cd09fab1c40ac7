"""The batched trainer: S runs of one observation size trained in one process, each as SB3 would.

``RunConfig(trainer="batched")`` (or ``trainer = "batched"`` in a spec, ``--trainer batched`` on
the command line) trains with this module instead of SB3's ``learn()``; :func:`train_batch` trains
several such runs together. What the runs share is stepped as one batch:

- **policies**: the S runs' networks are one :class:`~crop_marl.rl.stacked.StackedActorCritic`,
  updated by :func:`~crop_marl.rl.stacked.ppo_update` / :func:`~crop_marl.rl.stacked.a2c_update`
  (SB3's ``PPO.train()`` / ``A2C.train()``, tested against them), so a Python-level step costs
  about the same for 8 runs as for 1;
- **environments**: each run's seeded native vec env
  (:class:`~crop_marl.rl.fastvec.NativeVecEnv` under TeamMonitor, what ``--vec native`` trains on)
  is reset by SB3 and then stepped, with every other run's, as one batch
  (:class:`~crop_marl.rl.multivec.MultiRunVecEnv`: one-agent envs with a deterministic
  observation as numpy arrays over all copies, others run by run), bit for bit what each vec env
  gives; SB3's episode-info buffer and the timeout bootstrap read only the slots that ended;
- **rollout forward passes**: on the CPU one numpy pass and one draw per step for every run and
  slot (:class:`~crop_marl.rl.rollout_policy.RolloutPolicy`, into preallocated buffers; torch's
  arithmetic up to float32 rounding; a critic input of its own included);
  ``BatchTrainer(rollout_forward="torch")``, on CUDA or with ``deterministic = "portable"``: the
  stack's torch pass.
- **evaluations** (with the numpy rollout pass, one network per run): the evaluations the runs'
  callbacks are about to make, played together just before the hook that makes them
  (:mod:`crop_marl.rl.joint_eval`: one actor pass a step for every episode of every run, the
  same outcomes as each evaluation alone up to float32 rounding); the callbacks then take those
  results. Portable runs evaluate alone (``run_episodes``, their bits).

Everything else of a run is SB3's own, on an SB3 model built per run exactly as
:func:`crop_marl.rl.train.train` builds it (same seed, so the same initial parameters): its
``_setup_learn`` (first reset), its logger (TensorBoard), its episode-info buffer and log dumps,
its schedules (learning rate and clip range are read from it before each update), and the same
:class:`~crop_marl.rl.train.ProtocolEval` callback driven through the hooks ``learn()`` calls, in
the same order — so evaluations, early stops, metrics.csv rows and summaries come at the same
steps.
At the end the trained parameters (and optimizer state) go back into that model, which saves the
run's ``model.zip``: ``PPO.load`` / ``A2C.load`` read it like any other.

What differs from SB3, by design: action sampling and minibatch shuffles draw from a per-run
``numpy.random.Generator`` seeded with the run's seed (not torch's and numpy's global
generators), so a run trains the same in a batch of 8 as alone (tested), and its trajectories
are SB3's in distribution, not draw for draw.

Two learning choices go beyond SB3 (``RunConfig.critic`` and ``RunConfig.shared_parameters``;
``critic = "observation"`` with shared parameters is the SB3-equivalent trainer above):

- **the critic's input**: ``"state"`` (MAPPO's centralised critic: the env's ``state()`` and the
  agent's one-hot index) or ``"full"`` (the agent's full observation) gives the stack a value net
  with its own first layer (``StackedActorCritic(critic_dim=C)``), fed from the native vec env's
  ``critic_obs``; advantages and the clipped objective stay per slot, that is per agent from its
  own rewards and ends. The critic exists only in training: model.zip holds the actor (its value
  net is SB3's initial one, unused), and evaluation uses the actor alone.
- **separate parameters**: the stack holds one network per (run, agent), network ``s·P + j`` for
  agent j of run s; each slot's samples go to its agent's network (:meth:`BatchTrainer._to_nets`),
  which computes GAE and PPO/A2C minibatches from them alone. model.zip is agent 0's model,
  ``model_agent<j>.zip`` agent j's (:func:`~crop_marl.rl.run_record.save_agent_models`);
  :meth:`~crop_marl.rl.rundir.RunDir.load_model` reads them into an
  :class:`~crop_marl.rl.algorithms.AgentModels`, which acts only with that agent count.

Runs train together when :func:`batch_key` agrees (algorithm, observation size, slots per step,
rollout and minibatch sizes, optimizer, threads, critic and its input size, shared parameters
or the agent count); learning rates, clip ranges, loss weights,
γ, λ, budgets and early stops may differ per run. :func:`unsupported` says what it refuses.
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium.spaces import Box, Discrete
from numpy.typing import NDArray
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import FlattenExtractor

from ..gridworld.core import GridCore
from . import determinism, schedules
from .algorithms import (
    ALGORITHMS,
    AgentModels,
    build_model,
    distribution_checks,
    fast_torch_kwargs,
)
from .batched_options import unsupported
from .choices import AUTO_CUDA_RUNS, DEVICES
from .config import RunConfig
from .joint_eval import EvalJob, StackedActors, jobs_fit, play_jobs
from .multivec import MultiRunVecEnv
from .protocol import ProtocolEval
from .rollout_policy import RolloutPolicy
from .run_record import save_agent_models, save_run, write_run_config
from .rundir import RunBusy, RunDir, RunLock
from .stacked import (
    A2CSettings,
    PPOSettings,
    Rollout,
    StackedActorCritic,
    StackedAdam,
    StackedRMSprop,
    a2c_update,
    flatten_steps,
    gae,
    ppo_update,
)
from .targets import ResolvedTarget, resolve_targets
from .vec import make_vec_env

ROLLOUT_FORWARDS = ("numpy", "torch")
"""How a CPU rollout evaluates the networks: numpy (:mod:`crop_marl.rl.rollout_policy`, faster)
or torch (the update's own arithmetic, bit for bit what the batched trainer did before)."""

LOG_INTERVAL = {"ppo": 1, "a2c": 100}
"""SB3's ``learn()`` defaults (what :func:`crop_marl.rl.train.train` calls it with)."""


def resolved_hyperparams(config: RunConfig) -> dict[str, Any]:
    """SB3's defaults for the algorithm, overridden by ``config.hyperparams``."""
    params = inspect.signature(ALGORITHMS[config.algo].__init__).parameters
    defaults = {k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}
    return {**defaults, **config.hyperparams}


def batch_key(config: RunConfig) -> tuple[Any, ...]:
    """What runs must share to train in one batch: equal keys can, others cannot."""
    core = GridCore(**config.env_options())
    hp = resolved_hyperparams(config)
    shared: tuple[Any, ...] = (hp["n_steps"], bool(hp["normalize_advantage"]))
    if config.algo == "ppo":
        shared += (hp["batch_size"], hp["n_epochs"])
    else:
        shared += (bool(hp["use_rms_prop"]), float(hp["rms_prop_eps"]))
    obs_size = int(np.prod(core.observation_space.shape))
    learning = (config.critic, critic_dim(config.critic, core), config.shared_parameters)
    if not config.shared_parameters:
        learning += (core.n_agents,)
    slots = config.n_envs * core.n_agents
    return (config.algo, obs_size, slots, *shared, config.threads, config.deterministic, *learning)


def critic_dim(critic: str, core: GridCore) -> int | None:
    """The size of the critic's own input (:class:`~crop_marl.rl.fastvec.NativeVecEnv`'s
    ``critic_obs``): None when the critic reads the observation."""
    if critic == "state":
        return int(np.prod(core.state_space.shape)) + core.n_agents
    if critic == "full":
        return int(np.prod(core.full_space.shape))
    return None


def resolve_device(device: str, n_runs: int) -> torch.device:
    """``"auto"``: CUDA for ``n_runs >= AUTO_CUDA_RUNS`` when available, else the CPU."""
    if device not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' was asked for, but torch sees no CUDA device here")
    if device == "auto":
        use_cuda = torch.cuda.is_available() and n_runs >= AUTO_CUDA_RUNS
        device = "cuda" if use_cuda else "cpu"
    return torch.device(device)


@dataclass
class BatchRun:
    """One run of a batch: its config, SB3 model, env, callback and generator (``run_dir``
    None: a run that writes nothing, as the bench trains)."""

    config: RunConfig
    run_dir: RunDir | None
    model: Any
    venv: Any
    callback: Any
    evaluator: ProtocolEval | None
    rng: np.random.Generator
    t0: float = 0.0
    iteration: int = 0
    summary: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    targets: list[ResolvedTarget] = field(default_factory=list)
    agents: list[Any] = field(default_factory=list)
    """Separate parameters: agents 1.. 's SB3 models (``model`` is agent 0's)."""

    @property
    def total(self) -> int:
        return int(self.model._total_timesteps)

    @property
    def models(self) -> list[Any]:
        """The SB3 model of each network the run trains: one, or one per agent."""
        return [self.model, *self.agents]


def make_run(
    config: RunConfig, run_dir: RunDir | None = None, trainer_info: dict[str, Any] | None = None
) -> BatchRun:
    """Build a run as :func:`crop_marl.rl.train.train` would: its native vec env and SB3 model
    (seeded: SB3's initial parameters; schedules and fast_torch's optimizer as there), the
    callback that sets scheduled attributes; with a ``run_dir`` (whose lock the caller holds),
    prepared and given its config.json, TensorBoard logger and
    :class:`~crop_marl.rl.train.ProtocolEval`."""
    targets: list[ResolvedTarget] = []
    if run_dir is not None:
        run_dir.prepare()
        targets = resolve_targets(config)
        write_run_config(run_dir, config, targets, trainer_info)
    venv = make_vec_env(
        config.env_options(), config.n_envs, config.seed, backend="native", critic=config.critic
    )
    kwargs, per_update = schedules.resolve(config.hyperparams, config.steps)
    kwargs = fast_torch_kwargs(config.algo, config.fast_torch, kwargs)  # model.zip's optimizer
    model = ALGORITHMS[config.algo](
        "MlpPolicy", venv, seed=config.seed, device="cpu", verbose=0, **kwargs
    )
    callbacks: list[Any] = []
    if per_update:
        callbacks.append(schedules.ScheduleCallback(per_update, config.steps))
    evaluator = None
    if run_dir is not None:
        model.set_logger(configure(str(run_dir.tb_dir), ["tensorboard"]))
        evaluator = ProtocolEval(config, run_dir, model.observation_space, targets=targets)
        callbacks.append(evaluator)
    rng = np.random.default_rng(config.seed)
    run = BatchRun(config, run_dir, model, venv, CallbackList(callbacks), evaluator, rng)
    run.targets = targets
    if not config.shared_parameters:
        for j in range(1, venv.venv.n_agents):
            extra = build_model(config, model.observation_space, model.action_space)
            _sb3_init(extra.policy, _agent_seed(config.seed, j))
            run.agents.append(extra)
        if evaluator is not None:
            evaluator.acting = AgentModels(run.models)
    return run


def _agent_seed(seed: int, index: int) -> int:
    """A seed for agent ``index``'s (or critic ``index``'s) fresh parameters of a run."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _sb3_init(policy: Any, seed: int) -> None:
    """SB3's orthogonal initialisation of an ``MlpPolicy`` (its ``ortho_init`` gains), drawn
    from torch's generator seeded with ``seed`` (its state restored afterwards)."""
    from functools import partial

    gains = {policy.mlp_extractor: np.sqrt(2), policy.action_net: 0.01, policy.value_net: 1.0}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for module, gain in gains.items():
            module.apply(partial(policy.init_weights, gain=gain))


def _check_model(model: Any, where: str) -> None:
    if not isinstance(model.action_space, Discrete):
        raise ValueError(f"{where}: the batched trainer needs a Discrete action space")
    if not isinstance(model.observation_space, Box):
        raise ValueError(f"{where}: the batched trainer needs a Box observation space")
    if type(model.policy.features_extractor) is not FlattenExtractor:
        raise ValueError(f"{where}: the batched trainer needs SB3's FlattenExtractor")


def _optimizer_for(stack: StackedActorCritic, optimizer: Any) -> StackedAdam | StackedRMSprop:
    """The stacked counterpart of an SB3 policy's torch optimizer, with its settings."""
    d = optimizer.defaults
    if type(optimizer) is torch.optim.Adam and not (
        d["weight_decay"] or d["amsgrad"] or d.get("maximize")
    ):
        return StackedAdam(stack, eps=d["eps"], betas=tuple(d["betas"]))
    if type(optimizer) is torch.optim.RMSprop and not (
        d["weight_decay"] or d["momentum"] or d["centered"] or d.get("maximize")
    ):
        return StackedRMSprop(stack, alpha=d["alpha"], eps=d["eps"])
    raise ValueError(f"the batched trainer has no stacked form of the optimizer {optimizer!r}")


class BatchTrainer:
    """Trains the runs of one batch to the end (see the module docstring).

    Args:
        runs: the batch's runs, built by :func:`make_run`, all with one :func:`batch_key`.
        device: where the stacked networks and rollouts live.
    """

    def __init__(self, runs: list[BatchRun], device: torch.device, rollout_forward: str = "numpy"):
        if rollout_forward not in ROLLOUT_FORWARDS:
            raise ValueError(
                f"rollout_forward must be one of {ROLLOUT_FORWARDS}, got {rollout_forward!r}"
            )
        self.runs = list(runs)
        self.device = device
        self.rollout_forward = rollout_forward
        first = runs[0].model
        for r in runs:
            _check_model(r.model, r.config.run_name)
        self.algo = runs[0].config.algo
        self.n_steps = int(first.n_steps)
        self.slots = int(first.env.num_envs)
        self.obs_shape = tuple(first.observation_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        native = runs[0].venv.venv
        # networks per run: one, or one per agent (net s·P + j is agent j of run s)
        self.P = 1 if runs[0].config.shared_parameters else int(native.n_agents)
        self.m = self.slots // self.P  # slots per network
        self.critic_dim = native.critic_dim or None
        n_actions = int(first.action_space.n)
        # a portable run's update keeps the arithmetic its pinned bits were made with
        portable = determinism.wants_portable(r.config for r in runs)
        self.stack = StackedActorCritic(
            len(runs) * self.P,
            self.obs_dim,
            n_actions,
            device,
            self.critic_dim,
            native_kernels=not portable,
        )
        for s, r in enumerate(runs):
            for j, model in enumerate(r.models):
                seed = _agent_seed(r.config.seed, 1000 + j)  # a critic's own first layer
                self.stack.load_sb3(s * self.P + j, model.policy, seed=seed)
        self.optimizer = _optimizer_for(self.stack, first.policy.optimizer)
        # rollouts in numpy: on the CPU, unless portable (whose bits must not depend on numpy's
        # CPU-dispatched kernels) or asked otherwise; the same for the whole batch
        self._numpy = rollout_forward == "numpy" and device.type == "cpu" and not portable
        self._policy: RolloutPolicy | None = None  # the numpy rollout step of self.stack
        self._may_evaluate_now = True  # whether a run's evaluator may run within this rollout
        self.seconds = {"collect": 0.0, "update": 0.0}  # CPU time of rollouts and updates
        # per run (dim 0), set by train(): the last observations (S, slots, *obs_shape), whether
        # they start an episode (S, slots), the last step's dones (S, slots)
        self.obs = np.zeros((0,), dtype=np.int8)
        self.episode_starts = np.zeros((0,), dtype=np.float32)
        self.dones = np.zeros((0,), dtype=bool)
        self.critic_obs = np.zeros((0,), dtype=np.int8)  # (S, slots, C) with a critic input
        self._explained: list[float] = []

    # -- runs × slots and networks × their slots ------------------------------------------------

    def _to_nets(self, a: Any, lead: int = 0) -> Any:
        """(*lead, R, slots, *rest) → (*lead, R·P, slots / P, *rest): slot k·P + j of run s goes
        to network s·P + j (the identity with shared parameters). numpy arrays or tensors."""
        if self.P == 1:
            return a
        shape = tuple(a.shape)
        R, rest = shape[lead], shape[lead + 2 :]
        a = a.reshape(*shape[:lead], R, self.m, self.P, *rest).swapaxes(lead + 1, lead + 2)
        return a.reshape(*shape[:lead], R * self.P, self.m, *rest)

    def _to_runs(self, a: Any) -> Any:
        """The inverse of :meth:`_to_nets` (no leading dims): (R·P, slots / P, *rest) → (R, slots,
        *rest)."""
        if self.P == 1:
            return a
        shape = tuple(a.shape)
        R, rest = shape[0] // self.P, shape[2:]
        a = a.reshape(R, self.P, self.m, *rest).swapaxes(1, 2)
        return a.reshape(R, self.slots, *rest)

    def _nets_of(self, runs: list[int]) -> list[int]:
        return [s * self.P + j for s in runs for j in range(self.P)]

    def _per_net(self, values: Any) -> Any:
        """A per-run (R,) array as one value per network (R·P,)."""
        return np.repeat(np.asarray(values), self.P)

    def _per_run(self, values: NDArray[Any], s: int) -> float:
        """Run ``s``'s figure from a per-network (R·P,) array: the mean over its networks."""
        if self.P == 1:
            return float(values[s])
        return float(np.mean(values[s * self.P : (s + 1) * self.P]))

    def _critic_now(self) -> NDArray[np.int8]:
        return self.envs.critic_obs

    def _store(self, s: int) -> None:
        """Run ``s``'s networks into its SB3 model(s)."""
        for j, model in enumerate(self.runs[s].models):
            self.stack.store_sb3(s * self.P + j, model.policy)

    # -- the learn() loop ------------------------------------------------------------------------

    def train(self) -> None:
        """SB3's ``learn()`` for every run: rollouts and updates until each run's budget is spent
        or its callback stops it; each run is written out the moment it ends."""
        for r in self.runs:
            total, callback = r.model._setup_learn(r.config.steps, r.callback)
            assert callback is r.callback
            r.t0 = time.perf_counter()
        with self._evaluations_played_together("training_start"):
            for r in self.runs:
                r.callback.on_training_start(locals(), globals())
        self.obs = np.stack([np.asarray(r.model._last_obs) for r in self.runs])
        self.envs = MultiRunVecEnv([r.venv for r in self.runs], self.obs)
        self.episode_starts = np.ones((len(self.runs), self.slots), dtype=np.float32)
        if self.critic_dim:
            self.critic_obs = self._critic_now()
        # fast_torch's other half (the first is the optimizer): the evaluations' action
        # distributions skip their argument checks, as under SB3's learn()
        with distribution_checks(not all(r.config.fast_torch for r in self.runs)):
            self._loop()

    def _loop(self) -> None:
        while self.runs:
            t0 = time.process_time()
            data = self._collect()
            self.seconds["collect"] += time.process_time() - t0
            if data is None:
                continue  # every run stopped at the start of this rollout
            for r in self.runs:
                r.callback.on_rollout_end()
                r.iteration += 1
                r.model._update_current_progress_remaining(r.model.num_timesteps, r.total)
                if r.iteration % LOG_INTERVAL[self.algo] == 0:
                    _dump_logs(r.model, r.iteration)
            t0 = time.process_time()
            self._update(data)
            self.seconds["update"] += time.process_time() - t0
            ended = [s for s, r in enumerate(self.runs) if r.model.num_timesteps >= r.total]
            with self._evaluations_played_together("training_end", ended):
                for s in ended:
                    self._finish(s)
            self._drop(ended)

    # -- rollouts --------------------------------------------------------------------------------

    def _collect(self) -> Rollout | None:
        """One rollout of ``n_steps`` for every run (SB3's ``collect_rollouts``); None when every
        run's callback stopped it."""
        self._may_evaluate_now = False
        for s, r in enumerate(self.runs):
            if _may_evaluate(r, self.n_steps * self.slots):
                self._store(s)  # the callback reads the current policy
                self._may_evaluate_now = True
        with self._evaluations_played_together("rollout_start"):
            for r in self.runs:
                r.callback.on_rollout_start()
        T, n, dev, C, D = self.n_steps, self.slots, self.device, self.critic_dim, self.obs_dim
        S = len(self.runs)
        buf = _Collected.empty(T, S, n, S * self.P, self.m, D, dev, C)
        uniforms = np.stack([r.rng.random((T, n), dtype=np.float32) for r in self.runs], axis=1)
        buf.uniforms = torch.as_tensor(self._to_nets(uniforms, lead=1), device=dev)
        policy = self._rollout_policy()
        host = buf.host() if policy is not None else None
        for t in range(T):
            S = len(self.runs)
            obs = self._to_nets(self.obs.reshape(S, n, D))
            if host is not None and policy is not None:  # numpy, on the buffers' memory
                x = host["obs"][t]
                x[..., :D] = obs
                xc = None
                if C:
                    xc = host["critic_obs"][t]
                    xc[..., :C] = self._to_nets(self.critic_obs)
                actions, log_probs, values = policy.act(x, host["uniforms"][t], xc)
                host["actions"][t], host["values"][t], host["log_probs"][t] = (
                    actions,
                    values,
                    log_probs,
                )
            else:
                x = buf.obs[t]
                x[..., :D].copy_(torch.from_numpy(np.ascontiguousarray(obs)))
                xc = None
                if C:
                    xc = buf.critic_obs[t]
                    xc[..., :C].copy_(
                        torch.from_numpy(np.ascontiguousarray(self._to_nets(self.critic_obs)))
                    )
                with torch.no_grad():
                    logits, values_t = self.stack.forward(x, xc)
                    actions_t, log_probs_t = _sample(logits, buf.uniforms[t])
                buf.actions[t], buf.values[t], buf.log_probs[t] = actions_t, values_t, log_probs_t
                actions = actions_t.cpu().numpy()
            new_obs, rewards, dones, ended = self.envs.step(self._to_runs(actions))
            new_critic = self._critic_now() if C else self.critic_obs
            stopped, bootstrap = [], []
            last_key = "terminal_critic_observation" if C else "terminal_observation"
            for r in self.runs:
                r.model.num_timesteps += n
            with self._evaluations_played_together("step"):
                going = {s for s, r in enumerate(self.runs) if r.callback.on_step()}
            for s, r in enumerate(self.runs):
                if s not in going:
                    stopped.append(s)  # learn() returns at once: nothing of this step is kept
                    continue
                slots, infos = ended[s]
                if not slots:
                    continue
                # SB3 reads the infos of the slots that ended alone (episode, is_success)
                r.model._update_info_buffer(infos, np.ones(len(slots), dtype=bool))
                for i, info in zip(slots, infos, strict=True):
                    last = info.get(last_key)
                    if last is not None and info.get("TimeLimit.truncated", False):
                        bootstrap.append((s, i, last))
            if bootstrap:
                self._bootstrap(rewards, bootstrap)
            buf.rewards[t], buf.episode_starts[t] = rewards, self.episode_starts
            for s in stopped:
                self._finish(s)
            self.obs, self.episode_starts, self.dones = new_obs, dones.astype(np.float32), dones
            self.critic_obs = new_critic
            if stopped:
                keep = self._drop(stopped)
                if not self.runs:
                    return None
                buf.keep(keep, self._nets_of(keep))
                policy = self._rollout_policy()
                host = buf.host() if policy is not None else None
        return self._finish_rollout(buf)

    @contextmanager
    def _evaluations_played_together(
        self, hook: str, runs: list[int] | None = None
    ) -> Iterator[None]:
        """Around the calls of ``hook`` for the runs ``runs`` (default: all): the evaluations
        they are about to make, played beforehand all at once (:mod:`crop_marl.rl.joint_eval`)
        where the rollouts run in numpy (their arithmetic, up to rounding, is then this
        machine's anyway) and each run has one network; anything not played then (an env that
        does not fit, a hook that did not evaluate after all) plays or is dropped as before."""
        given: list[ProtocolEval] = []
        due: list[int] = []
        if self.P == 1 and self._numpy and (hook != "step" or self._may_evaluate_now):
            due = runs_due(self.runs, hook, runs)
        evaluators = [ev for s in due if (ev := self.runs[s].evaluator) is not None]
        jobs = [
            EvalJob(s, t.options, t.episodes, t.deterministic, ev.seed)
            for s, ev in zip(due, evaluators, strict=True)
            for t in ev.targets
        ]
        if jobs and jobs_fit(jobs):
            t0 = time.perf_counter()
            results = iter(play_jobs(StackedActors.of(self.stack), jobs))
            share = (time.perf_counter() - t0) / len(evaluators)
            for ev in evaluators:
                ev.played = ([next(results) for _ in ev.targets], share)
                given.append(ev)
        try:
            yield
        finally:
            for ev in given:
                ev.played = None

    def _rollout_policy(self) -> RolloutPolicy | None:
        """The numpy rollout step for the current stack (kept while the stack is: it reads the
        parameters in place); None: the torch path (on CUDA, for portable runs, or asked for)."""
        if not self._numpy:
            return None
        if self._policy is None or self._policy.stack is not self.stack:
            self._policy = RolloutPolicy(self.stack, self.m)
        return self._policy

    def _bootstrap(self, rewards: NDArray[np.float32], items: list[tuple[int, int, Any]]) -> None:
        """SB3's timeout bootstrap: ``reward += γ · V(terminal observation)`` where the step
        limit, not the episode, ended a slot."""
        nets = [s * self.P + i % self.P for s, i, _ in items]
        runs = torch.as_tensor(nets, device=self.device)
        obs = np.stack([np.asarray(last).reshape(-1) for _, _, last in items])
        dim = self.critic_dim or self.obs_dim  # the critic's input: its own or the observation
        x = torch.ones(len(items), dim + 1, device=self.device)
        x[:, :dim] = torch.from_numpy(obs.astype(np.float32))
        with torch.no_grad():
            values = self.stack.values_of(runs, x).cpu().numpy()
        for (s, i, _), v in zip(items, values, strict=True):
            rewards[s, i] += np.float32(self.runs[s].model.gamma) * v

    def _finish_rollout(self, buf: _Collected) -> Rollout:
        """Values after the last step, GAE, and the rollout in SB3's sample order."""
        S, n, D, C, P = len(self.runs), self.slots, self.obs_dim, self.critic_dim, self.P
        x = torch.ones(S * P, self.m, D + 1, device=self.device)
        x[..., :D] = torch.from_numpy(
            np.ascontiguousarray(self._to_nets(self.obs.reshape(S, n, D)))
        )
        xc = None
        if C:
            xc = torch.ones(S * P, self.m, C + 1, device=self.device)
            xc[..., :C] = torch.from_numpy(np.ascontiguousarray(self._to_nets(self.critic_obs)))
        with torch.no_grad():
            _, last_values = self.stack.forward(x, xc)
        gammas = np.array([[r.model.gamma] for r in self.runs for _ in range(P)])
        lambdas = np.array([[r.model.gae_lambda] for r in self.runs for _ in range(P)])
        values = buf.values.cpu().numpy()
        # per network, from its own slots' rewards and ends (each agent's own, apart)
        advantages, returns = gae(
            np.ascontiguousarray(self._to_nets(buf.rewards, lead=1)),
            values,
            np.ascontiguousarray(self._to_nets(buf.episode_starts, lead=1)),
            last_values.cpu().numpy(),
            np.ascontiguousarray(self._to_nets(self.dones.astype(np.float32))),
            gammas,
            lambdas,
        )
        self._explained = explained_variances(values, returns, len(self.runs))
        dev = self.device
        return Rollout(
            obs=flatten_steps(buf.obs).contiguous(),
            actions=flatten_steps(buf.actions).contiguous(),
            log_probs=flatten_steps(buf.log_probs).contiguous(),
            values=flatten_steps(buf.values).contiguous(),
            advantages=flatten_steps(torch.as_tensor(advantages, device=dev)).contiguous(),
            returns=flatten_steps(torch.as_tensor(returns, device=dev)).contiguous(),
            critic_obs=None
            if buf.critic_obs is None
            else flatten_steps(buf.critic_obs).contiguous(),
        )

    # -- updates ---------------------------------------------------------------------------------

    def _update(self, data: Rollout) -> None:
        """One ``train()`` of every run, with the settings its SB3 model holds right now."""
        models = [r.model for r in self.runs]
        progress = [m._current_progress_remaining for m in models]
        lr = np.array([m.lr_schedule(p) for m, p in zip(models, progress, strict=True)])
        common = {
            "ent_coef": self._per_net([float(m.ent_coef) for m in models]),
            "vf_coef": self._per_net([float(m.vf_coef) for m in models]),
            "max_grad_norm": self._per_net([float(m.max_grad_norm) for m in models]),
        }
        first = models[0]
        if self.algo == "ppo":
            clip = np.array([m.clip_range(p) for m, p in zip(models, progress, strict=True)])
            settings = PPOSettings(
                lr=self._per_net(lr),
                clip_range=self._per_net(clip),
                n_epochs=int(first.n_epochs),
                batch_size=int(first.batch_size),
                normalize_advantage=bool(first.normalize_advantage),
                **common,
            )
            N = data.actions.shape[1]
            perms = np.stack(
                [
                    np.stack([r.rng.permutation(N) for r in self.runs for _ in range(self.P)])
                    for _ in range(first.n_epochs)
                ]
            )
            stats = ppo_update(self.stack, self.optimizer, data, settings, perms)
            updates = int(first.n_epochs)
        else:
            a2c = A2CSettings(
                lr=self._per_net(lr), normalize_advantage=bool(first.normalize_advantage), **common
            )
            stats = a2c_update(self.stack, self.optimizer, data, a2c)
            updates = 1
        for s, (r, m) in enumerate(zip(self.runs, models, strict=True)):
            m._n_updates += updates
            r.extra["lr"] = float(lr[s])
            logger = m.logger
            logger.record("train/learning_rate", float(lr[s]))  # as _update_learning_rate does
            for key, values in stats.values.items():
                logger.record(key, self._per_run(values, s))
            logger.record("train/explained_variance", self._explained[s])
            logger.record("train/n_updates", m._n_updates, exclude="tensorboard")

    # -- ending runs -----------------------------------------------------------------------------

    def _finish(self, s: int) -> None:
        """End run ``s`` as ``learn()`` ends: final evaluation (if due), then the run directory."""
        r = self.runs[s]
        self._store(s)
        r.callback.on_training_end()
        wall = time.perf_counter() - r.t0
        lr = r.extra.get("lr", float(r.model.lr_schedule(1.0)))
        for j, model in enumerate(r.models):
            policy = model.policy
            policy.optimizer.load_state_dict(self.optimizer.sb3_state(s * self.P + j, policy, lr))
        for extra in r.agents:
            extra.num_timesteps, extra._n_updates = r.model.num_timesteps, r.model._n_updates
        r.model._last_obs = self.obs[s].copy()
        _close(r)
        if r.run_dir is not None:
            assert r.evaluator is not None  # make_run gives every run with a directory one
            save_agent_models(r.run_dir, r.agents)
            r.summary = save_run(r.run_dir, r.config, r.model, r.evaluator, r.targets, wall)
        r.venv.close()
        if r.run_dir is not None:
            r.run_dir.mark_done()

    def _drop(self, ended: list[int]) -> list[int]:
        """Remove the runs ``ended`` from the batch; returns the indices kept."""
        keep = [s for s in range(len(self.runs)) if s not in set(ended)]
        if ended and keep:
            nets = self._nets_of(keep)
            self.stack = self.stack.select(nets)
            self.optimizer = self.optimizer.select(self.stack, nets)
            self.obs, self.episode_starts = self.obs[keep], self.episode_starts[keep]
            self.dones = self.dones[keep]
            if self.critic_dim:
                self.critic_obs = self.critic_obs[keep]
        self.runs = [self.runs[s] for s in keep]
        if ended and keep:
            self.envs.keep(keep)
        return keep


def runs_due(runs: list[BatchRun], hook: str, among: list[int] | None = None) -> list[int]:
    """The indices (of ``among``, default all) of the runs whose evaluator evaluates on the next
    call of ``hook`` (:meth:`~crop_marl.rl.protocol.ProtocolEval.evaluates_on`)."""
    indices = range(len(runs)) if among is None else among
    return [s for s in indices if (ev := runs[s].evaluator) is not None and ev.evaluates_on(hook)]


def _may_evaluate(run: BatchRun, rollout: int) -> bool:
    """Whether the run's evaluator may read its policy during a rollout of ``rollout`` steps
    from now (at its start after an update, or at a step within it before the update)."""
    if run.evaluator is None:
        return False
    return run.model.num_timesteps + rollout >= run.evaluator.next_eval


@dataclass
class _Collected:
    """A rollout being collected: device arrays per network (n_steps, networks, their slots,
    ...), host arrays per run (n_steps, runs, slots)."""

    obs: torch.Tensor  # float, with the column of ones
    actions: torch.Tensor
    values: torch.Tensor
    log_probs: torch.Tensor
    rewards: NDArray[np.float32]
    episode_starts: NDArray[np.float32]
    uniforms: torch.Tensor
    critic_obs: torch.Tensor | None = None  # float, with the column of ones

    @classmethod
    def empty(
        cls, T: int, R: int, n: int, S: int, m: int, D: int, device: torch.device, C: int | None
    ) -> _Collected:
        """R runs of n slots each, S networks of m slots each, observations of D values and
        critic inputs of C (None: the critic reads the observation)."""
        return cls(
            obs=torch.ones(T, S, m, D + 1, device=device),
            actions=torch.zeros(T, S, m, dtype=torch.long, device=device),
            values=torch.zeros(T, S, m, device=device),
            log_probs=torch.zeros(T, S, m, device=device),
            rewards=np.zeros((T, R, n), dtype=np.float32),
            episode_starts=np.zeros((T, R, n), dtype=np.float32),
            uniforms=torch.zeros(T, S, m, device=device),
            critic_obs=None if C is None else torch.ones(T, S, m, C + 1, device=device),
        )

    def host(self) -> dict[str, NDArray[Any]]:
        """numpy views of the CPU tensors (the rollout's numpy path writes through them)."""
        names = ("obs", "actions", "values", "log_probs", "uniforms", "critic_obs")
        return {n: getattr(self, n).numpy() for n in names if getattr(self, n) is not None}

    def keep(self, runs: list[int], nets: list[int]) -> None:
        index = torch.as_tensor(nets, device=self.obs.device)
        for name in ("obs", "actions", "values", "log_probs", "uniforms", "critic_obs"):
            if getattr(self, name) is not None:
                setattr(self, name, getattr(self, name).index_select(1, index))
        self.rewards, self.episode_starts = self.rewards[:, runs], self.episode_starts[:, runs]


def _dump_logs(model: Any, iteration: int) -> None:
    """SB3's per-iteration log dump (``dump_logs`` from SB3 2.6 on, ``_dump_logs`` before)."""
    dump = getattr(model, "dump_logs", None) or model._dump_logs
    dump(iteration)


def _sample(logits: torch.Tensor, uniforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Categorical draws by inverse CDF: (S, n, A) logits and (S, n) uniforms in [0, 1) →
    actions (S, n) and their log-probabilities (S, n)."""
    log_softmax = torch.log_softmax(logits, -1)
    cdf = log_softmax.exp().cumsum(-1)
    actions = (cdf <= uniforms[..., None]).sum(-1).clamp_(max=logits.shape[-1] - 1)
    return actions, torch.gather(log_softmax, 2, actions[..., None])[..., 0]


def explained_variances(
    values: NDArray[np.float32], returns: NDArray[np.float32], runs: int
) -> list[float]:
    """SB3's ``explained_variance(values, returns)`` of each run, all at once (an A2C rollout is
    20 samples, where one call per run was a visible share of the batch's time).

    Args:
        values, returns: (T, R·P, m) per network (run s: networks s·P to (s + 1)·P).
        runs: R.
    """
    T = values.shape[0]
    v = values.reshape(T, runs, -1).swapaxes(0, 1).reshape(runs, -1)
    y = returns.reshape(T, runs, -1).swapaxes(0, 1).reshape(runs, -1)
    var_y = y.var(axis=1)
    residual = (y - v).var(axis=1)
    return [
        math.nan if vy == 0 else float(1 - r / vy) for vy, r in zip(var_y, residual, strict=True)
    ]


def train_batch(
    configs: Sequence[RunConfig],
    run_dirs: Sequence[str | Path],
    device: str = "auto",
    force: bool = False,
    lock: bool = True,
) -> list[dict[str, Any]]:
    """Train ``configs`` (each into its ``run_dirs`` entry) together; return their summaries.

    Finished run directories are left alone (their summaries returned) unless ``force``;
    unfinished ones are cleared of their run files and trained from scratch (a folder holding
    anything else is refused, :meth:`crop_marl.rl.rundir.RunDir.prepare`). Runs must share
    :func:`batch_key`.

    Args:
        lock: hold every run's lock while training (False: the caller holds them, as a sweep's
            batch worker does).

    Raises:
        ValueError: a bad config, one the batched trainer does not support, or runs that cannot
            share a batch (naming the first that differs).
        RunBusy: another process holds a run's lock (nothing is trained then).
    """
    if len(configs) != len(run_dirs):
        raise ValueError(f"{len(configs)} configs for {len(run_dirs)} run directories")
    if not configs:
        return []
    for config in configs:
        config.validate()
        reason = unsupported(config)
        if reason:
            raise ValueError(f"{config.run_name}: {reason}")
    keys = [batch_key(c) for c in configs]
    for config, key in zip(configs, keys, strict=True):
        if key != keys[0]:
            raise ValueError(
                f"{config.run_name} cannot share a batch with {configs[0].run_name}: "
                "(algo, obs size, slots, shared hyperparams, threads, deterministic) "
                f"{key} != {keys[0]}"
            )
    runs_dirs = [RunDir(p) for p in run_dirs]
    held: list[RunLock] = []
    try:
        if lock:
            for run in runs_dirs:
                taken = run.lock()
                if not taken.acquire():
                    raise RunBusy(
                        f"{run.path} is being written by another process (it holds "
                        f"{run.lock_file}); wait for it to end or choose another --out"
                    )
                held.append(taken)
        return _train_locked(configs, runs_dirs, device, force)
    finally:
        for taken in held:
            taken.release()


def _train_locked(
    configs: Sequence[RunConfig], runs_dirs: list[RunDir], device: str, force: bool
) -> list[dict[str, Any]]:
    summaries: list[dict[str, Any] | None] = [None] * len(configs)
    todo = []
    for i, run in enumerate(runs_dirs):
        if run.is_finished() and not force:
            summaries[i] = run.read_summary()
        else:
            todo.append(i)
    if todo:
        determinism.apply(configs[todo[0]])
        dev = resolve_device(determinism.device(configs[todo[0]], device), len(todo))
        info = {
            "name": "batched",
            "device": str(dev),
            "vec": "native",
            "batch": [configs[i].run_name for i in todo],
        }
        runs: list[BatchRun] = []
        try:
            for i in todo:
                runs.append(make_run(configs[i], runs_dirs[i], info))
            BatchTrainer(runs, dev).train()
        finally:
            for r in runs:  # metrics.csv and TensorBoard closed, also when training failed
                _close(r)
        for i, r in zip(todo, runs, strict=True):
            summaries[i] = r.summary
    assert all(s is not None for s in summaries)
    return [s for s in summaries if s is not None]


def _close(run: BatchRun) -> None:
    """Close a run's metrics.csv and its TensorBoard writer (again is harmless)."""
    if run.evaluator is not None:
        run.evaluator.close()
    if run.run_dir is not None:
        run.model.logger.close()


__all__ = [
    "AUTO_CUDA_RUNS",
    "BatchRun",
    "BatchTrainer",
    "make_run",
    "batch_key",
    "resolve_device",
    "resolved_hyperparams",
    "train_batch",
    "unsupported",
]
