"""``crop-marl bench``: how fast the envs, the vector envs, training, evaluation and sweeps run.

Everything is measured in one process, side by side, so the *ratios* can be trusted on a machine
that other jobs share: every figure is the median of ``reps`` samples taken in interleaved rounds
(round 1 of every configuration, then round 2, …), and rates are counted against this process's
CPU time (``time.process_time``), which other processes do not inflate. Only the sweep scaling,
which is about parallelism, uses wall time.

Keys of the JSON (stable; every rate in steps per second, CPU time):

- ``env.{parallel,aec,gym}.{HoleyGrid,Maze11,Mazes11}.{full,radius,action,object,rad}``: one env,
  random actions, resets included.
- ``env.parallel.HoleyGrid_4a.radius`` (env steps/s) and
  ``agent_steps.parallel.HoleyGrid_4a.radius`` (agent-steps/s: living agents summed over steps).
- ``obs_us.{full,radius,action,object,rad}``: µs per call of each observation function on a
  HoleyGrid full observation, agent cell given (as the envs call it).
- ``vec.supersuit_path``, ``vec.native``, ``vec.dummy_gym``: slot-steps/s of
  :func:`crop_marl.rl.vec.make_vec_env` (4 copies of HoleyGrid, Full) with each backend, and of
  SB3's ``DummyVecEnv`` over 4 Gymnasium views (with ``VecMonitor``).
- ``train.ceiling.{obs}``, ``train.supersuit.{obs}``, ``train.native.{obs}``: PPO (SB3 defaults,
  MlpPolicy, 4 envs, 1 torch thread) timesteps/s on HoleyGrid, the ceiling being the same PPO on
  a do-nothing env with the same observation space in a ``DummyVecEnv``.
- ``train_ratio_to_ceiling.{obs}``: native backend / ceiling;
  ``train_ratio_to_ceiling_supersuit.{obs}``: the supersuit backend (the default) / ceiling.
- ``train_rollout_ratio.{native,supersuit}.{obs}``: the same ratio charging the env only with the
  difference of the rollout phases (the update phase is identical work in both runs, so its
  difference is the machine's noise): a steadier estimate on a shared machine.
- ``train_profile.obs_to_float_us``, ``train_profile.policy_forward_us``,
  ``train_profile.env_step_us.{ceiling,supersuit,native}``: one PPO rollout step in its parts
  (HoleyGrid Full, 4 envs): int8 → float tensor, the policy's forward pass (sampling included)
  and a step of each vector env (the ceiling's do-nothing DummyVecEnv, each backend).
- ``train_batched_speedup``, ``train_batched_speedup_32`` (and ``_1``): timesteps/s of the
  batched trainer (:mod:`crop_marl.rl.batched`) training 8 (32, 1) runs at once over SB3's PPO
  with the native vec env and fast_torch (what ``crop-marl train --vec native`` runs), the same
  PPO settings and budget per run, HoleyGrid Radius, taken within interleaved rounds;
  ``train_batched.steps_per_second.{sb3,1,8,32}`` the rates (the batched ones summed over the
  runs), ``train_batched.update_share.{1,8,32}`` the share of the batched trainer's CPU time in
  updates (the rest: rollouts), ``train_batched.update_ms_per_minibatch.{1,8,32}`` one minibatch
  step of all the runs; ``train_batched.mappo_time_ratio``: CPU time of a batch of 8 MAPPO runs
  (``critic = "state"``) over that of the 8 shared-parameter PPO runs of the same round;
  ``train_batched.wall_seconds.{8,sb3}`` and
  ``train_batched.wall_steps_per_second.{8,sb3}``: one fixed workload end to end in wall-clock
  seconds (8 runs of the same budget, envs and models built and trained; the batched trainer in
  one batch, SB3 one run after another), to compare with stacks that compile first.
- ``eval_share.Mazes7``: share of a short :func:`crop_marl.rl.train.train` run's wall time spent in
  evaluation (Radius, 100 stochastic episodes on Mazes7 and Maze7 every 8192 steps);
  ``eval_share.Mazes7_projected_200k``: the same costs projected to the protocol's 200k budget.
  ``eval_alone_seconds.Mazes7.8``, ``eval_joint_seconds.Mazes7.8``: CPU seconds of one evaluation
  point of 8 runs (Mazes7 and Maze7, 100 sampled episodes each), every evaluation played alone
  and all played together (:mod:`crop_marl.rl.joint_eval`); ``eval_joint_speedup.Mazes7.8``
  their ratio.
- ``sweep_scaling``: time(1 worker) / time(2 workers) for the same small set of identical runs;
  ``sweep_seconds.1``, ``sweep_seconds.2``: the wall times.
- ``numerics.bmm_us.{native,aten_default,mkl_compatible,portable}``,
  ``numerics.train_batched.steps_per_second.{native,portable}``, ``numerics.portable_time_ratio``:
  what ``deterministic = "portable"`` costs, each setting in a process of its own
  (:mod:`crop_marl.experiments.bench_numerics`).

``meta`` says which mode, machine, load and versions; ``targets`` compares figures with the
project's performance targets.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from ..rl.choices import VEC_BACKENDS as BACKENDS
from .bench_envs import bench_envs, bench_obs, bench_vec
from .bench_keys import (
    AGENT_STEPS_KEY,
    BATCHED_OBS,
    BATCHED_RUNS,
    ENVS,
    EVAL_ALONE_SECONDS_KEY,
    EVAL_ENV,
    EVAL_JOINT_KEY,
    EVAL_JOINT_RUNS,
    EVAL_JOINT_SECONDS_KEY,
    EVAL_PROJECTED_KEY,
    EVAL_SECONDS_KEY,
    EVAL_SHARE_KEY,
    FAST,
    FORWARD_KEY,
    FULL,
    MAPPO_RATIO_KEY,
    MULTI_ENV,
    MULTI_KEY,
    OBS,
    OBS_TO_FLOAT_KEY,
    QUICK,
    TARGETS,
    VEC_COPIES,
    VIEWS,
    WALL_RUNS,
    Budget,
    batched_key,
    batched_speedup_key,
    env_key,
    numerics_key,
    obs_key,
    ratio_key,
    rollout_ratio_key,
    step_us_key,
    train_key,
    vec_key,
)
from .bench_numerics import SETTINGS as NUMERICS
from .bench_numerics import TRAINED, bench_numerics
from .bench_training import bench_batched, bench_eval, bench_sweep, bench_train

SECTIONS: dict[str, Callable[[Budget], dict[str, float]]] = {
    "env": bench_envs,
    "obs": bench_obs,
    "vec": bench_vec,
    "train": bench_train,
    "batched": bench_batched,
    "eval": bench_eval,
    "sweep": bench_sweep,
    "numerics": bench_numerics,
}


def _meta(budget: Budget) -> dict[str, Any]:
    from ..rl.run_record import cpu_model, versions

    return {
        "mode": budget.mode,
        "budget": dict(budget.__dict__),
        "cpu": cpu_model(),
        "timer": "process_time (CPU seconds of this process); sweep: wall time",
        "statistic": (
            f"median of {budget.reps} interleaved samples ({budget.train_reps} paired rounds "
            "for training)"
        ),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "load_average_start": list(os.getloadavg()),
        "versions": versions(),
    }


def run_bench(
    quick: bool, sections: list[str] | None = None, log: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring for the keys).

    Args:
        quick: the CI mode (about a minute) instead of the full one (several minutes).
        sections: a subset of ``SECTIONS`` (default: all).
        log: called with a line as each section starts.
    """
    budget = QUICK if quick else FULL
    chosen = list(SECTIONS) if sections is None else sections
    unknown = set(chosen) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown bench sections {sorted(unknown)}; known: {list(SECTIONS)}")
    result: dict[str, Any] = {"meta": _meta(budget)}
    t0 = time.perf_counter()
    for name in chosen:
        if log:
            log(f"bench: {name} …")
        s0 = time.perf_counter()
        result.update(SECTIONS[name](budget))
        result["meta"][f"seconds.{name}"] = round(time.perf_counter() - s0, 2)
    result["meta"]["seconds"] = round(time.perf_counter() - t0, 2)
    result["meta"]["load_average_end"] = list(os.getloadavg())
    result["targets"] = {
        key: {
            "what": what,
            "direction": op,
            "target": bound,
            "value": result[key],
            "met": result[key] >= bound if op == ">=" else result[key] <= bound,
        }
        for key, (what, op, bound) in TARGETS.items()
        if key in result
    }
    return result


