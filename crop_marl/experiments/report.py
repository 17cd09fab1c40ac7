"""Reproduction reports: learning curves, action heatmaps, tables and the paper's claims.

``crop-marl report DIR [--out REPORTDIR]`` reads only the run directories under ``DIR`` (a sweep's
``DIR/<experiment>/<run>``, or runs directly in ``DIR``) and writes into REPORTDIR (default
``DIR/report``):

- ``curves_<experiment>.png`` — Validation Return and the Evaluation Return on each evaluating env
  against steps, one line per method: the mean over seeds with a 95% t-interval band (the paper's
  Figures 3 and 5).
- ``heatmaps_<experiment>.png`` — the greedy action in every free cell of the experiment's first
  evaluating env, Full Observation vs Radius, first finished seed of each (the paper's Figure 4);
  ``--heatmap RUN_DIR ...`` draws the given runs instead, on their training and evaluating envs.
- ``report.md`` — the claims C1-C8 (:mod:`crop_marl.experiments.claims`), a table per experiment,
  the methods' observation parameters, and IQM statistics when ``rliable`` is installed.

A run that cannot be read (a corrupt config.json, metrics.csv or model.zip) is left out and named
with the reason in the report's notes; the report goes on with the others. Models for heatmaps
are loaded without unpickling (:meth:`crop_marl.rl.rundir.RunDir.load_model`); ``--trust-pickle``
uses SB3's loader, which runs any code a crafted model.zip holds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from .. import __version__
from ..env.registry import get_spec
from .claims import ALL_METHODS, ClaimResult, check_all
from .reference import Comparison, authors_curves, compare_final, curve_gap
from .results import (
    VALIDATION,
    RunData,
    clopper_pearson,
    group,
    held_curves,
    load_run,
    load_runs,
    mean_ci,
    median_steps,
    ret,
    step_grid,
)

METHOD_STYLE: dict[str, tuple[str, str]] = {
    "full-ppo": ("FO (PPO)", "#d62728"),
    "radius-ppo": ("Radius CROP", "#1f4e99"),
    "action-ppo": ("Action CROP", "#5fb4f0"),
    "object-ppo": ("Object CROP", "#2ca02c"),
    "rad-ppo": ("RAD (PPO)", "#e6b400"),
    "full-a2c": ("FO (A2C)", "#ff7f0e"),
}
_EXTRA_COLOURS = ("#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#17becf", "#bcbd22")
HEATMAP_METHODS = ("full-ppo", "radius-ppo")

CURVE_CAPTION = (
    "Mean over seeds (lines) with 95% t-intervals over seeds (bands); dotted: the env's solved "
    "threshold (optimal − 2; a pool's mean). Each run's value at a step is its last evaluation at "
    "or before it; "
    "runs that stopped early (or evaluated at other steps) hold their last value up to the "
    "experiment's last evaluation step ({last:,}), so the means stay defined."
)
AUTHORS_CAPTION = (
    " Grey: the paper authors' published mean curves (digitized from their plots, ±0.5), solid "
    "for training and dashed for evaluation as ours; a dot in the method's colour marks where "
    "each of their lines ends."
)


def label(method: str) -> str:
    return METHOD_STYLE.get(method, (method, ""))[0]


def _colours(methods: Sequence[str]) -> dict[str, str]:
    extra = iter(_EXTRA_COLOURS * 4)
    return {m: METHOD_STYLE[m][1] if m in METHOD_STYLE else next(extra) for m in methods}


def order_methods(methods: Sequence[str]) -> list[str]:
    """The paper's methods in its order, then any others alphabetically."""
    known = [m for m in ALL_METHODS if m in methods]
    return known + sorted(m for m in methods if m not in ALL_METHODS)


def eval_labels(methods: dict[str, list[RunData]]) -> list[str]:
    labels: list[str] = []
    for runs in methods.values():
        for r in runs:
            labels += [x for x in r.eval_labels if x not in labels]
    return labels


def target_threshold(runs: Sequence[RunData], label: str) -> float:
    """The solved bar of the env ``label`` as the runs recorded it (config.json's ``targets``)."""
    for run in runs:
        if label in run.targets:
            return float(run.targets[label]["threshold"])
    return env_threshold(label)


def env_threshold(name: str) -> float:
    """Fallback for runs written before config.json recorded its targets (a sweep in that format
    may still be running): the registry's solved bar for an eval label (``Maze7``,
    ``HoleyGrid@4a``) parsed back into its env; NaN if unknown."""
    try:
        return get_spec(name.split("@")[0]).threshold
    except (ValueError, OSError):
        return math.nan


def observation_parts(run: RunData) -> list[dict[str, Any]]:
    """The run's training observation as parameters, one dict per part (``{"type": ...}``)."""
    params = run.observation_params
    if params is None:
        return _parts_from_description(run.observation)
    return params if isinstance(params, list) else [params]


def _parts_from_description(text: str) -> list[dict[str, Any]]:
    """Fallback for runs written before config.json recorded ``observation_params`` (a sweep in
    that format may still be running): each part's type, and Object's η, parsed back from the
    ``describe()`` text (``radius(rho=2,2)+object(eta=2,objects=wall/goal)``)."""
    parts: list[dict[str, Any]] = []
    for piece in filter(None, text.split("+")):  # no part's description holds a '+'
        part: dict[str, Any] = {"type": piece.split("(", 1)[0]}
        eta = re.search(r"\beta=(\d+)", piece)
        if eta:
            part["eta"] = int(eta.group(1))
        parts.append(part)
    return parts


