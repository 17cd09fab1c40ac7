"""The Ray backend of a sweep: each run (or batch) a Ray task that trains in a temporary folder on
its node and sends the run directory back as an archive, installed in one rename, so a cluster
needs no shared filesystem.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tarfile
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..rl.rundir import (
    NotARunFolder,
    RunDir,
    RunDirError,
    RunLock,
    fills_the_disk,
    fs_error_line,
    fsync_dir,
    fsync_file,
    is_finished,
)
from .sweep_jobs import (
    POLL_SECONDS,
    TEMP_PREFIX,
    BackendUnavailable,
    Outcome,
    failure_line,
    finished_outcome,
    last_line,
    lock_path,
    not_started,
    record_error,
)

if TYPE_CHECKING:  # the CLI imports this module for every command: keep torch out of it
    from ..rl.config import RunConfig
    from .sweep_spec import PlannedRun


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise BackendUnavailable(
            "the ray backend needs Ray: pip install 'crop-marl[ray]' (or pip install 'ray>=2.9')"
        ) from None
    return ray


def _pack(folder: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(folder, arcname=".")
    return buf.getvalue()


_TEMP_LOCK = ".crop-marl-task.lock"


def _remove_stale_temp(root: Path) -> None:
    """Remove the temporary folders of Ray tasks that were killed: ours by name, with a lock
    file inside that no live task holds."""
    for folder in root.glob(f"{TEMP_PREFIX}*"):
        lock = RunLock(folder / _TEMP_LOCK)
        if folder.is_symlink() or not (folder / _TEMP_LOCK).is_file():
            continue
        try:
            if not lock.acquire():
                continue  # a live task's
        except OSError:
            continue
        try:
            shutil.rmtree(folder, ignore_errors=True)
        finally:
            lock.release()


def portable_options(config: RunConfig) -> dict[str, Any]:
    """Ray task options for ``config``: a portable run gets workers whose environment holds
    :data:`crop_marl.rl.determinism.PORTABLE_ENV` from their start (before torch)."""
    if config.deterministic != "portable":
        return {}
    from ..rl.determinism import environment

    return {"runtime_env": {"env_vars": environment()}}


def _ray_train(config: RunConfig) -> dict[str, Any]:
    """A Ray task: train in a temporary folder on this node, return the run directory packed.

    The folder holds a lock while the task lives, so a later task can tell a folder left by a
    killed one (removed) from a running one's.
    """
    from ..rl.train import train

    root = Path(tempfile.gettempdir())
    _remove_stale_temp(root)
    tmp = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=root))
    lock = RunLock(tmp / _TEMP_LOCK)
    lock.acquire()
    run_dir = tmp / config.run_name
    error = None
    try:
        try:
            train(config, run_dir)
        except Exception as err:
            error = f"{traceback.format_exc()}\n{failure_line(err)}\n"
        archive = _pack(run_dir) if run_dir.is_dir() else None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        lock.release()
    return {"error": error, "archive": archive}


def _ray_train_batch(configs: list[RunConfig], device: str) -> list[dict[str, Any]]:
    """A Ray task for a batch: train the runs together in a temporary folder on this node, return
    each run directory packed (and the batch's traceback in each run it did not finish)."""
    from ..rl.batched import train_batch

    root = Path(tempfile.gettempdir())
    _remove_stale_temp(root)
    tmp = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=root))
    lock = RunLock(tmp / _TEMP_LOCK)
    lock.acquire()
    run_dirs = [tmp / str(i) / c.run_name for i, c in enumerate(configs)]
    error = None
    try:
        try:
            train_batch(configs, run_dirs, device=device)
        except Exception as err:
            error = f"{traceback.format_exc()}\n{failure_line(err)}\n"
        return [
            {
                "error": None if is_finished(d) else error,
                "archive": _pack(d) if d.is_dir() else None,
            }
            for d in run_dirs
        ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        lock.release()


def _discard(folder: Path) -> None:
    """Remove a run folder that holds only run files (RunDir's rule); refuse anything else."""
    if folder.is_symlink() or not folder.is_dir():
        raise NotARunFolder(f"refusing to replace {folder}: it is not a folder crop-marl made")
    run = RunDir(folder)
    foreign = run.foreign_entries()
    if foreign:
        raise NotARunFolder(
            f"refusing to replace {folder}: it holds {', '.join(foreign[:5])}, which crop-marl "
            "did not write; move them away"
        )
    run.clear()
    folder.rmdir()


def install(archive: bytes | None, run_dir: Path, error: str | None = None) -> None:
    """Put a packed run directory at ``run_dir`` in one rename (with ``error.txt`` if it failed).

    The caller holds the run's lock, so no one else installs into the same place. The files are
    fsynced before the rename and the folder after it. A ``run_dir`` already there is replaced
    only if it holds nothing but run files.

    Raises:
        RunDirError: ``run_dir`` holds files crop-marl did not write.
        OSError: a filesystem fault.
    """
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    for stale in run_dir.parent.glob(f".{run_dir.name}.incoming*"):  # a sweep killed mid-install
        with contextlib.suppress(RunDirError, OSError):
            _discard(stale)
    incoming = run_dir.with_name(f".{run_dir.name}.incoming{os.getpid()}")
    incoming.mkdir()
    try:
        if archive is not None:
            with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
                if hasattr(tarfile, "data_filter"):
                    tar.extractall(incoming, filter="data")
                else:  # Python < 3.11.4
                    tar.extractall(incoming)  # noqa: S202 - our own archive
        if error is not None:
            RunDir(incoming).write_error(error)
        for folder, _, files in os.walk(incoming):
            for name in files:
                fsync_file(Path(folder) / name)
            fsync_dir(Path(folder))
        if run_dir.exists() or run_dir.is_symlink():
            _discard(run_dir)
        os.replace(incoming, run_dir)
    except BaseException:
        with contextlib.suppress(RunDirError, OSError):
            _discard(incoming)
        raise
    fsync_dir(run_dir.parent)


def run_ray(
    runs: list[PlannedRun],
    out: Path,
    workers: int,
    address: str | None,
    on_outcome: Callable[[Outcome | None], None],
    jobs: list[list[PlannedRun]] | None = None,
    device: str = "auto",
) -> None:
    """Run ``runs`` as Ray tasks (one CPU each); report each as it ends.

    Connects to ``address`` when given (``"auto"``, ``"ray://host:10001"``...), else starts a
    local instance with ``workers`` CPUs; an instance this call started is shut down at the end.
    ``jobs`` (from :func:`plan_jobs`): a batch of batched runs is one task, trained on ``device``.
    """
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        # a task's traceback comes back in its result: worker logs would only break the progress bar
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        started = True
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_train)
    batch_task = ray.remote(num_cpus=1, max_retries=0)(_ray_train_batch)
    in_flight: dict[Any, tuple[list[PlannedRun], list[RunLock], float]] = {}
    try:
        for job in jobs if jobs is not None else [[r] for r in runs]:
            mine, locks = [], []
            for run in job:
                lock = RunLock(lock_path(out, run))
                try:
                    acquired = lock.acquire()
                except OSError as err:
                    on_outcome(Outcome(run, "failed", 0.0, fs_error_line(err)))
                    continue
                if not acquired:
                    on_outcome(Outcome(run, "busy", 0.0, "another process holds this run's lock"))
                    continue
                mine.append(run)
                locks.append(lock)
            if not mine:
                continue
            pinned = portable_options(mine[0].config)
            if mine[0].config.trainer == "batched":
                ref = batch_task.options(**pinned).remote([r.config for r in mine], device)
            else:
                ref = task.options(**pinned).remote(mine[0].config)
            in_flight[ref] = (mine, locks, time.perf_counter())
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                job_runs, locks, t0 = in_flight.pop(ref)
                try:
                    outcomes = _ray_outcomes(ray, ref, job_runs, out, time.perf_counter() - t0)
                finally:
                    for lock in locks:
                        lock.release()
                for outcome in outcomes:
                    on_outcome(outcome)
                stopping = next((o for o in outcomes if o.stops_sweep), None)
                if stopping is not None:  # nothing more can be written there
                    for other, (skipped, other_locks, _) in list(in_flight.items()):
                        ray.cancel(other, force=True)
                        for other_lock in other_locks:
                            other_lock.release()
                        del in_flight[other]
                        for run in skipped:
                            on_outcome(not_started(run, stopping))
            on_outcome(None)
    finally:
        for ref, (_, locks, _) in in_flight.items():
            ray.cancel(ref, force=True)
            for lock in locks:
                lock.release()
        if started:
            ray.shutdown()


