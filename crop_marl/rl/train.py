"""One training run with the paper's protocol: config → vector env → PPO/A2C → run directory.

:func:`train` dispatches to the run's trainer (:mod:`crop_marl.rl.sb3_trainer` or
:mod:`crop_marl.rl.batched`); :func:`load_run` and :func:`evaluate_run` read a finished run back.
The run directory's files and every read and write of them are :mod:`crop_marl.rl.rundir`'s
(config.json, metrics.csv, tb/, model.zip, summary.json, and ``done`` written last).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .batched import train_batch
from .config import EvalTarget, RunConfig
from .evaluate import EvalResult, Recorder, run_episodes, sb3_policy
from .rundir import RunBusy, RunDir
from .sb3_trainer import train_sb3
from .targets import resolve_target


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
        return train_sb3(config, run, progress_bar)
    finally:
        if held is not None:
            held.release()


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
