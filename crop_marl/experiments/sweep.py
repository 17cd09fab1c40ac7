"""Sweeps: every (experiment, method, seed) of a spec, in parallel, resumable at any moment.

``crop-marl sweep SPEC --out DIR`` runs each run of the spec
(:mod:`crop_marl.experiments.sweep_spec`) that is not finished yet into
``DIR/<experiment>/<run_name>``:

- A run directory with ``done`` is never redone; one without is cleared and run from scratch
  (:func:`crop_marl.rl.train.train` does both), so a sweep can be stopped at any moment — Ctrl-C,
  SIGKILL, a lost machine — and the same command resumes it.
- Local backend (default): one worker process per run, at most ``--workers`` at a time (default:
  one per core), each with one torch thread. Workers come from a ``forkserver`` that has imported
  torch and SB3 once (``spawn`` where there is no forkserver). A worker exits as soon as the sweep
  process dies, and holds an exclusive lock (``DIR/<experiment>/.<run_name>.lock``) while it trains,
  so neither an orphan nor a second sweep on the same folder can write into a run another process
  is redoing.
- A run that fails leaves ``error.txt`` (the traceback, then the failure in one line) in its
  directory; the others go on, the sweep ends with a summary and exit status 1, and the next
  invocation retries it. Filesystem faults are such failures too, named by path; one that no
  later run can escape — a full disk, a read-only one — stops the scheduling of new runs, and
  the sweep ends with its summary listing the runs it did not start. A worker reports its failure
  through a pipe as well, so a failure is recorded even where ``error.txt`` cannot be written.
- ``trainer = "batched"`` runs (in the spec, or ``--trainer batched`` for all) are grouped into
  batches of runs that can train together (:func:`crop_marl.rl.batched.batch_key`), at most
  ``--max-batch`` each and split so that every worker has one where there are enough runs; a
  batch trains in one worker (:func:`crop_marl.rl.batched.train_batch`), still one run directory
  per run. A batch that dies is redone as a whole, without the runs it had finished.
- ``--backend ray``: the same runs as Ray tasks of one CPU each, on a local Ray instance or the
  cluster at ``--address``. Each task trains in a temporary folder on its node and sends the run
  directory back, which the sweep moves into place in one rename — so the cluster needs no shared
  filesystem, only crop-marl installed on its nodes. Ray is the optional extra
  ``pip install "crop-marl[ray]"``. A local instance goes down with the sweep, also when the sweep
  is SIGKILLed: its task processes at once, its dashboard and runtime-env agents within about a
  minute (measured with Ray 2.61); ``ray stop`` ends every Ray process of the machine at once.
  Ray keeps each instance's logs under ``/tmp/ray/session_*``. A task's temporary folder that a
  killed task left behind is removed by the next task on that node.

The resolved spec (every run's full config) is written to ``DIR/spec.json``; a previous one that
differs is kept as ``DIR/spec.<time>.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import io
import json
import multiprocessing
import multiprocessing.connection
import os
import shutil
import signal
import sys
import tarfile
import tempfile
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..argtypes import positive_float, positive_int
from ..rl.choices import AUTO_CUDA_RUNS, DEVICES, TRAINERS
from ..rl.rundir import (
    NotARunFolder,
    RunDir,
    RunDirError,
    RunLock,
    check_path,
    fills_the_disk,
    fs_error_line,
    fsync_dir,
    fsync_file,
    is_finished,
    write_atomic,
)

if TYPE_CHECKING:  # the CLI imports this module for every command: keep torch out of it
    from ..rl.train import RunConfig
    from .sweep_spec import PlannedRun, SweepSpec

BACKENDS = ("local", "ray")
ERROR_FILE = RunDir.ERROR
EXIT_FAILED = 1
EXIT_ORPHANED = 70
EXIT_BUSY = 75
POLL_SECONDS = 0.5
TEMP_PREFIX = "crop-marl-ray-"


class BackendUnavailable(RuntimeError):
    """The chosen backend cannot be used here (e.g. ray is not installed)."""


@dataclass
class Outcome:
    """What became of one run in this invocation."""

    run: PlannedRun
    status: str  # "done", "failed", "busy", "not started"
    seconds: float = 0.0
    message: str = ""
    summary: dict[str, Any] | None = None
    stops_sweep: bool = False
    """A failure no later run can escape (a full or read-only disk): start no more runs."""


@dataclass
class SweepResult:
    """A sweep's tally; ``exit_code`` is 0 only when every selected run is finished."""

    out: Path
    selected: int
    already_done: int
    outcomes: list[Outcome] = field(default_factory=list)
    mismatched: list[str] = field(default_factory=list)
    interrupted: bool = False
    stopped: str | None = None
    """Why the sweep started no more runs (a full or read-only disk), if it stopped early."""

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        unfinished = self.count("failed") + self.count("busy") + self.count("not started")
        return 0 if unfinished == 0 else 1