# -- figures ------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plotted_curves(
    runs: Sequence[RunData], key: str, last: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One method's curves as the report plots them: on its own evaluation steps (lines join
    them, as in the paper's plots), held to the experiment's ``last`` step.

    Returns:
        grid: (k,) steps; curves: (seeds with any value of ``key``, k) values held on ``grid``.
    """
    grid = np.union1d(step_grid(runs), [last])
    curves = held_curves(runs, key, grid)
    return grid, curves[~np.isnan(curves).all(axis=1)]


def plot_curves(experiment: str, methods: dict[str, list[RunData]], path: Path) -> Path:
    """The experiment's learning curves as one PNG (panels: Validation, then each eval env)."""
    plt = _pyplot()
    from matplotlib.ticker import FuncFormatter

    names = order_methods(list(methods))
    colours = _colours(names)
    runs = [r for m in names for r in methods[m]]
    last = step_grid(runs)[-1]
    panels = [VALIDATION, *eval_labels(methods)]
    env = runs[0].env
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.4), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        values = [r.metrics[ret(panel)] for r in runs if r.has(ret(panel))]
        if values:  # the runs' own range: a 2-seed t-band must not squash the curves
            low, high = min(float(v.min()) for v in values), max(float(v.max()) for v in values)
            pad = max(5.0, 0.05 * (high - low))
            ax.set_ylim(low - pad, high + pad)
        for m in names:
            grid, curves = plotted_curves(methods[m], ret(panel), last)
            if not len(curves):
                continue
            mean, half = mean_ci(curves)
            ax.plot(
                grid,
                mean,
                color=colours[m],
                lw=1.6,
                label=f"{label(m)} (n={len(curves)})",
                ls="-" if panel == VALIDATION else "--",
            )
            if len(curves) > 1:
                ax.fill_between(grid, mean - half, mean + half, color=colours[m], alpha=0.18, lw=0)
        _draw_authors(ax, authors_curves(env, panel), names, colours, panel == VALIDATION)
        threshold = runs[0].threshold if panel == VALIDATION else target_threshold(runs, panel)
        if math.isfinite(threshold):
            ax.axhline(threshold, color="k", ls=":", lw=1)
            low, high = ax.get_ylim()
            ax.set_ylim(min(low, threshold - 5), max(high, threshold + 5))
        title = (
            f"Validation Return on {env}"
            if panel == VALIDATION
            else f"Evaluation Return on {panel}"
        )
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("steps")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))
        ax.set_ylabel("return")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{experiment}: mean over seeds, 95% CI", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _draw_authors(
    ax: Any, curves: dict[str, Any], names: Sequence[str], colours: dict[str, str], solid: bool
) -> None:
    """The authors' curves of the panel's methods as grey lines, their ends as coloured dots."""
    drawn = False
    for m in names:
        curve = curves.get(m)
        if curve is None:
            continue
        style = {"color": "0.5", "lw": 1.0, "alpha": 0.85, "ls": "-" if solid else "--"}
        name = None if drawn else "authors' published means (grey)"
        ax.plot(curve.steps, curve.returns, label=name, **style)
        ax.plot(curve.steps[-1], curve.final, "o", ms=4.5, color=colours[m], mec="0.35", mew=0.8)
        low, high = ax.get_ylim()
        ax.set_ylim(
            min(low, float(curve.returns.min()) - 5), max(high, float(curve.returns.max()) + 5)
        )
        drawn = True


def heatmap_panels(
    run: RunData, targets: str = "first", trust_pickle: bool = False
) -> tuple[list[tuple[str, dict[str, Any], Any]], list[str]]:
    """Action-map panels of a finished run, and a note for each env it cannot act on.

    Args:
        targets: ``"first"`` — its first evaluating env; ``"all"`` — its training env and every
            evaluating env.
        trust_pickle: load the model with SB3's unpickling loader (runs code in the file).

    Raises:
        FileNotFoundError, RunDirError: the run's model cannot be loaded (naming the file).
    """
    from ..rl.evaluate import sb3_policy
    from ..rl.heatmap import action_map
    from ..rl.rundir import RunDir
    from ..rl.train import resolve_target

    assert run.run_dir is not None
    config, model = RunDir(run.run_dir).load_model(trust_pickle=trust_pickle)
    chosen = config.targets() if targets == "all" else config.targets()[:1]
    wanted: list[tuple[str, Any]] = [(t.label, t) for t in chosen]
    if targets == "all":
        wanted.insert(0, (f"{config.env} (training)", None))
    policy = sb3_policy(model)
    panels, notes = [], []
    for name, wanted_target in wanted:
        try:
            target = resolve_target(config, wanted_target)
        except ValueError as err:  # e.g. a layout file that is not where the run saw it
            notes.append(f"{run.run_dir.name} not drawn on {name}: {err}")
            continue
        reason = target.unfit(model.observation_space)
        if reason:
            notes.append(f"{run.run_dir.name} not drawn on {name}: {reason}")
            continue
        title = f"{label(run.method)} s{run.seed} on {name}"
        title += " (layout 0)" if target.is_pool else ""
        panels.append((title, target.options, action_map(policy, target.options, layout_index=0)))
    return panels, notes


UNREADABLE_MODEL = "no heatmap, the run cannot be read: "


def _unreadable(err: BaseException) -> str:
    from ..rl.rundir import fs_error_line

    return fs_error_line(err) if isinstance(err, OSError) and err.filename else str(err)