def _rate(value: float) -> str:
    return f"{value / 1e3:,.1f}k" if value >= 1e3 else f"{value:,.0f}"


def _figure(value: float) -> str:
    """A target's figure: a rate in thousands, a smaller one (a speed-up) with two decimals."""
    return _rate(value) if value >= 1e3 else f"{value:.2f}"


@dataclass(frozen=True)
class TableData:
    """One table of the bench's output: what :func:`print_tables` draws (columns after the first
    right-aligned when ``numbers``)."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    caption: str = ""
    numbers: bool = True


def report_items(result: dict[str, Any]) -> list[TableData | str]:
    """The tables and one-line figures of a bench result, in print order, as plain data.

    Only the sections present in ``result`` appear (``--only`` runs some).
    """
    items: list[TableData | str] = []
    meta = result["meta"]
    if any(k.startswith("env.") for k in result):
        rows = [
            [f"{view} {env}", *(_rate(result[env_key(view, env, o)]) for o in OBS)]
            for view in VIEWS
            for env in ENVS
        ]
        multi = f"{_rate(result[MULTI_KEY])} ({_rate(result[AGENT_STEPS_KEY])} agent-steps)"
        rows.append([f"parallel {MULTI_ENV}", *(multi if o == "radius" else "" for o in OBS)])
        if obs_key("full") in result:
            rows.append(["obs function (µs/call)", *(f"{result[obs_key(o)]:.2f}" for o in OBS)])
        items.append(TableData("one env, random actions (steps/s)", ["view / env", *OBS], rows))
    elif obs_key("full") in result:
        items.append("obs µs/call: " + ", ".join(f"{o} {result[obs_key(o)]:.2f}" for o in OBS))
    dummy = vec_key("dummy_gym")
    if dummy in result:
        rows = [
            [key[len("vec.") :], _rate(value), f"{value / result[dummy]:.2f}"]
            for key, value in result.items()
            if key.startswith("vec.")
        ]
        title = f"vector env, {VEC_COPIES} copies of HoleyGrid Full (slot-steps/s)"
        items.append(TableData(title, ["path", "steps/s", "× dummy_gym"], rows))
    if train_key("ceiling", "full") in result:
        short = {"supersuit": "ss", "native": "native"}
        columns = ["obs", "ceiling", *BACKENDS, *(f"{short[b]} ratio" for b in BACKENDS)]
        columns += [*(f"{short[b]} rollout ratio" for b in BACKENDS), "native+fast_torch ratio"]
        rows = [
            [
                obs,
                *(f"{result[train_key(n, obs)]:,.0f}" for n in ("ceiling", *BACKENDS)),
                *(f"{result[ratio_key(b, obs)]:.3f}" for b in BACKENDS),
                *(f"{result[rollout_ratio_key(b, obs)]:.3f}" for b in BACKENDS),
                f"{result[ratio_key(FAST, obs)]:.3f}",
            ]
            for obs in OBS
        ]
        caption = (
            "ratio: whole learn(); rollout ratio: only the rollout phases' difference charged to "
            "the env (ss = supersuit); native+fast_torch: crop-marl's training path (fused Adam, "
            "no distribution checks) against the same SB3-default ceiling"
        )
        title = "PPO on HoleyGrid (timesteps/s) and ratios to the do-nothing ceiling"
        items.append(TableData(title, columns, rows, caption))
        steps = ", ".join(f"{n} {result[step_us_key(n)]:.1f}" for n in ("ceiling", *BACKENDS))
        items.append(
            "one PPO rollout step, in µs (HoleyGrid Full, 4 envs): "
            f"obs→float {result[OBS_TO_FLOAT_KEY]:.1f}, "
            f"policy forward {result[FORWARD_KEY]:.1f}, vec env step: {steps}"
        )
    if batched_speedup_key(8) in result:
        rows = [["SB3 native+fast_torch", _rate(result[batched_key("steps_per_second", "sb3")])]]
        rows[0] += ["1", "", ""]
        rows += [
            [
                f"batched, {n} run{'s' if n > 1 else ''}",
                _rate(result[batched_key("steps_per_second", n)]),
                f"{result[batched_speedup_key(n)]:.2f}",
                f"{result[batched_key('update_share', n)]:.0%}",
                f"{result[batched_key('update_ms_per_minibatch', n)]:.2f}",
            ]
            for n in BATCHED_RUNS
        ]
        caption = "× SB3: the median over rounds of the ratio within each round"
        if MAPPO_RATIO_KEY in result:
            mappo = _rate(result[batched_key("steps_per_second", "mappo")])
            rows.append(["batched MAPPO, 8 runs", mappo, "", "", ""])
            caption += (
                f"; MAPPO (critic state) takes {result[MAPPO_RATIO_KEY]:.2f}x the time of the "
                "8 PPO runs"
            )
        title = f"batched trainer, PPO on HoleyGrid {BATCHED_OBS} (timesteps/s, summed over runs)"
        columns = ["trainer", "steps/s", "× SB3", "in updates", "ms a minibatch step"]
        items.append(TableData(title, columns, rows, caption))
    if batched_key("wall_seconds", WALL_RUNS) in result:
        steps = meta.get("budget", {}).get("train_steps")
        each = f"{steps:,} steps" if steps else "the budget"
        wall = {w: result[batched_key("wall_seconds", w)] for w in (WALL_RUNS, "sb3")}
        rate = {w: _rate(result[batched_key("wall_steps_per_second", w)]) for w in wall}
        items.append(
            f"wall clock, {WALL_RUNS} runs × {each} built and trained: "
            f"batched {wall[WALL_RUNS]:.1f} s ({rate[WALL_RUNS]} steps/s), "
            f"SB3 one run after another {wall['sb3']:.1f} s ({rate['sb3']} steps/s)"
        )
    if EVAL_SHARE_KEY in result:
        items.append(
            f"evaluation share of a {meta['budget']['eval_steps']:,}-step {EVAL_ENV} run: "
            f"{result[EVAL_SHARE_KEY]:.1%} ({result[EVAL_SECONDS_KEY]:.2f} s an evaluation; "
            f"projected to 200k steps: {result[EVAL_PROJECTED_KEY]:.1%})"
        )
    if EVAL_JOINT_KEY in result:
        items.append(
            f"one evaluation point of {EVAL_JOINT_RUNS} runs: played alone "
            f"{result[EVAL_ALONE_SECONDS_KEY]:.2f} s, together "
            f"{result[EVAL_JOINT_SECONDS_KEY]:.2f} s → {result[EVAL_JOINT_KEY]:.2f}×"
        )
    if "sweep_scaling" in result:
        items.append(
            f"sweep: {meta['budget']['sweep_runs']} runs, mean of "
            f"{meta['budget']['sweep_rounds']} round(s): "
            f"1 worker {result['sweep_seconds.1']:.1f} s, "
            f"2 workers {result['sweep_seconds.2']:.1f} s → scaling {result['sweep_scaling']:.2f}×"
        )
    if numerics_key("portable_time_ratio") in result:
        native = result[numerics_key("bmm_us", "native")]
        rows = [
            [
                setting,
                f"{result[numerics_key('bmm_us', setting)]:.0f}",
                f"{result[numerics_key('bmm_us', setting)] / native:.2f}",
                _rate(result[numerics_key("train_batched.steps_per_second", setting)])
                if setting in TRAINED
                else "",
            ]
            for setting in NUMERICS
        ]
        caption = (
            f"portable batch / native batch (CPU time): "
            f"{result[numerics_key('portable_time_ratio')]:.2f}x; each setting in its own process"
        )
        title = "numerics: one update-shaped product and the batched trainer, 8 runs"
        columns = ["setting", "product µs", "× native", "batched steps/s"]
        items.append(TableData(title, columns, rows, caption))
    if result.get("targets"):
        rows = []
        for target in result["targets"].values():
            # a ratio target with three decimals, a count as a rate (12.47 must not read "12")
            fmt = (lambda v: f"{v:.3f}") if target["target"] < 10 else _figure
            needed = {">=": "≥ ", "<=": "≤ "}[target["direction"]] + fmt(target["target"])
            met = "[green]yes[/]" if target["met"] else "[red]no[/]"
            rows.append([target["what"], fmt(target["value"]), needed, met])
        items.append(
            TableData("targets", ["target", "figure", "needed", "met"], rows, numbers=False)
        )
    return items


def print_tables(result: dict[str, Any], console: Any = None) -> None:
    """Draw :func:`report_items` of ``result`` with rich, under a line on how it was measured."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    meta = result["meta"]
    console.print(
        f"[bold]crop-marl bench[/] ({meta['mode']} mode, {meta['statistic']}, CPU-time rates; "
        f"{meta['cpu_count']} CPUs, load {meta['load_average_start'][0]:.2f} → "
        f"{meta.get('load_average_end', [math.nan])[0]:.2f}, {meta.get('seconds', 0):.0f} s)"
    )
    for item in report_items(result):
        if isinstance(item, str):
            console.print(item)
            continue
        table = Table(title=item.title, caption=item.caption or None)
        for k, column in enumerate(item.columns):
            table.add_column(column, justify="right" if item.numbers and k else "left")
        for row in item.rows:
            table.add_row(*row)
        console.print(table)


def cmd_bench(args: argparse.Namespace) -> int:
    result = run_bench(args.quick, args.only, log=lambda line: print(line, file=sys.stderr))
    print_tables(result)
    if args.json:
        Path(args.json).write_text(
            json.dumps(result, indent=2, sort_keys=True) + "\n", encoding="utf-8"
        )
        print(f"wrote {args.json}")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``crop-marl bench`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "bench", help="measure env, vector-env, training, eval and sweep speed"
    )
    p.add_argument("--quick", action="store_true", help="the CI mode: about a minute")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument(
        "--only",
        action="append",
        choices=list(SECTIONS),
        default=None,
        help="run only this section (repeatable)",
    )
    p.set_defaults(func=cmd_bench)


__all__ = [
    "FULL",
    "QUICK",
    "SECTIONS",
    "TARGETS",
    "TableData",
    "add_parser",
    "env_key",
    "print_tables",
    "report_items",
    "run_bench",
]
