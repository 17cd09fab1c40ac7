"""A report's tables as markdown lines: finals per method with t-intervals, success shares with
Clopper-Pearson intervals, the authors' final values against ours, the paper's claims, the
protocol, the software and trainers that made the runs.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from .claims import PAPER_SEEDS, RESAMPLES, ClaimResult
from .reference import Comparison, compare_final, curve_gap, published_curves
from .report_figures import plotted_curves
from .report_runs import eval_labels, label, observation_parts, order_methods
from .results import (
    VALIDATION,
    RunData,
    clopper_pearson,
    mean_ci,
    median_steps,
    ret,
    step_grid,
)


def fmt_mean_ci(values: Sequence[float]) -> str:
    """``mean ± half-width`` of the 95% t-interval over the values that are not NaN (the mean
    alone for one, — for none)."""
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
        row = [f"{label(m)} (`{m}`)", seeds, fmt_mean_ci([r.final(ret(VALIDATION)) for r in runs])]
        row += [fmt_mean_ci([r.final(ret(x)) for r in runs]) for x in labels]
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
                cell = f"{fmt_mean_ci([r.final(ret(panel)) for r in runs])} ({len(runs)})"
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
        theirs = published_curves(runs, panel)
        found = compare_final(env, panel, finals, budget, theirs)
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
    "or one of its methods has no finished run. Beside each verdict, *holds in N% of "
    f"resamples* is the share of {RESAMPLES:,} bootstrap resamples of the seeds (each "
    "method's seeds drawn with replacement, seeded) in which the claim holds: near 0% or 100% "
    "other seeds would give the same verdict; in between, the verdict is a toss-up over seeds."
)
DRAWS_INTRO = (
    f"With more than the paper's {PAPER_SEEDS} seeds per method, *in M% of {PAPER_SEEDS}-seed "
    f"draws* is the share of {RESAMPLES:,} draws of {PAPER_SEEDS} distinct seeds per method in "
    f"which the claim holds: how often a sweep of {PAPER_SEEDS} seeds would hold it."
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
    verdict = {"held": "**held**", "not held": "**not held**"}.get(c.status, c.status)
    if c.held_share is not None:
        verdict += f" (holds in {c.held_share:.0%} of resamples"
        if c.paper_seeds_share is not None:
            verdict += f"; in {c.paper_seeds_share:.0%} of {PAPER_SEEDS}-seed draws"
        verdict += ")"
    return verdict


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


def claims_section(
    name: str, results: list[ClaimResult], others: Sequence[tuple[str, list[ClaimResult]]] = ()
) -> list[str]:
    """The report's claims section: its heading, how to read it (the 8-seed draws explained only
    where a verdict shows them), and :func:`claims_table` of ``results`` (the set called
    ``name``) with ``others`` beside them."""
    md = ["## The paper's claims", "", CLAIMS_INTRO, ""]
    every = [*results, *(c for _, rs in others for c in rs)]
    if any(c.paper_seeds_share is not None for c in every):
        md += [DRAWS_INTRO, ""]
    if others:
        md += [
            f"*Measured* and *Verdict* are this report's runs (`{name}`); the columns after "
            "them are the same claims on " + ", ".join(f"`{n}`" for n, _ in others) + ".",
            "",
        ]
    return [*md, *claims_table(results, others), ""]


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