def default_workers() -> int:
    """One per core this process may use."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def select(runs: list[PlannedRun], only: Sequence[str] | None) -> list[PlannedRun]:
    """The runs whose ``experiment/run_name`` (or run name) matches any glob in ``only``."""
    if not only:
        return list(runs)
    return [
        r
        for r in runs
        if any(
            fnmatch.fnmatchcase(r.key, p) or fnmatch.fnmatchcase(r.config.run_name, p) for p in only
        )
    ]


def lock_path(out: Path, run: PlannedRun) -> Path:
    """The run's lock file (the same one ``crop-marl train`` takes for that folder)."""
    return RunDir(run.run_dir(out)).lock_file


def failure_line(err: BaseException) -> str:
    """A failure in one line: a filesystem fault by its path, anything else by its type."""
    if isinstance(err, OSError):
        return fs_error_line(err)
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[-1] if text else ''}".rstrip(": ")


def record_error(run_dir: Path, text: str) -> str | None:
    """Write ``error.txt``; None when written, else why it could not be (the sweep goes on)."""
    try:
        RunDir(run_dir).write_error(text)
    except (OSError, ValueError) as err:
        return (
            f"{ERROR_FILE} not written: {fs_error_line(err) if isinstance(err, OSError) else err}"
        )
    return None


def last_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


# -- the local backend --------------------------------------------------------------------------


