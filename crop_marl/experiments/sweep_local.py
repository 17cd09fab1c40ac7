"""The local backend of a sweep: worker processes from a forkserver, one run or one batch each,
at most ``--workers`` at a time; a worker exits with the sweep and holds its run's lock.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..rl.rundir import (
    NotARunFolder,
    RunDir,
    RunLock,
    fills_the_disk,
    is_finished,
)
from .sweep_jobs import (
    ERROR_FILE,
    EXIT_BUSY,
    EXIT_FAILED,
    EXIT_ORPHANED,
    POLL_SECONDS,
    Outcome,
    failure_line,
    finished_outcome,
    not_started,
    record_error,
)

if TYPE_CHECKING:  # the CLI imports this module for every command: keep torch out of it
    from ..rl.config import RunConfig
    from .sweep_spec import PlannedRun


def _exit_with_parent() -> None:
    """End this worker the moment the process that started it dies (e.g. SIGKILLed)."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.sentinel is None:
        return

    def watch() -> None:
        multiprocessing.connection.wait([parent.sentinel])
        os._exit(EXIT_ORPHANED)

    threading.Thread(target=watch, name="crop-marl-parent-watch", daemon=True).start()


def _pin_if_portable(configs: list[RunConfig]) -> None:
    """A portable run's worker sets the pinned environment before its first torch kernel (the
    forkserver imports torch but runs none, so the pins still take; the trainer checks)."""
    from ..rl.determinism import pin_environment, wants_portable

    if wants_portable(configs):
        pin_environment()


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
        _pin_if_portable([config])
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
        _pin_if_portable(configs)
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
        return finished_outcome(run, run_dir, seconds)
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


def context(start: bool = False) -> Any:
    """The worker context; ``start`` launches the forkserver now (its imports overlap ours)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # imported once in the server; every worker forked from it starts without the seconds-long
        # import; torch._dynamo is imported by every run's first Adam step unless preloaded here
        # (bench keys sweep_seconds.1 and .2); numba's compiler is set up once (fused_preload)
        ctx.set_forkserver_preload(
            [
                "crop_marl.experiments.sweep",
                "crop_marl.rl.train",
                "crop_marl.rl.batched",
                "crop_marl.rl.fused_preload",
                "torch._dynamo",
            ]
        )
        if start:
            from multiprocessing import forkserver

            forkserver.ensure_running()
        return ctx
    return multiprocessing.get_context("spawn")


def _local_outcome(
    run: PlannedRun,
    out: Path,
    exitcode: int | None,
    seconds: float,
    report: dict[str, Any] | None = None,
) -> Outcome:
    run_dir = run.run_dir(out)
    if exitcode == 0 and is_finished(run_dir):
        return finished_outcome(run, run_dir, seconds)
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
    ctx = context()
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
                                on_outcome(not_started(skipped, outcome))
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