# Ray's errors for a task that died with its worker or node, each with the one line a summary shows
# (Ray's own text, several sentences long, goes to the run's error.txt)
_LOST = (
    ("NodeDiedError", "lost: the Ray node it ran on died"),
    ("LocalRayletDiedError", "lost: the sweep's own Ray node died"),
    ("OutOfMemoryError", "lost: Ray's memory monitor killed its worker"),
    ("WorkerCrashedError", "lost: its Ray worker process died"),
    ("ObjectLostError", "lost: its result died with the Ray node that held it"),
)


def lost_line(ray: Any, err: BaseException) -> str | None:
    """The summary's line for a run lost with its Ray worker or node (None for other errors):
    the same command reruns it."""
    for name, line in _LOST:
        kind = getattr(ray.exceptions, name, None)
        if kind is not None and isinstance(err, kind):
            return f"{line} ({type(err).__name__})"
    return None


def _ray_outcomes(
    ray: Any, ref: Any, runs: list[PlannedRun], out: Path, seconds: float
) -> list[Outcome]:
    """The outcome of each run of a finished task (one SB3 run, or a batch)."""
    try:
        results = ray.get(ref)
    except Exception as err:  # the task's worker died, the node was lost, ...
        text = f"ray task failed: {type(err).__name__}: {err}"
        line = lost_line(ray, err) or last_line(text)
        outcomes = []
        for run in runs:
            unwritten = record_error(run.run_dir(out), text)
            message = line + (f" ({unwritten})" if unwritten else "")
            outcomes.append(Outcome(run, "failed", seconds, message))
        return outcomes
    if isinstance(results, dict):  # a single SB3 run's
        results = [results]
    return [
        _ray_install(run, out, result, seconds) for run, result in zip(runs, results, strict=True)
    ]


def _ray_install(run: PlannedRun, out: Path, result: dict[str, Any], seconds: float) -> Outcome:
    run_dir = run.run_dir(out)
    try:
        install(result["archive"], run_dir, result["error"])
    except (OSError, RunDirError) as err:
        line = fs_error_line(err) if isinstance(err, OSError) else str(err)
        unwritten = None if isinstance(err, NotARunFolder) else record_error(run_dir, line)
        message = line + (f" ({unwritten})" if unwritten else "")
        return Outcome(run, "failed", seconds, message, stops_sweep=fills_the_disk(err))
    if result["error"] is not None:
        return Outcome(run, "failed", seconds, last_line(result["error"]))
    return finished_outcome(run, run_dir, seconds)