def _exit_with_parent() -> None:
    """End this worker the moment the process that started it dies (e.g. SIGKILLed)."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(EXIT_ORPHANED)

    threading.Thread(target=watch, name="crop-marl-parent-watch", daemon=True).start()


def _local_worker(config: RunConfig, run_dir: str, report: Any) -> None:
    """Body of one worker process: lock, train, and on failure write error.txt.

    Whatever fails — the lock file, training, error.txt itself — ends as exit status
    EXIT_FAILED with ``{"line": ..., "stops_sweep": ...}`` sent through ``report`` (a pipe's
    sending end), so the sweep records it even where nothing can be written.
    """
    _exit_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the sweep process stops its workers itself
    code = EXIT_FAILED
    lock = None
    try:
        lock = RunDir(run_dir).lock()
        if not lock.acquire():
            code = EXIT_BUSY
        else:
            from ..rl.train import train

            train(config, run_dir, lock=False)  # we hold the lock, also while writing error.txt
            code = 0
    except Exception as err:
        line = failure_line(err)
        if isinstance(err, NotARunFolder):  # not ours: write nothing into it either
            unwritten: str | None = f"{ERROR_FILE} not written into a folder that is not a run's"
        else:
            unwritten = record_error(Path(run_dir), f"{traceback.format_exc()}\n{line}\n")
        with contextlib.suppress(OSError, ValueError):
            report.send({"line": line, "note": unwritten, "stops_sweep": fills_the_disk(err)})
    finally:
        if lock is not None:
            lock.release()
    sys.exit(code)


def _batch_worker(configs: list[RunConfig], run_dirs: list[str], device: str, report: Any) -> None:
    """Body of a batch's worker process: lock the runs it can, train those together, and on
    failure write error.txt into each of them that did not finish.

    Sends ``{"busy": [...], "refused": {index: line}, "failure": {...} | None}`` through
    ``report``: the runs it left to another process's lock, those whose folder is not a run's,
    and the batch's failure as :func:`_local_worker` reports one.
    """
    _exit_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    code = EXIT_FAILED
    locks: dict[int, RunLock] = {}
    sent: dict[str, Any] = {"busy": [], "refused": {}, "failure": None}
    try:
        for i, path in enumerate(run_dirs):
            lock = RunDir(path).lock()
            if lock.acquire():
                locks[i] = lock
            else:
                sent["busy"].append(i)
        mine = []
        for i in locks:  # a folder that is not a run's is reported, never written into
            try:
                if not is_finished(run_dirs[i]):
                    RunDir(run_dirs[i]).prepare()
                mine.append(i)
            except NotARunFolder as err:
                sent["refused"][i] = str(err)
        if mine:
            from ..rl.batched import train_batch

            train_batch([configs[i] for i in mine], [run_dirs[i] for i in mine], device, lock=False)
        code = EXIT_BUSY if not locks else 0
    except Exception as err:
        line = failure_line(err)
        text = f"{traceback.format_exc()}\n{line}\n"
        notes = [
            record_error(Path(run_dirs[i]), text)
            for i in locks
            if i not in sent["refused"] and not is_finished(run_dirs[i])
        ]
        note = next((n for n in notes if n), None)
        sent["failure"] = {"line": line, "note": note, "stops_sweep": fills_the_disk(err)}
    finally:
        with contextlib.suppress(OSError, ValueError):
            report.send(sent)
        for lock in locks.values():
            lock.release()
    sys.exit(code)


def _batch_outcome(
    run: PlannedRun,
    index: int,
    out: Path,
    exitcode: int | None,
    seconds: float,
    report: dict[str, Any] | None,
) -> Outcome:
    """What became of run ``index`` of a batch's worker (which exits once for all of them)."""
    run_dir = run.run_dir(out)
    if is_finished(run_dir):
        return _finished_outcome(run, run_dir, seconds)
    if report is not None:
        if index in report["busy"]:
            return Outcome(run, "busy", seconds, "another process holds this run's lock")
        if index in report["refused"]:
            return Outcome(run, "failed", seconds, report["refused"][index])
    failure = report["failure"] if report is not None else None
    if failure is not None:
        message = failure["line"] + (f" ({failure['note']})" if failure.get("note") else "")
        return Outcome(run, "failed", seconds, message, stops_sweep=bool(failure["stops_sweep"]))
    return _local_outcome(run, out, exitcode, seconds)


