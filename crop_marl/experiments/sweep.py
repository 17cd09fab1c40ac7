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


def _context(start: bool = False) -> Any:
    """The worker context; ``start`` launches the forkserver now (its imports overlap ours)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # imported once in the server; every worker forked from it starts without the seconds-long
        # import; torch._dynamo is imported by every run's first Adam step unless preloaded here
        # (bench keys sweep_seconds.1 and .2)
        ctx.set_forkserver_preload(
            ["crop_marl.experiments.sweep", "crop_marl.rl.train", "torch._dynamo"]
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
    runs: list[PlannedRun], out: Path, workers: int, on_outcome: Callable[[Outcome | None], None]
) -> None:
    """Run ``runs`` in at most ``workers`` worker processes; report each as it ends."""
    ctx = _context()
    pending = deque(runs)
    running: dict[Any, tuple[Any, PlannedRun, float, Any]] = {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                run = pending.popleft()
                receive, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(
                    target=_local_worker,
                    args=(run.config, str(run.run_dir(out)), send),
                    name=f"crop-marl {run.key}",
                )
                proc.start()
                send.close()  # the worker holds its own copy
                running[proc.sentinel] = (proc, run, time.perf_counter(), receive)
            ready = multiprocessing.connection.wait(list(running), timeout=POLL_SECONDS)
            for sentinel in ready:
                proc, run, t0, receive = running.pop(sentinel)
                proc.join()
                report = None
                with contextlib.suppress(EOFError, OSError):
                    if receive.poll():
                        report = receive.recv()
                receive.close()
                outcome = _local_outcome(run, out, proc.exitcode, time.perf_counter() - t0, report)
                on_outcome(outcome)
                if outcome.stops_sweep:
                    while pending:  # nothing more can be written there: start no more runs
                        on_outcome(_not_started(pending.popleft(), outcome))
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
) -> None:
    """Run ``runs`` as Ray tasks (one CPU each); report each as it ends.

    Connects to ``address`` when given (``"auto"``, ``"ray://host:10001"``...), else starts a
    local instance with ``workers`` CPUs; an instance this call started is shut down at the end.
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
    in_flight: dict[Any, tuple[PlannedRun, RunLock, float]] = {}
    try:
        for run in runs:
            lock = RunLock(lock_path(out, run))
            try:
                acquired = lock.acquire()
            except OSError as err:
                on_outcome(Outcome(run, "failed", 0.0, fs_error_line(err)))
                continue
            if not acquired:
                on_outcome(Outcome(run, "busy", 0.0, "another process holds this run's lock"))
                continue
            in_flight[task.remote(run.config)] = (run, lock, time.perf_counter())
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=POLL_SECONDS)
            for ref in ready:
                run, lock, t0 = in_flight.pop(ref)
                try:
                    outcome = _ray_outcome(ray, ref, run, out, time.perf_counter() - t0)
                finally:
                    lock.release()
                on_outcome(outcome)
                if outcome.stops_sweep:  # nothing more can be written there
                    for other, (skipped, other_lock, _) in list(in_flight.items()):
                        ray.cancel(other, force=True)
                        other_lock.release()
                        del in_flight[other]
                        on_outcome(_not_started(skipped, outcome))
            on_outcome(None)
    finally:
        for ref, (_, lock, _) in in_flight.items():
            ray.cancel(ref, force=True)
            lock.release()
        if started:
            ray.shutdown()


def _ray_outcome(ray: Any, ref: Any, run: PlannedRun, out: Path, seconds: float) -> Outcome:
    run_dir = run.run_dir(out)
    try:
        result = ray.get(ref)
    except Exception as err:  # the task's worker died, the node was lost, ...
        text = f"ray task failed: {type(err).__name__}: {err}"
        unwritten = record_error(run_dir, text)
        message = last_line(text) + (f" ({unwritten})" if unwritten else "")
        return Outcome(run, "failed", seconds, message)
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
    planned = json_roundtrip(run.config.to_json())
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
) -> SweepResult:
    """Run every unfinished run of ``spec`` into ``out``; see the module docstring.

    Raises:
        SpecError: a bad spec, ``seeds`` or ``steps_scale``.
        ValueError: a bad backend, worker count or ``out``.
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
    if backend == "ray" and not dry_run:
        import_ray()  # fail before any work
    elif backend == "local" and not dry_run:
        _context(start=True)  # before our own torch import below, which it then overlaps

    from rich.markup import escape

    from .sweep_spec import load_spec

    console = console or Console(stderr=True, soft_wrap=True)  # whole lines in logs
    spec = spec if not isinstance(spec, (str, Path)) else load_spec(spec)
    all_runs = spec.runs(seeds=seeds, steps_scale=steps_scale)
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
    if not dry_run:  # first, so that an --out that cannot be written is the only line printed
        write_resolved_spec(
            out,
            spec.resolved(all_runs, seeds=seeds, steps_scale=steps_scale, only=list(only or [])),
        )
    console.print(
        f"[bold]sweep {escape(spec.name)}[/] → {escape(str(out))}: {len(runs)} runs, "
        f"{len(finished)} finished, {len(todo)} to run on {backend} backend"
        + (f" ({min(workers, len(todo))} workers)" if backend == "local" and todo else "")
    )
    if dry_run:
        for r in runs:
            state = (
                "finished"
                if r in finished
                else ("unfinished" if r.run_dir(out).exists() else "new")
            )
            console.print(f"  {escape(r.key)}  {escape(f'[{state}]')}  steps {r.config.steps:,}")
        return result
    if todo:
        _execute(todo, out, workers, backend, address, result, console)
    print_result(result, console)
    return result


def _execute(
    todo: list[PlannedRun],
    out: Path,
    workers: int,
    backend: str,
    address: str | None,
    result: SweepResult,
    console: Any,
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
                run_local(todo, out, workers, on_outcome)
            else:
                run_ray(todo, out, workers, address, on_outcome)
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
    p.set_defaults(func=cmd_sweep)


__all__ = ["add_parser", "run_sweep", "SweepResult", "Outcome", "RunLock", "select", "install"]