def experiment_heatmaps(
    experiment: str, methods: dict[str, list[RunData]], path: Path, trust_pickle: bool = False
) -> tuple[Path | None, list[str]]:
    """Full vs Radius (first finished seed of each whose model loads) on the experiment's first
    evaluating env; a note names each run left out and why."""
    from ..rl.heatmap import save_action_maps

    panels, notes = [], []
    for m in HEATMAP_METHODS:
        runs = [r for r in methods.get(m, []) if r.finished]
        if not runs:
            notes.append(f"no finished {m} run in {experiment}: its heatmap is left out")
            continue
        for run in runs:
            try:
                p, n = heatmap_panels(run, "first", trust_pickle=trust_pickle)
            except (OSError, ValueError) as err:
                notes.append(f"{UNREADABLE_MODEL}{run.run_dir}: {_unreadable(err)}")
                continue
            panels += p
            notes += n
            break
    if not panels:
        return None, notes
    return save_action_maps(panels, path), notes


# -- tables -------------------------------------------------------------------------------------


def _pm(values: Sequence[float]) -> str:
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return "—"
    mean, half = mean_ci(values)
    return f"{mean:.1f}" if math.isnan(half) else f"{mean:.1f} ± {half:.1f}"


def _steps(value: float) -> str:
    """Steps for the table: ``—`` for never (and for no runs)."""
    return "—" if not math.isfinite(value) else f"{value:,.0f}"


def _pct(values: Sequence[float]) -> str:
    values = [v for v in values if not math.isnan(v)]
    return f"{100 * float(np.mean(values)):.0f}%" if values else "—"


def experiment_table(
    methods: dict[str, list[RunData]], unfinished: dict[str, list[RunData]]
) -> list[str]:
    """Markdown rows: one per method, final returns with 95% CIs, steps to threshold, success."""
    labels = eval_labels(methods)
    any_run = next(r for rs in methods.values() for r in rs)
    threshold = any_run.threshold
    head = ["Method", "Seeds", "Validation"] + [f"{x} Evaluation" for x in labels]
    head += [
        f"Steps to {threshold:.3g} (median)",
        "Reached",
        "Success: " + " / ".join(["val", *labels]),
        "Wall (s/run)",
    ]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in order_methods(list(methods)):
        runs = methods[m]
        seeds = str(len(runs))
        others = unfinished.get(m, [])
        if others:
            failed = sum(r.error is not None for r in others)
            seeds += f" (+{len(others)} unfinished" + (f", {failed} failed)" if failed else ")")
        steps = [r.steps_to(threshold) for r in runs]
        reached = sum(math.isfinite(s) for s in steps)
        success = " / ".join(
            _pct([r.final(f"{x}/success") for r in runs]) for x in [VALIDATION, *labels]
        )
        walls = [r.wall_per_run for r in runs]
        row = [f"{label(m)} (`{m}`)", seeds, _pm([r.final(ret(VALIDATION)) for r in runs])]
        row += [_pm([r.final(ret(x)) for r in runs]) for x in labels]
        row += [
            _steps(median_steps(steps)),
            f"{reached}/{len(runs)}",
            success,
            f"{np.nanmean(walls):.0f}" if not all(math.isnan(w) for w in walls) else "—",
        ]
        rows.append("| " + " | ".join(row) + " |")
    return rows


def success_table(methods: dict[str, list[RunData]]) -> list[str]:
    """Markdown rows: per method and panel, the seeds whose final evaluation reached the goal, with
    the exact (Clopper–Pearson) 95% interval of that share."""
    panels = [VALIDATION, *eval_labels(methods)]
    rows = [
        "| Method | " + " | ".join(panels) + " |",
        "|---|" + "---|" * len(panels),
    ]
    for m in order_methods(list(methods)):
        cells = []
        for panel in panels:
            values = [r.final(f"{panel}/success") for r in methods[m] if r.has(f"{panel}/success")]
            values = [v for v in values if not math.isnan(v)]
            if not values:
                cells.append("—")
                continue
            k, n = sum(v >= 0.5 for v in values), len(values)
            low, high = clopper_pearson(k, n)
            all8 = f"{(k / n) ** 8:.2f} [{low**8:.2f}, {high**8:.2f}]"
            cells.append(f"{k}/{n} [{low:.2f}, {high:.2f}]; 8/8: {all8}")
        rows.append(f"| {label(m)} | " + " | ".join(cells) + " |")
    return rows


SUCCESS_INTRO = (
    "Seeds whose final evaluation reached the goal (holey grids: their one greedy episode; mazes: "
    "at least half of the 100 sampled episodes), with the exact Clopper–Pearson 95% interval of "
    "the share of seeds that do; *8/8*: how likely eight seeds all succeed at that share (the "
    "paper ran eight), with the range the interval allows."
)


