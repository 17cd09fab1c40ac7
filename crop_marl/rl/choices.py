"""The names a run chooses between, importable without torch (the CLI offers them as choices)."""

from __future__ import annotations

ALGOS = ("ppo", "a2c")
"""``RunConfig.algo``: SB3's PPO and A2C (the classes: ``crop_marl.rl.train.ALGORITHMS``)."""

ALGO_ALIASES = {"mappo": ("ppo", "state")}
"""Short names a run may give as ``algo``: name → (algorithm, critic). ``"mappo"`` is PPO with
the centralised critic (``critic = "state"``); a config stores the algorithm and the critic."""

ALGO_CHOICES = (*ALGOS, *ALGO_ALIASES)
"""What ``algo`` accepts in a config, a spec or on the command line."""

CRITICS = ("observation", "state", "full")
"""``RunConfig.critic``, what the critic reads (the batched trainer): ``observation``, the actor's
own observation (SB3's actor-critic); ``state``, the env's ``state()`` and the agent's one-hot
index (a centralised critic, MAPPO); ``full``, the agent's full observation (an asymmetric
actor-critic). The actor always reads the run's observation."""

VEC_BACKENDS = ("supersuit", "native")
"""``RunConfig.vec``: ``supersuit``, the reference stack of :mod:`crop_marl.rl.vec`; ``native``,
:class:`crop_marl.rl.fastvec.NativeVecEnv`, the same slots, seeding, dones and infos without
supersuit, several times faster."""

TRAINERS = ("sb3", "batched")
"""``RunConfig.trainer``: SB3's ``learn()`` (the reference), or :mod:`crop_marl.rl.batched`, the
same PPO/A2C for many runs in one process."""

DEVICES = ("auto", "cpu", "cuda")
"""Where the batched trainer puts its networks (``auto``: see
:func:`crop_marl.rl.batched.resolve_device`)."""

AUTO_CUDA_RUNS = 16
"""``device="auto"`` uses CUDA for batches of at least this many runs, when there is a GPU (a
choice, not a measurement: this project's machines have no GPU; small batches stay on the CPU,
where SB3's per-step policy calls also run)."""

EVAL_TIMINGS = ("after_update", "before_update")
"""``RunConfig.eval_timing``: evaluate after an update (each row scores the model that exists at its
step count) or, as the paper's code does, at the end of a rollout before its update (the same
models, each labelled one rollout later; an early stop then skips that update)."""

DETERMINISTIC = ("off", "portable")
"""``RunConfig.deterministic``: ``off``, the same bits on one machine; ``portable``, the same bits
on any x86-64 CPU (:mod:`crop_marl.rl.determinism`)."""
