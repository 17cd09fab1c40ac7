"""``trainer = "sb3"``: one run through SB3's own ``learn()``, the reference the batched trainer
is checked against."""

from __future__ import annotations

import time
from typing import Any

from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure

from . import determinism, schedules
from .algorithms import ALGORITHMS, fast_torch_kwargs, fast_torch_learning
from .config import RunConfig
from .protocol import ProtocolEval
from .run_record import save_run, write_run_config
from .rundir import RunDir
from .targets import resolve_targets
from .vec import make_vec_env


def train_sb3(config: RunConfig, run: RunDir, progress_bar: bool) -> dict[str, Any]:
    """Train ``config`` into the prepared, locked ``run`` with SB3's ``learn()``; its summary."""
    run.prepare()
    targets = resolve_targets(config)
    determinism.apply(config)
    write_run_config(run, config, targets)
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
