"""What a run records of itself: config.json (with the versions and CPU that made it) and, once
trained, model.zip and summary.json. Both trainers write through these."""

from __future__ import annotations

import contextlib
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

from ..gridworld.grid import ACTION_NAMES
from ..gridworld.observations import observation_params
from .config import RunConfig
from .determinism import settings
from .protocol import ProtocolEval, steps_to_threshold
from .rundir import RunDir, named_errors, space_to_json
from .targets import ResolvedTarget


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
        "spaces": {
            "observation": space_to_json(targets[0].observation_space),
            "actions": len(ACTION_NAMES),
            "agents": targets[0].n_agents,
        },
        "versions": versions(),
        "numerics": settings(),
    }
    if trainer is not None:
        data["trainer"] = trainer
    run.write_json(run.CONFIG, data)


def save_agent_models(run: RunDir, models: list[Any]) -> None:
    """Save agents 1.. 's SB3 models of a run with separate parameters as model_agent<j>.zip
    (agent 0's is model.zip, which :func:`save_run` writes)."""
    for j, model in enumerate(models, start=1):
        path = run.agent_model_file(j)
        tmp = path.with_name(f".{path.stem}.tmp.zip")
        try:
            with named_errors(tmp):
                model.save(tmp)
            with named_errors(path):
                os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise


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
