"""Aggregate figures with rliable: the interquartile mean and the probability of improving on
Full Observation PPO, with stratified bootstrap intervals seeded so a report made twice from the
same runs is the same.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from .report_figures import pyplot
from .report_runs import eval_labels, method_colours, order_methods, stems
from .results import (
    VALIDATION,
    RunData,
    ret,
)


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
    stem = stems(list(grouped))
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
                lines += _rliable_figures(
                    stem[experiment], methods, iqm, improvement, out, experiment
                )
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
    stem: str,
    methods: dict[str, list[RunData]],
    iqm: dict[str, tuple[Any, Any]],
    improvement: dict[str, tuple[Any, Any]],
    out: Path,
    experiment: str,
) -> list[str]:
    """rliable's own plots of the IQM (one column per panel) and of P(X > FO-PPO) per panel,
    named by the experiment's file-name ``stem``."""
    from rliable import plot_utils

    plt = pyplot()
    names = [m for m in order_methods(list(methods)) if all(m in p for p, _ in iqm.values())]
    colours = method_colours(names)
    panels = list(iqm)
    points = {m: np.array([float(iqm[p][0][m][0]) for p in panels]) for m in names}
    cis = {
        m: np.array([[float(iqm[p][1][m][i][0]) for p in panels] for i in (0, 1)]) for m in names
    }
    fig, _ = plot_utils.plot_interval_estimates(
        points, cis, metric_names=[f"IQM {p}" for p in panels], algorithms=names,
        colors=colours, xlabel="final return",
    )  # fmt: skip
    path = out / f"iqm_{stem}.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    lines = [f"  ![IQM of {experiment}]({path.name})"]
    panel_stem = stems(list(improvement))
    for panel, (p_points, p_cis) in improvement.items():
        fig, ax = plt.subplots(figsize=(4.2, 0.45 * len(p_points) + 1.0))
        plot_utils.plot_probability_of_improvement(
            p_points, {k: np.ravel(v) for k, v in p_cis.items()}, ax=ax
        )
        ax.set_title(f"{experiment}, {panel}", fontsize=9)
        path = out / f"improvement_{stem}_{panel_stem[panel]}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        lines.append(f"  ![P(X > FO-PPO) on {panel}]({path.name})")
    return lines