def plan_jobs(
    runs: list[PlannedRun], workers: int = 1, max_batch: int = 8
) -> list[list[PlannedRun]]:
    """The sweep's units of work: one job per SB3 run; batched runs grouped by
    :func:`crop_marl.rl.batched.batch_key` into near-equal batches of at most ``max_batch``,
    split further (largest first) while there are fewer jobs than ``workers``. Jobs come in the
    order of their first run.

    Raises:
        ValueError: ``max_batch`` below 1.
    """
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch!r}")
    singles: list[list[PlannedRun]] = []
    groups: dict[Any, list[PlannedRun]] = {}
    for run in runs:
        if run.config.trainer == "batched":
            from ..rl.batched import batch_key

            groups.setdefault(batch_key(run.config), []).append(run)
        else:
            singles.append([run])
    batches: list[list[PlannedRun]] = []
    for members in groups.values():
        count = -(-len(members) // max_batch)
        batches += [members[i::count] for i in range(count)]  # sizes differ by at most one
    while len(singles) + len(batches) < workers and batches and max(map(len, batches)) > 1:
        largest = max(batches, key=len)
        batches.remove(largest)
        batches += [largest[::2], largest[1::2]]
    order = {id(r): i for i, r in enumerate(runs)}
    for batch in batches:
        batch.sort(key=lambda r: order[id(r)])
    return sorted(singles + batches, key=lambda job: order[id(job[0])])


def _context(start: bool = False) -> Any:
    """The worker context; ``start`` launches the forkserver now (its imports overlap ours)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # imported once in the server; every worker forked from it starts without the seconds-long
        # import; torch._dynamo is imported by every run's first Adam step unless preloaded here
        # (bench keys sweep_seconds.1 and .2)
        ctx.set_forkserver_preload(
            [
                "crop_marl.experiments.sweep",
                "crop_marl.rl.train",
                "crop_marl.rl.batched",
                "torch._dynamo",
            ]
        )
        if start:
            from multiprocessing import forkserver

            forkserver.ensure_running()
        return ctx
    return multiprocessing.get_context("spawn")


def _not_started(run: PlannedRun, cause: Outcome) -> Outcome:
    return Outcome(run, "not started", 0.0, f"{cause.run.key} found the disk full or read-only")


def _finished_outcome(run: PlannedRun, run_dir: Path, seconds: float) -> Outcome:
    try:
        return Outcome(run, "done", seconds, summary=RunDir(run_dir).read_summary())
    except (OSError, ValueError) as err:
        line = fs_error_line(err) if isinstance(err, OSError) else str(err)
        return Outcome(run, "failed", seconds, f"finished, but its summary is unreadable: {line}")


def _local_outcome(
    run: PlannedRun,
    out: Path,
    exitcode: int | None,
    seconds: float,
    report: dict[str, Any] | None = None,
) -> Outcome:
    run_dir = run.run_dir(out)
    if exitcode == 0 and is_finished(run_dir):
        return _finished_outcome(run, run_dir, seconds)
    if exitcode == EXIT_BUSY:
        return Outcome(run, "busy", seconds, "another process holds this run's lock")
    if exitcode == EXIT_FAILED and report is not None:
        message = report["line"] + (f" ({report['note']})" if report.get("note") else "")
        return Outcome(run, "failed", seconds, message, stops_sweep=bool(report["stops_sweep"]))
    error_line = RunDir(run_dir).error_line() if exitcode == EXIT_FAILED else None
    if error_line is not None:
        return Outcome(run, "failed", seconds, error_line)
    if exitcode is not None and exitcode < 0:
        why = f"worker killed by signal {signal.Signals(-exitcode).name}"
        if exitcode == -signal.SIGKILL:
            why += " (out of memory?)"
    else:
        why = f"worker ended with exit status {exitcode} and no {ERROR_FILE}"
    unwritten = record_error(run_dir, why)
    return Outcome(run, "failed", seconds, why + (f" ({unwritten})" if unwritten else ""))


def run_local(
    runs: list[PlannedRun],
    out: Path,
    workers: int,
    on_outcome: Callable[[Outcome | None], None],
    jobs: list[list[PlannedRun]] | None = None,
    device: str = "auto",
) -> None:
    """Run ``runs`` in at most ``workers`` worker processes; report each as it ends.

    ``jobs`` (from :func:`plan_jobs`) groups batched runs, each group trained by one worker on
    ``device``; default: one job per run.
    """
    ctx = _context()
    pending = deque(jobs if jobs is not None else [[r] for r in runs])
    running: dict[Any, tuple[Any, list[PlannedRun], float, Any]] = {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                job = pending.popleft()
                receive, send = ctx.Pipe(duplex=False)
                if job[0].config.trainer == "batched":
                    target: Callable[..., None] = _batch_worker
                    args: tuple[Any, ...] = (
                        [r.config for r in job],
                        [str(r.run_dir(out)) for r in job],
                        device,
                        send,
                    )
                else:
                    target, args = _local_worker, (job[0].config, str(job[0].run_dir(out)), send)
                more = f" (+{len(job) - 1})" if len(job) > 1 else ""
                proc = ctx.Process(target=target, args=args, name=f"crop-marl {job[0].key}{more}")
                proc.start()
                send.close()  # the worker holds its own copy
                running[proc.sentinel] = (proc, job, time.perf_counter(), receive)
            ready = multiprocessing.connection.wait(list(running), timeout=POLL_SECONDS)
            for sentinel in ready:
                proc, job, t0, receive = running.pop(sentinel)
                proc.join()
                report = None
                with contextlib.suppress(EOFError, OSError):
                    if receive.poll():
                        report = receive.recv()
                receive.close()
                seconds = time.perf_counter() - t0
                for index, run in enumerate(job):
                    if run.config.trainer == "batched":
                        outcome = _batch_outcome(run, index, out, proc.exitcode, seconds, report)
                    else:
                        outcome = _local_outcome(run, out, proc.exitcode, seconds, report)
                    on_outcome(outcome)
                    if outcome.stops_sweep:
                        while pending:  # nothing more can be written there: start no more runs
                            for skipped in pending.popleft():
                                on_outcome(_not_started(skipped, outcome))
            on_outcome(None)  # a tick, for the ETA
    finally:
        for proc, _, _, _ in running.values():  # only on an interrupt or an error of the sweep
            proc.terminate()
        for proc, _, _, receive in running.values():
            proc.join(10)
            if proc.is_alive():
                proc.kill()
                proc.join()
            receive.close()


# -- the Ray backend ----------------------------------------------------------------------------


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
            if mine[0].config.trainer == "batched":
                ref = batch_task.remote([r.config for r in mine], device)
            else:
                ref = task.remote(mine[0].config)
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
                            on_outcome(_not_started(run, stopping))
            on_outcome(None)
    finally:
        for ref, (_, locks, _) in in_flight.items():
            ray.cancel(ref, force=True)
            for lock in locks:
                lock.release()
        if started:
            ray.shutdown()


def _ray_outcomes(
    ray: Any, ref: Any, runs: list[PlannedRun], out: Path, seconds: float
) -> list[Outcome]:
    """The outcome of each run of a finished task (one SB3 run, or a batch)."""
    try:
        results = ray.get(ref)
    except Exception as err:  # the task's worker died, the node was lost, ...
        text = f"ray task failed: {type(err).__name__}: {err}"
        outcomes = []
        for run in runs:
            unwritten = record_error(run.run_dir(out), text)
            message = last_line(text) + (f" ({unwritten})" if unwritten else "")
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
    return _finished_outcome(run, run_dir, seconds)


# -- the sweep ----------------------------------------------------------------------------------


def write_resolved_spec(out: Path, resolved: dict[str, Any]) -> Path:
    """``out/spec.json``; a previous one that differs is kept as ``spec.<time>.json``."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "spec.json"
    text = json.dumps(resolved, indent=2, default=str)
    if path.is_file():
        old = path.read_text(encoding="utf-8")
        if old == text:
            return path
        stamp = time.strftime("%Y%m%dT%H%M%S", time.localtime(path.stat().st_mtime))
        os.replace(path, out / f"spec.{stamp}.json")
    write_atomic(path, text)
    return path


def config_mismatch(run: PlannedRun, run_dir: Path) -> str | None:
    """How a finished run's saved config differs from the planned one (None: it does not)."""
    from .sweep_spec import json_roundtrip

    try:
        saved = RunDir(run_dir).read_config()["config"]
    except (OSError, ValueError) as err:
        return f"its config.json cannot be read ({err})"
    from ..rl.train import RunConfig

    planned = json_roundtrip(run.config.to_json())
    saved = {**json_roundtrip(RunConfig().to_json()), **saved}  # fields added since it was saved
    diffs = [
        f"{k} {saved.get(k)!r} (planned {v!r})" for k, v in planned.items() if saved.get(k) != v
    ]
    return ", ".join(diffs) if diffs else None


def run_sweep(
    spec: SweepSpec | str | Path,
    out: str | Path,
    seeds: int | None = None,
    steps_scale: float = 1.0,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    only: Sequence[str] | None = None,
    dry_run: bool = False,
    console: Any = None,
    trainer: str | None = None,
    device: str = "auto",
    max_batch: int = 8,
) -> SweepResult:
    """Run every unfinished run of ``spec`` into ``out``; see the module docstring.

    ``trainer`` (``"sb3"`` or ``"batched"``) overrides every run's; batched runs train on
    ``device`` in batches of at most ``max_batch``.

    Raises:
        SpecError: a bad spec, ``seeds`` or ``steps_scale``.
        ValueError: a bad backend, worker count, ``out``, trainer, device or batch size, or a run
            that the chosen trainer cannot train.
        BackendUnavailable: ``backend="ray"`` without ray installed.
        OSError: ``out`` cannot be written at all (before any run starts).
        KeyboardInterrupt: after stopping the workers (finished runs stay finished).
    """
    from rich.console import Console

    out = check_path(out, "--out")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers!r}")
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch!r}")
    if device not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {device!r}")
    if trainer is not None and trainer not in TRAINERS:
        raise ValueError(f"trainer must be one of {', '.join(TRAINERS)}, got {trainer!r}")
    if backend == "ray" and not dry_run:
        import_ray()  # fail before any work
    elif backend == "local" and not dry_run:
        _context(start=True)  # before our own torch import below, which it then overlaps

    from rich.markup import escape

    from .sweep_spec import load_spec

    console = console or Console(stderr=True, soft_wrap=True)  # whole lines in logs
    spec = spec if not isinstance(spec, (str, Path)) else load_spec(spec)
    all_runs = spec.runs(seeds=seeds, steps_scale=steps_scale)
    if trainer is not None:
        override_trainer(all_runs, trainer)
    runs = select(all_runs, only)
    if not runs:
        raise ValueError(
            f"--only {' '.join(only or [])!r} matches none of the {len(all_runs)} runs "
            f"(patterns match 'experiment/run_name' or 'run_name', e.g. '*radius*' or 'Maze11/*s0')"
        )
    finished = [r for r in runs if is_finished(r.run_dir(out))]
    todo = [r for r in runs if not is_finished(r.run_dir(out))]
    result = SweepResult(out, len(runs), len(finished))
    for r in finished:
        diff = config_mismatch(r, r.run_dir(out))
        if diff:
            result.mismatched.append(f"{r.key}: {diff}")
    workers = workers or default_workers()
    jobs = plan_jobs(todo, workers, max_batch)
    batches = sum(1 for job in jobs if job[0].config.trainer == "batched")
    if not dry_run:  # first, so that an --out that cannot be written is the only line printed
        write_resolved_spec(
            out,
            spec.resolved(all_runs, seeds=seeds, steps_scale=steps_scale, only=list(only or [])),
        )
    console.print(
        f"[bold]sweep {escape(spec.name)}[/] → {escape(str(out))}: {len(runs)} runs, "
        f"{len(finished)} finished, {len(todo)} to run on {backend} backend"
        + (f" ({min(workers, len(jobs))} workers)" if backend == "local" and todo else "")
        + (f", batched runs in {batches} batch(es)" if batches else "")
    )
    if dry_run:
        batched_jobs = [job for job in jobs if job[0].config.trainer == "batched"]
        batch_of = {id(r): n for n, job in enumerate(batched_jobs) for r in job}
        for r in runs:
            state = (
                "finished"
                if r in finished
                else ("unfinished" if r.run_dir(out).exists() else "new")
            )
            where = f"  batch {batch_of[id(r)] + 1}" if id(r) in batch_of else ""
            console.print(
                f"  {escape(r.key)}  {escape(f'[{state}]')}  steps {r.config.steps:,}{where}"
            )
        return result
    if todo:
        _execute(todo, out, workers, backend, address, result, console, jobs, device)
    print_result(result, console)
    return result


