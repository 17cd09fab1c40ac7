"""A report's figures: learning curves with 95% bands (the authors' published curves in grey
where they match) and the policies' action heatmaps, drawn with matplotlib from saved runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from .reference import published_curves
from .report_runs import eval_labels, label, method_colours, order_methods, target_threshold
from .results import (
    VALIDATION,
    RunData,
    held_curves,
    mean_ci,
    ret,
    step_grid,
)

HEATMAP_METHODS = ("full-ppo", "radius-ppo")


def pyplot() -> Any:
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
    plt = pyplot()
    from matplotlib.ticker import FuncFormatter

    names = order_methods(list(methods))
    colours = method_colours(names)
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
        _draw_authors(ax, published_curves(runs, panel), names, colours, panel == VALIDATION)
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
    from ..rl.targets import resolve_target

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


def unreadable(err: BaseException) -> str:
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
                notes.append(f"{UNREADABLE_MODEL}{run.run_dir}: {unreadable(err)}")
                continue
            panels += p
            notes += n
            break
    if not panels:
        return None, notes
    return save_action_maps(panels, path), notes
