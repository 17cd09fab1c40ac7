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
  killed task left behind is removed by the next task on that node. A run whose node or worker
  process dies fails as ``lost: ...`` (:func:`~crop_marl.experiments.sweep_ray.lost_line`); the
  others go on, and the same command reruns it.

The resolved spec (every run's full config) is written to ``DIR/spec.json``; a previous one that
differs is kept as ``DIR/spec.<time>.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..argtypes import positive_float, positive_int
from ..rl.choices import AUTO_CUDA_RUNS, DETERMINISTIC, DEVICES, TRAINERS
from ..rl.rundir import (
    RunDir,
    check_path,
    is_finished,
    write_atomic,
)
from .sweep_jobs import (
    BACKENDS,
    ERROR_FILE,
    BackendUnavailable,
    Outcome,
    SweepResult,
    default_workers,
    plan_jobs,
    select,
)
from .sweep_local import context, run_local
from .sweep_ray import import_ray, run_ray

if TYPE_CHECKING:  # the CLI imports this module for every command: keep torch out of it
    from .sweep_spec import PlannedRun, SweepSpec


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


def saved_steps(run_dir: Path) -> int | None:
    """The step budget a finished run's config.json holds (None when it cannot be read)."""
    try:
        value = RunDir(run_dir).read_config()["config"].get("steps")
    except (OSError, ValueError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def config_mismatch(run: PlannedRun, run_dir: Path) -> str | None:
    """How a finished run's saved config differs from the planned one (None: it does not)."""
    from .sweep_spec import json_roundtrip

    try:
        saved = RunDir(run_dir).read_config()["config"]
    except (OSError, ValueError) as err:
        return f"its {RunDir.CONFIG} cannot be read ({err})"
    from ..rl.config import RunConfig, absolute_env

    planned = json_roundtrip(run.config.to_json())
    saved = {**json_roundtrip(RunConfig().to_json()), **saved}  # fields added since it was saved
    saved["env"] = absolute_env(
        saved["env"]
    )  # a relative layout path, saved before runs resolved it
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
    deterministic: str | None = None,
) -> SweepResult:
    """Run every unfinished run of ``spec`` into ``out``; see the module docstring.

    ``trainer`` (``"sb3"`` or ``"batched"``) overrides every run's; batched runs train on
    ``device`` in batches of at most ``max_batch``. ``deterministic`` (``"off"`` or
    ``"portable"``) overrides every run's numerics (:mod:`crop_marl.rl.determinism`).

    Raises:
        SpecError: a bad spec, ``seeds`` or ``steps_scale``.
        ValueError: a bad backend, worker count, ``out``, trainer, device, batch size or
            ``deterministic``, or a run that the chosen trainer cannot train.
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
    if deterministic is not None and deterministic not in DETERMINISTIC:
        raise ValueError(
            f"deterministic must be one of {', '.join(DETERMINISTIC)}, got {deterministic!r}"
        )
    if backend == "ray" and not dry_run:
        import_ray()  # fail before any work
    elif backend == "local" and not dry_run:
        context(start=True)  # before our own torch import below, which it then overlaps

    from rich.markup import escape

    from .sweep_spec import load_spec

    console = console or Console(stderr=True, soft_wrap=True)  # whole lines in logs
    spec = spec if not isinstance(spec, (str, Path)) else load_spec(spec)
    all_runs = spec.runs(seeds=seeds, steps_scale=steps_scale)
    for field, value in (("deterministic", deterministic), ("trainer", trainer)):
        if value is not None:
            override_field(all_runs, field, value)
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
            spec.resolved(
                all_runs,
                seeds=seeds,
                steps_scale=steps_scale,
                only=list(only or []),
                deterministic=deterministic,
            ),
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
            steps = f"steps {r.config.steps:,}"
            if r in finished:  # what its folder holds, which may not be what the spec plans
                saved = saved_steps(r.run_dir(out))
                if saved != r.config.steps:
                    held = "?" if saved is None else f"{saved:,}"
                    steps = f"steps {held} (planned {r.config.steps:,})"
            console.print(f"  {escape(r.key)}  {escape(f'[{state}]')}  {steps}{where}")
        print_mismatches(result, console)
        return result
    if todo:
        _execute(todo, out, workers, backend, address, result, console, jobs, device)
    print_result(result, console)
    return result


def override_field(runs: list[PlannedRun], field: str, value: str) -> None:
    """Set one config field of every run (``--trainer``, ``--deterministic``), checking each run
    as it then is (the trainer must be able to train it; a portable run needs one thread).

    Raises:
        ValueError: a run the new value does not fit (naming the option and the run).
    """
    for run in runs:
        setattr(run.config, field, value)
        try:
            run.config.check_fields()
        except ValueError as err:
            raise ValueError(f"--{field} {value}: {run.key}: {err}") from None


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
    print_mismatches(result, console)


def print_mismatches(result: SweepResult, console: Any) -> None:
    """One note per finished run whose saved config differs from the planned one."""
    from rich.markup import escape

    for line in result.mismatched:
        console.print(
            f"  [yellow]note[/] finished run {escape(line)}; kept as is — a finished run is never "
            "redone (use another --out for the new config)"
        )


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
            deterministic=args.deterministic,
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
    p.add_argument(
        "--deterministic",
        choices=DETERMINISTIC,
        default=None,
        help="every run's numerics instead of the spec's: 'portable' (the same bits on any "
        "x86-64 CPU) or 'off' (this machine's fastest kernels; e.g. paper.toml in about a third "
        "of the CPU time, other bits than its committed digests)",
    )
    p.set_defaults(func=cmd_sweep)


__all__ = ["add_parser", "cmd_sweep", "print_result", "run_sweep"]
