"""What a sweep runs and what came of each run: outcomes, the exit codes, run selection, lock
paths, error records, and the plan of jobs (single runs and batches) for the workers.
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..rl.rundir import (
    RunDir,
    fs_error_line,
)

if TYPE_CHECKING:  # the CLI imports this module for every command: keep torch out of it
    from .sweep_spec import PlannedRun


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


def plan_jobs(
    runs: list[PlannedRun], workers: int = 1, max_batch: int = 8
) -> list[list[PlannedRun]]:
    """The sweep's units of work: one job per SB3 run; batched runs grouped by
    :func:`crop_marl.rl.batched.batch_key` into near-equal batches of at most ``max_batch``,
    split further (largest first) while there are fewer jobs than ``workers``. Jobs come longest
    first (:func:`job_order`), so that the workers run out of work at about the same time.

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
    # equal estimates keep the order of their first runs
    return sorted(singles + batches, key=lambda job: (*job_order(job), order[id(job[0])]))


def job_order(job: list[PlannedRun]) -> tuple[bool, int]:
    """The sort key that puts longer jobs first (greedy longest-first scheduling): a job's
    step budgets summed, the estimate of its cost; a job with a run that may stop early (a
    ``stop`` return) goes after every job that cannot, its cost being unknown and, for the
    holey grids' early stop, usually a fraction of its budget."""
    may_stop = any(r.config.stop is not None for r in job)
    return may_stop, -sum(r.config.steps for r in job)


def not_started(run: PlannedRun, cause: Outcome) -> Outcome:
    return Outcome(run, "not started", 0.0, f"{cause.run.key} found the disk full or read-only")


def finished_outcome(run: PlannedRun, run_dir: Path, seconds: float) -> Outcome:
    try:
        return Outcome(run, "done", seconds, summary=RunDir(run_dir).read_summary())
    except (OSError, ValueError) as err:
        line = fs_error_line(err) if isinstance(err, OSError) else str(err)
        return Outcome(run, "failed", seconds, f"finished, but its summary is unreadable: {line}")