def arms_section(grouped: dict[str, dict[str, list[RunData]]], order: list[str]) -> list[str]:
    """One table per panel that two or more experiments share (Validation, and each evaluating
    env with the experiments evaluated on it): each method's final return in each experiment —
    the arms of an ablation side by side."""
    experiments = [e for e in order if e in grouped]
    if len(experiments) < 2:
        return []
    panels: dict[str, list[str]] = {VALIDATION: experiments}
    for e in experiments:
        for x in eval_labels(grouped[e]):
            panels.setdefault(x, []).append(e)
    methods = order_methods(sorted({m for e in experiments for m in grouped[e]}))
    lines = [
        "## The experiments side by side",
        "",
        "Final returns, mean ± 95% t-interval over seeds (seeds in brackets), and the seeds that "
        "reached the goal at the last evaluation with their exact 95% interval.",
        "",
    ]
    for panel, arms in panels.items():
        if len(arms) < 2:
            continue
        title = "Validation (each experiment's training env)" if panel == VALIDATION else panel
        lines += [f"**{title}**", "", "| Method | " + " | ".join(arms) + " |"]
        lines.append("|---|" + "---|" * len(arms))
        for m in methods:
            if not any(grouped[e].get(m) for e in arms):
                continue
            cells = []
            for e in arms:
                runs = [r for r in grouped[e].get(m, []) if r.has(ret(panel))]
                if not runs:
                    cells.append("—")
                    continue
                cell = f"{_pm([r.final(ret(panel)) for r in runs])} ({len(runs)})"
                wins = [r.final(f"{panel}/success") for r in runs if r.has(f"{panel}/success")]
                wins = [w for w in wins if not math.isnan(w)]
                if wins:
                    k = sum(w >= 0.5 for w in wins)
                    low, high = clopper_pearson(k, len(wins))
                    cell += f"; goal {k}/{len(wins)} [{low:.2f}, {high:.2f}]"
                cells.append(cell)
            lines.append(f"| {label(m)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def authors_table(
    env: str, methods: dict[str, list[RunData]]
) -> tuple[list[str], list[Comparison]]:
    """Markdown rows comparing the authors' final values with ours, and the comparisons; empty
    when the authors published no curve of this experiment."""
    comparisons: list[Comparison] = []
    runs = [r for rs in methods.values() for r in rs]
    stops = any(r.stop is not None for r in runs)
    budget = None if stops else max(r.budget for r in runs)
    last = step_grid(runs)[-1] if runs else 0.0
    panels = [VALIDATION, *eval_labels(methods)]
    for panel in panels:
        key = ret(panel)
        finals = {m: [r.final(key) for r in rs if r.has(key)] for m, rs in methods.items()}
        found = compare_final(env, panel, finals, budget)
        theirs = authors_curves(env, panel)
        for c in found:
            grid, curves = plotted_curves(methods[c.method], key, last)  # the mean curve drawn
            gap = curve_gap(theirs[c.method], grid, mean_ci(curves)[0]) if len(curves) else math.nan
            comparisons.append(dataclasses.replace(c, gap=gap))
    rank = {m: i for i, m in enumerate(order_methods([c.method for c in comparisons]))}
    comparisons.sort(key=lambda c: (panels.index(c.panel), rank[c.method]))
    if not comparisons:
        return [], []
    rows = [
        "| Panel | Method | Authors' final | Ours: mean ± 95% CI (seeds) | Inside | Curve gap |",
        "|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        panel = f"Validation on {env}" if c.panel == VALIDATION else f"Evaluation on {c.panel}"
        ours = f"{c.mean:.1f} ± {c.half:.1f} ({c.n})" if math.isfinite(c.half) else f"{c.mean:.1f}"
        gap = f"{c.gap:.1f}" if math.isfinite(c.gap) else "—"
        rows.append(
            f"| {panel} | {label(c.method)} | {c.authors:.1f} | {ours} | "
            + ("yes" if c.inside else "**no**")
            + f" | {gap} |"
        )
    return rows, comparisons


def authors_summary(comparisons: list[Comparison]) -> list[str]:
    """How many of the authors' final values fall inside our intervals, and which do not."""
    if not comparisons:
        return []
    inside = [c for c in comparisons if c.inside]
    mazes = [c for c in comparisons if c.env != "HoleyGrid"]
    lines = [
        "## Against the authors' published curves",
        "",
        f"**{len(inside)} of {len(comparisons)}** final values of the authors' published curves "
        "fall inside our 95% t-intervals over seeds (widened by the ±0.5 of reading their plots)"
        + (
            f" ({sum(c.inside for c in mazes)} of {len(mazes)} on the maze panels)."
            if mazes and len(mazes) != len(comparisons)
            else "."
        ),
        "Outside (authors' value → ours):",
        "",
    ]
    lines += [
        f"- {c.env}, {c.panel}, {label(c.method)}: {c.authors:.1f} → {c.mean:.1f} ± {c.half:.1f}"
        for c in comparisons
        if not c.inside
    ] or ["- none"]
    return [*lines, ""]


CLAIMS_INTRO = (
    "Each claim is checked on the finished runs by the rule in *Checked as* (thresholds are "
    "named constants in `crop_marl/experiments/claims.py`). *Final* is the mean over seeds of "
    "each run's last evaluation (for early-stopped runs, the evaluation at which they stopped); "
    "*steps to 40* is the median over seeds of the first evaluation with Validation Return ≥ 40, "
    "a run that never got there counting as never. A claim is *not run* when its experiment "
    "or one of its methods has no finished run."
)


def not_evaluable(methods: dict[str, list[RunData]]) -> list[str]:
    """Lines naming the evaluations a run could not make (its observation does not fit the env)."""
    lines = []
    for method in order_methods(list(methods)):
        skipped: dict[str, str] = {}
        for run in methods[method]:
            skipped.update(run.summary.get("skipped_eval_envs", {}))
        if skipped:
            reasons = "; ".join(sorted(set(skipped.values())))
            lines.append(
                f"- **{label(method)} cannot be evaluated on {', '.join(sorted(skipped))}** "
                f"(shown as —): {reasons}."
            )
    return [*lines, ""] if lines else []


def _measured(c: ClaimResult) -> str:
    measured = c.measured
    if c.status != "not run" and c.experiment:
        measured = f"{c.experiment}: {measured}"
    return measured + "".join(f"; *{n}*" for n in c.notes)


def _verdict(c: ClaimResult) -> str:
    return {"held": "**held**", "not held": "**not held**"}.get(c.status, c.status)


def claims_table(
    results: list[ClaimResult], others: Sequence[tuple[str, list[ClaimResult]]] = ()
) -> list[str]:
    """The claims with their measurements and verdicts; ``others`` adds a measured and a verdict
    column for each other run set (e.g. another protocol), side by side."""
    head = ["Claim", "The paper", "Checked as", "Paper's numbers", "Measured", "Verdict"]
    for name, _ in others:
        head += [f"Measured ({name})", f"Verdict ({name})"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    by_id = [{c.id: c for c in results_} for _, results_ in others]
    for c in results:
        cells = [f"**{c.id}** {c.setting}", c.paper, c.rule, c.paper_numbers]
        cells += [_measured(c), _verdict(c)]
        for table in by_id:
            other = table.get(c.id)
            cells += [_measured(other), _verdict(other)] if other else ["—", "not run"]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def protocol_line(methods: dict[str, list[RunData]]) -> str:
    runs = [r for rs in methods.values() for r in rs]
    r0 = runs[0]
    budgets = sorted({r.budget for r in runs})
    stops = sorted({r.stop for r in runs if r.stop is not None})
    cfg = r0.config
    stop = (
        f"stop at Validation ≥ {', '.join(f'{s:g}' for s in stops)}" if stops else "no early stop"
    )
    episodes = cfg.get("eval_episodes")
    return (
        f"Train on **{r0.env}**, evaluate on {', '.join(eval_labels(methods)) or '—'}; budget "
        f"{' / '.join(f'{b:,}' for b in budgets)} steps, {stop}; "
        f"{cfg.get('n_envs', '?')} env copies; "
        f"evaluation every {cfg.get('eval_every', '?'):,} steps"
        + (f", {episodes} episodes" if episodes else " (each env's protocol)")
        + f"; trained by {trainer_text(runs)}."
    )


SOFTWARE_KEYS = ("torch", "numpy", "stable-baselines3", "supersuit", "pettingzoo", "gymnasium")
"""The packages a report names per machine (with Python and the CPU): those that decide a run's
numbers."""


def software_line(runs: Sequence[RunData]) -> str:
    """What made ``runs``, from their recorded versions: one entry per distinct machine and
    software set, with its run count (``""`` when none recorded any). The same seeds end
    elsewhere on another CPU or torch build, so a reader needs this to compare reruns."""

    def setting(r: RunData) -> str:
        v = r.versions
        packages = ", ".join(f"{k} {v[k]}" for k in SOFTWARE_KEYS if k in v)
        return f"{v.get('cpu', 'CPU not recorded')}, Python {v.get('python', '?')}, {packages}"

    counts = Counter(setting(r) for r in runs if r.versions)
    if not counts:
        return ""
    parts = [f"{s} ({_runs(n)})" if len(counts) > 1 else s for s, n in counts.most_common()]
    missing = sum(1 for r in runs if not r.versions)
    return (
        "Made with: "
        + "; ".join(parts)
        + (f"; {_runs(missing)} recorded no versions" if missing else "")
        + "."
    )


def _runs(n: int) -> str:
    return f"{n} run" if n == 1 else f"{n} runs"


def trainer_text(runs: Sequence[RunData]) -> str:
    """Which trainer made ``runs``: ``SB3 (`learn()`)``, ``the batched trainer (...)`` or both
    with their counts, so a reader knows what each number came from."""
    names = {"sb3": "SB3 (`learn()`)", "batched": "the batched trainer (`--trainer batched`)"}
    counts = Counter(r.trainer for r in runs)
    if len(counts) == 1:
        (trainer,) = counts
        return names.get(trainer, trainer)
    return ", ".join(f"{names.get(t, t)} ({n} runs)" for t, n in sorted(counts.items()))


def methods_section(runs: list[RunData]) -> list[str]:
    """What each method observed (Object's η, RAD's evaluation) and any hyperparameter overrides."""
    lines = []
    by_method: dict[str, list[RunData]] = {}
    for r in runs:
        by_method.setdefault(r.method, []).append(r)
    for m in order_methods(list(by_method)):
        rs = by_method[m]
        obs = sorted({r.observation for r in rs})
        text = f"- **{label(m)}** (`{m}`): {'; '.join(f'`{o}`' for o in obs)}"
        parts = [p for r in rs for p in observation_parts(r)]
        etas = sorted({int(p["eta"]) for p in parts if p["type"] == "object"})
        if etas:
            text += f" — Object η = {', '.join(map(str, etas))}"
        if any(p["type"] == "rad" for p in parts):
            aug = sorted({r.rad_eval_augment for r in rs})
            text += " — RAD evaluated on " + " and ".join(
                "augmented observations (as the paper's code)" if a else "the plain grid"
                for a in aug
            )
        hyper = sorted({repr(r.config.get("hyperparams") or {}) for r in rs})
        if hyper != ["{}"]:
            text += f" — hyperparameter overrides {', '.join(hyper)}"
        else:
            text += " — SB3 defaults"
        lines.append(text)
    return lines


def _final_scores(methods: dict[str, list[RunData]], panel: str) -> dict[str, Any]:
    """method → (seeds, 1) final returns on ``panel``: rliable's score layout (runs × tasks)."""
    scores = {
        m: np.array([[r.final(ret(panel))] for r in methods[m] if r.has(ret(panel))])
        for m in order_methods(list(methods))
    }
    return {m: s for m, s in scores.items() if len(s)}


IMPROVEMENT_BASELINE = "full-ppo"
"""Probability of improvement is reported for each method over this one (the paper's FO-PPO)."""


BOOTSTRAP_SEED = 0
"""rliable's bootstrap draws from this seed (a fresh generator per estimate), so a report made
twice from the same runs says the same intervals."""


def rliable_section(
    grouped: dict[str, dict[str, list[RunData]]], out: Path | None = None
) -> list[str]:
    """IQM of final returns and the probability of improving on FO-PPO, each with 95%
    stratified-bootstrap CIs, per experiment and panel, when rliable is installed; with ``out``,
    also one figure of each per experiment (``iqm_<exp>.png``, ``improvement_<exp>.png``)."""
    try:
        from rliable import library as rly
        from rliable import metrics
    except ImportError:
        return [
            "*rliable is not installed: aggregate IQM statistics left out (`pip install rliable`).*"
        ]
    lines = [
        "IQM of final returns over seeds, and the probability that a method's final return beats "
        "FO-PPO's (P(X > FO-PPO), over pairs of seeds), each with a 95% stratified-bootstrap CI "
        "(rliable, 2,000 reps, seeded).",
        "",
    ]
    try:
        for experiment, methods in grouped.items():
            iqm: dict[str, tuple[Any, Any]] = {}
            improvement: dict[str, tuple[Any, Any]] = {}
            for panel in [VALIDATION, *eval_labels(methods)]:
                scores = _final_scores(methods, panel)
                if not scores:
                    continue
                points, cis = _seeded_bootstrap(
                    rly, scores, lambda x: np.array([metrics.aggregate_iqm(x)])
                )
                iqm[panel] = (points, cis)
                cells = ", ".join(
                    f"{m} {float(points[m][0]):.1f} "
                    f"[{float(cis[m][0][0]):.1f}, {float(cis[m][1][0]):.1f}]"
                    for m in scores
                )
                lines.append(f"- {experiment}, {panel}: IQM {cells}")
                base = scores.get(IMPROVEMENT_BASELINE)
                pairs = {
                    f"{m},{IMPROVEMENT_BASELINE}": (s, base)
                    for m, s in scores.items()
                    if base is not None and m != IMPROVEMENT_BASELINE
                }
                if pairs and hasattr(metrics, "probability_of_improvement"):
                    p_points, p_cis = _seeded_bootstrap(
                        rly, pairs, metrics.probability_of_improvement
                    )
                    improvement[panel] = (p_points, p_cis)
                    cells = ", ".join(
                        f"{pair.split(',')[0]} {float(p_points[pair]):.2f} "
                        f"[{float(np.ravel(p_cis[pair])[0]):.2f}, "
                        f"{float(np.ravel(p_cis[pair])[1]):.2f}]"
                        for pair in pairs
                    )
                    lines.append(f"  - P(X > {IMPROVEMENT_BASELINE}): {cells}")
            if out is not None and iqm:
                lines += _rliable_figures(experiment, methods, iqm, improvement, out)
    except Exception as err:  # an optional extra; a failure of it must not cost the report
        lines.append(f"*rliable failed ({type(err).__name__}: {err}); statistics left out.*")
    return lines


def _seeded_bootstrap(rly: Any, scores: dict[str, Any], statistic: Callable) -> tuple[Any, Any]:
    """rliable's point estimates and 95% stratified-bootstrap CIs (2,000 reps) of ``statistic``
    per key of ``scores``, every draw from :data:`BOOTSTRAP_SEED`.

    rliable 1.2's stratified bootstraps take their resampling indices from numpy's *global*
    generator whatever ``random_state`` says (``np.random.choice`` in ``update_indices``), so the
    global generator is seeded for the call and put back after it; ``random_state`` still seeds
    whatever arch draws itself."""
    saved = np.random.get_state()  # noqa: NPY002 - rliable draws from the global generator
    np.random.seed(BOOTSTRAP_SEED)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            # arch 7 deprecates the RandomState argument, rliable 1.2's only way to pass one
            warnings.filterwarnings("ignore", "random_state is deprecated", FutureWarning)
            return rly.get_interval_estimates(
                scores, statistic, reps=2000, random_state=np.random.RandomState(BOOTSTRAP_SEED)
            )
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def _rliable_figures(
    experiment: str,
    methods: dict[str, list[RunData]],
    iqm: dict[str, tuple[Any, Any]],
    improvement: dict[str, tuple[Any, Any]],
    out: Path,
) -> list[str]:
    """rliable's own plots of the IQM (one column per panel) and of P(X > FO-PPO) per panel."""
    from rliable import plot_utils

    plt = _pyplot()
    names = [m for m in order_methods(list(methods)) if all(m in p for p, _ in iqm.values())]
    colours = _colours(names)
    panels = list(iqm)
    points = {m: np.array([float(iqm[p][0][m][0]) for p in panels]) for m in names}
    cis = {
        m: np.array([[float(iqm[p][1][m][i][0]) for p in panels] for i in (0, 1)]) for m in names
    }
    fig, _ = plot_utils.plot_interval_estimates(
        points, cis, metric_names=[f"IQM {p}" for p in panels], algorithms=names,
        colors=colours, xlabel="final return",
    )  # fmt: skip
    path = out / f"iqm_{_safe(experiment)}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    lines = [f"  ![IQM of {experiment}]({path.name})"]
    for panel, (p_points, p_cis) in improvement.items():
        fig, ax = plt.subplots(figsize=(4.2, 0.45 * len(p_points) + 1.0))
        plot_utils.plot_probability_of_improvement(
            p_points, {k: np.ravel(v) for k, v in p_cis.items()}, ax=ax
        )
        ax.set_title(f"{experiment}, {panel}", fontsize=9)
        path = out / f"improvement_{_safe(experiment)}_{_safe(panel)}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        lines.append(f"  ![P(X > FO-PPO) on {panel}]({path.name})")
    return lines


# -- the report ---------------------------------------------------------------------------------


def _experiment_order(root: Path, names: list[str]) -> list[str]:
    """The sweep's spec order when ``root/spec.json`` is there, else alphabetical."""
    spec = root / "spec.json"
    order: list[str] = []
    if spec.is_file():
        try:
            order = [e["name"] for e in json.loads(spec.read_text())["experiments"]]
        except (ValueError, KeyError, TypeError):
            order = []
    return [n for n in order if n in names] + sorted(n for n in names if n not in order)


def _set_name(root: Path) -> str:
    """A sweep folder's name for tables: the folder's, with its spec's name when that differs
    (the same spec swept twice, e.g. by two trainers, must not share a column title)."""
    try:
        spec = str(json.loads((root / "spec.json").read_text())["name"])
    except (OSError, ValueError, KeyError, TypeError):
        return root.name
    return root.name if spec == root.name else f"{root.name} (spec {spec})"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def build_report(
    root: str | Path,
    out: str | Path | None = None,
    heatmap_runs: Sequence[str | Path] | None = None,
    heatmaps: bool = True,
    claims: bool = True,
    trust_pickle: bool = False,
    on_note: Callable[[str], None] | None = None,
    compare: Sequence[str | Path] = (),
    analysis: str | Path | None = None,
    arms: bool = False,
) -> Path:
    """Write the report of the runs under ``root`` into ``out`` (default ``root/report``).

    ``claims=False`` leaves out the paper's claims (for experiments that are not the paper's).
    ``compare`` names other sweep folders (e.g. the same sweep under another protocol) whose claim
    verdicts stand beside this one's. ``analysis`` is a Markdown file written by a person (what
    the numbers mean), included after the claims as it is. ``arms`` adds one table per shared
    panel with every experiment side by side (an ablation's arms). Runs that cannot be read, and
    ``heatmap_runs`` that are not finished runs, are left out and named in the report's notes
    (and passed to ``on_note``).

    Returns:
        The path of report.md.

    Raises:
        FileNotFoundError: no run directories under ``root``.
    """
    root = Path(root)
    out = Path(out) if out is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    runs, problems = load_runs(root)
    finished = [r for r in runs if r.finished]
    grouped = group(finished)
    unfinished = group(r for r in runs if not r.finished)
    results = check_all(finished)
    others = []
    for other in compare:
        other_runs, other_problems = load_runs(other)
        problems += [f"{other}: {p}" for p in other_problems]
        others.append((_set_name(Path(other)), check_all([r for r in other_runs if r.finished])))
    comparisons: list[Comparison] = []

    md = [
        "# CROP reproduction report",
        "",
        f"Runs in `{root}`: {len(runs)} ({len(finished)} finished, {len(runs) - len(finished)} "
        f"not). Made {time.strftime('%Y-%m-%d %H:%M')} by crop-marl {__version__} from the run "
        "directories alone (config.json, metrics.csv, summary.json, model.zip).",
        "",
    ]
    if software := software_line(runs):
        md += [software, ""]
    if claims:
        md += ["## The paper's claims", "", CLAIMS_INTRO, ""]
        if others:
            md += [
                f"*Measured* and *Verdict* are this report's runs (`{_set_name(root)}`); the "
                "columns after them are the same claims on "
                + ", ".join(f"`{name}`" for name, _ in others)
                + ".",
                "",
            ]
        md += [*claims_table(results, others), ""]
    if analysis is not None:
        md += [Path(analysis).read_text(encoding="utf-8").rstrip(), ""]
    if arms:
        md += arms_section(grouped, _experiment_order(root, list(grouped)))
    notes: list[str] = []
    for experiment in _experiment_order(root, list(grouped)):
        methods = grouped[experiment]
        exp_runs = [r for rs in methods.values() for r in rs]
        last = int(max(r.last_step for r in exp_runs))
        curves = plot_curves(experiment, methods, out / f"curves_{_safe(experiment)}.png")
        md += [
            f"## {experiment}",
            "",
            protocol_line(methods),
            "",
            f"![learning curves of {experiment}]({curves.name})",
            "",
            f"*Figure: {experiment} learning curves. "
            + CURVE_CAPTION.format(last=last)
            + (AUTHORS_CAPTION if authors_curves(exp_runs[0].env, VALIDATION) else "")
            + "*",
            "",
            "Final returns: mean ± 95% t-interval over seeds. Steps to the threshold: median over "
            "seeds (— when at least half of them never reached it); *Reached*: seeds that did. "
            "Success: share of evaluation episodes that reached a goal at the last evaluation. "
            "Wall: seconds per run (a batched run's batch time over the runs trained in it).",
            "",
            *experiment_table(methods, unfinished.get(experiment, {})),
            "",
            *not_evaluable(methods),
            SUCCESS_INTRO,
            "",
            *success_table(methods),
            "",
        ]
        rows, found = authors_table(exp_runs[0].env, methods)
        if rows:
            comparisons += found
            md += [
                "Against the authors' published curves: their final value beside ours; *Inside*: "
                "theirs lies in our 95% t-interval over seeds, widened by the ±0.5 of reading "
                "their plots; *Curve gap*: the mean distance between our mean curve and theirs "
                "over every step of theirs that was read from the plot (not interpolated), so "
                "the whole of training is compared, not only its end.",
                "",
                *rows,
                "",
            ]
        if heatmaps and not heatmap_runs:
            path, n = experiment_heatmaps(
                experiment, methods, out / f"heatmaps_{_safe(experiment)}.png", trust_pickle
            )
            notes += n
            if path is not None:
                target = next(r for r in exp_runs).eval_labels[:1]
                md += [
                    f"![action heatmaps of {experiment}]({path.name})",
                    "",
                    f"*Figure: the greedy action of the final policy in every free cell of "
                    f"{', '.join(target) or 'the evaluating env'} (one agent started there), Full "
                    "Observation vs Radius CROP, first finished seed of each (the paper's "
                    "Figure 4). Pools show their layout 0.*",
                    "",
                ]
    if heatmaps and heatmap_runs:
        from ..rl.heatmap import save_action_maps

        md += ["## Action heatmaps", ""]
        for run_dir in heatmap_runs:
            try:
                run = load_run(run_dir)
                if not run.finished:
                    raise FileNotFoundError(f"{run_dir} is not a finished run (no 'done' marker)")
                panels, n = heatmap_panels(run, "all", trust_pickle=trust_pickle)
            except (OSError, ValueError) as err:
                notes.append(f"{UNREADABLE_MODEL}{run_dir}: {_unreadable(err)}")
                continue
            notes += n
            if panels:
                path = save_action_maps(panels, out / f"heatmap_{_safe(Path(run_dir).name)}.png")
                md += [
                    f"![action heatmaps of {Path(run_dir).name}]({path.name})",
                    "",
                    f"*Figure: greedy actions of `{run_dir}` on its training and evaluating envs.*",
                    "",
                ]
    if comparisons:
        # after the claims (and analysis), before the experiments: where the summary belongs
        at = md.index("## " + _experiment_order(root, list(grouped))[0])
        md[at:at] = authors_summary(comparisons)
    md += [
        "## Methods",
        "",
        *methods_section(runs),
        "",
        "## Aggregate statistics",
        "",
        *rliable_section(grouped, out),
        "",
    ]
    not_done = [r for r in runs if not r.finished]
    if not_done or problems or notes:
        md += ["## Notes", ""]
        for r in not_done:
            why = f"failed: {r.error}" if r.error else "unfinished (no `done`; a sweep reruns it)"
            md.append(f"- `{r.experiment}/{r.run_dir.name if r.run_dir else r.method}`: {why}")
        md += [f"- unreadable, left out: {p}" for p in problems]
        md += [f"- {n}" for n in notes]
        md.append("")
    if on_note is not None:
        for line in [f"unreadable, left out: {p}" for p in problems]:
            on_note(line)
        for line in notes:
            if line.startswith(UNREADABLE_MODEL):
                on_note(line)
    path = out / "report.md"
    path.write_text("\n".join(md), encoding="utf-8")
    return path


def cmd_report(args: argparse.Namespace) -> int:
    from rich.console import Console

    path = build_report(
        args.dir,
        args.out,
        heatmap_runs=args.heatmap,
        heatmaps=not args.no_heatmaps,
        claims=not args.no_claims,
        trust_pickle=args.trust_pickle,
        on_note=lambda line: print(f"crop-marl report: warning: {line}", file=sys.stderr),
        compare=args.compare or (),
        analysis=args.analysis,
        arms=args.arms,
    )
    console = Console()
    console.print(f"wrote {path}")
    for png in sorted(path.parent.glob("*.png")):
        console.print(f"      {png}")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``crop-marl report`` (called by :mod:`crop_marl.cli`)."""
    p = subparsers.add_parser(
        "report",
        help="learning curves, action heatmaps, tables and the paper's claims from run directories",
        description=(
            "Read the run directories under DIR (DIR/<experiment>/<run> as a sweep writes them, "
            "or runs directly in DIR) and write report.md with its figures."
        ),
    )
    p.add_argument("dir", help="sweep folder (or folder of run directories)")
    p.add_argument("--out", default=None, help="report folder (default DIR/report)")
    p.add_argument(
        "--heatmap",
        nargs="+",
        default=None,
        metavar="RUN_DIR",
        help="draw these runs' action heatmaps (training and evaluating envs) instead "
        "of each experiment's Full vs Radius",
    )
    p.add_argument(
        "--no-heatmaps", action="store_true", help="skip the heatmaps (no model loading)"
    )
    p.add_argument(
        "--no-claims",
        action="store_true",
        help="leave out the paper's claims (for experiments that are not the paper's)",
    )
    from ..rl.rundir import TRUST_PICKLE_HELP

    p.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    p.add_argument(
        "--compare",
        action="append",
        default=None,
        metavar="DIR",
        help="another sweep folder (e.g. the same sweep under the other protocol) whose claim "
        "verdicts stand beside this one's; repeatable",
    )
    p.add_argument(
        "--arms",
        action="store_true",
        help="add tables with every experiment side by side (the arms of an ablation)",
    )
    p.add_argument(
        "--analysis",
        default=None,
        metavar="FILE",
        help="a Markdown file of analysis to include after the claims",
    )
    p.set_defaults(func=cmd_report)


__all__ = ["add_parser", "build_report", "plot_curves", "heatmap_panels"]