def override_trainer(runs: list[PlannedRun], trainer: str) -> None:
    """Set every run's trainer (``--trainer``), checking that it can train each run.

    Raises:
        ValueError: a run the trainer cannot train (naming the run).
    """
    for run in runs:
        run.config.trainer = trainer
        try:
            run.config.check_fields()
        except ValueError as err:
            raise ValueError(f"--trainer {trainer}: {run.key}: {err}") from None


def _execute(
    todo: list[PlannedRun],
    out: Path,
    workers: int,
    backend: str,
    address: str | None,
    result: SweepResult,
    console: Any,
    jobs: list[list[PlannedRun]] | None = None,
    device: str = "auto",
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    t0 = time.perf_counter()
    progress = Progress(
        TextColumn("[bold]runs"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("failed {task.fields[failed]}"),
        TimeElapsedColumn(),
        TextColumn("ETA {task.fields[eta]}"),
        console=console,
    )
    task = progress.add_task(
        "runs", total=result.selected, completed=result.already_done, failed=0, eta="?"
    )

    def on_outcome(outcome: Outcome | None) -> None:
        if outcome is not None:
            result.outcomes.append(outcome)
            if outcome.stops_sweep and result.stopped is None:
                result.stopped = outcome.message
            progress.advance(task)
            progress.console.print(_outcome_line(outcome))
        done_now = len(result.outcomes)
        left = len(todo) - done_now
        eta = "?" if done_now == 0 else _duration((time.perf_counter() - t0) / done_now * left)
        progress.update(task, failed=result.count("failed"), eta=eta if left else "0s")

    with progress:
        try:
            if backend == "local":
                run_local(todo, out, workers, on_outcome, jobs, device)
            else:
                run_ray(todo, out, workers, address, on_outcome, jobs, device)
        except KeyboardInterrupt:
            result.interrupted = True
    if result.interrupted:
        print_result(result, console)
        raise KeyboardInterrupt


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def _outcome_line(o: Outcome) -> str:
    from rich.markup import escape

    key = escape(o.run.key)
    if o.status == "done" and o.summary:
        final = o.summary.get("final", {})
        evals = "  ".join(
            f"{escape(k.split('/')[0])} {v:.1f}"
            for k, v in final.items()
            if k.endswith("/return") and not k.startswith("validation/")
        )
        validation = final.get("validation/return", float("nan"))
        return (
            f"[green]done[/]   {key}  {o.summary.get('steps', 0):,} steps  "
            f"validation {validation:.1f}  {evals}  ({_duration(o.seconds)})"
        )
    colour = "red" if o.status == "failed" else "yellow"
    return f"[{colour}]{o.status}[/] {key}: {escape(o.message)}"


def print_result(result: SweepResult, console: Any) -> None:
    from rich.markup import escape

    done, failed, busy = result.count("done"), result.count("failed"), result.count("busy")
    skipped = result.count("not started")
    finished = result.already_done + done
    head = "interrupted" if result.interrupted else "sweep finished"
    if result.stopped is not None:
        head = "sweep stopped"
    console.print(
        f"[bold]{head}[/]: {finished}/{result.selected} runs finished "
        f"({result.already_done} before, {done} now), {failed} failed, {busy} busy"
        + (f", {skipped} not started" if skipped else "")
    )
    if result.stopped is not None:
        console.print(
            f"  [red]stopped[/]: {escape(result.stopped)}; no more runs were started (free "
            "space or choose another --out, then run the same command)"
        )
    for o in result.outcomes:
        key = escape(o.run.key)
        if o.status == "failed":
            console.print(f"  [red]failed[/] {key}: {escape(o.message)}")
            error = o.run.run_dir(result.out) / ERROR_FILE
            with contextlib.suppress(OSError):
                if error.is_file():
                    console.print(f"         see {escape(str(error))}")
        elif o.status == "busy":
            console.print(
                f"  [yellow]busy[/] {key}: {escape(o.message)}; run the sweep again later"
            )
    if failed:
        console.print("  the same command retries the failed runs (their directories are cleared)")
    if result.interrupted:
        console.print("  the same command resumes; finished runs are kept")
    for line in result.mismatched:
        console.print(
            f"  [yellow]note[/] finished run {escape(line)}; kept as is — a finished run is never "
            "redone (use another --out for the new config)"
        )


# -- the command --------------------------------------------------------------------------------


def cmd_sweep(args: argparse.Namespace) -> int:
    try:
        result = run_sweep(
            args.spec,
            args.out,
            seeds=args.seeds,
            steps_scale=args.steps_scale,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            only=args.only,
            dry_run=args.dry_run,
            trainer=args.trainer,
            device=args.device,
            max_batch=args.max_batch,
        )
    except BackendUnavailable as err:
        print(f"crop-marl sweep: error: {err}", file=sys.stderr)
        return 2
    return result.exit_code


def add_parser(subparsers: Any) -> None:
    """Register ``crop-marl sweep`` (called by :mod:`crop_marl.cli`)."""
    p = subparsers.add_parser(
        "sweep",
        help="run an experiment spec (experiments x methods x seeds), resumable",
        description=(
            "Run every unfinished run of an experiment spec (TOML, see examples/specs/) into "
            "OUT/<experiment>/<run_name>. Finished runs are never redone; interrupt at any time "
            "and rerun the same command to resume; failed runs are retried."
        ),
    )
    p.add_argument(
        "spec",
        help="spec file, or a bundled spec by name: paper, evaluation, benchmark, tiny, …",
    )
    p.add_argument("--out", required=True, help="sweep folder (created)")
    p.add_argument(
        "--seeds", type=positive_int, default=None, help="seeds 0..N-1 instead of the spec's"
    )
    p.add_argument(
        "--steps-scale",
        type=positive_float,
        default=1.0,
        help="multiply every step budget (e.g. 0.05 for a quick check)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help=f"parallel runs (default: one per core, here {default_workers()}); with --backend "
        "ray, the CPUs of the local Ray instance (a cluster brings its own)",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument(
        "--address",
        default=None,
        help="Ray cluster address (with --backend ray; default: a local Ray instance)",
    )
    p.add_argument(
        "--only",
        action="append",
        default=None,
        metavar="PATTERN",
        help="only runs matching this glob on 'experiment/run_name' or 'run_name' "
        "(repeatable), e.g. '*radius*' or 'Maze11/*__s0'",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="list the runs and their state, run nothing"
    )
    p.add_argument(
        "--trainer",
        choices=TRAINERS,
        default=None,
        help="train every run with this trainer (default: each run's, 'sb3' unless the spec says "
        "trainer = 'batched'); batched: many runs per worker process, the same PPO/A2C",
    )
    p.add_argument(
        "--device",
        choices=DEVICES,
        default="auto",
        help=f"where batched runs train (auto: CUDA for batches of {AUTO_CUDA_RUNS}+ runs when "
        "there is a GPU, else the CPU)",
    )
    p.add_argument(
        "--max-batch",
        type=positive_int,
        default=8,
        help="at most this many batched runs in one worker (default 8)",
    )
    p.set_defaults(func=cmd_sweep)


__all__ = [
    "add_parser",
    "plan_jobs",
    "run_sweep",
    "SweepResult",
    "Outcome",
    "RunLock",
    "select",
    "install",
]
