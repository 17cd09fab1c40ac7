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
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The CLI imports this module for every command and the rl layer imports torch, so
# imports from crop_marl.rl stay inside the functions that train or load a model.
from .. import __version__
from ..rl.checks import path_labels
from ..rl.rundir import RunDir
from .claims import check_all
from .reference import Comparison, published_curves
from .report_compare import COMPARE_CAPTION, finals_beside
from .report_figures import (
    UNREADABLE_MODEL,
    experiment_heatmaps,
    heatmap_panels,
    plot_curves,
    unreadable,
)
from .report_rliable import rliable_section
from .report_runs import stems
from .report_tables import (
    SUCCESS_INTRO,
    arms_section,
    authors_summary,
    authors_table,
    claims_section,
    experiment_table,
    methods_section,
    not_evaluable,
    protocol_line,
    software_line,
    success_table,
)
from .results import (
    VALIDATION,
    RunData,
    group,
    load_run,
    load_runs,
    write_finals_csv,
)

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


def _spec(root: Path) -> dict[str, Any]:
    """The sweep's resolved spec (``root/spec.json``), or {} when there is none to read."""
    try:
        data = json.loads((root / "spec.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def report_title(root: Path, claims: bool) -> str:
    """What the report is about: the paper's reproduction when it checks the paper's claims,
    else the sweep's own name (its spec's, or the folder's)."""
    name = str(_spec(root).get("name") or root.name)
    if claims:
        return f"CROP reproduction report ({name})"
    return f"{name}: report"


def spec_description(root: Path) -> list[str]:
    """The spec's one-line description as the report's first paragraph (none without one)."""
    description = _spec(root).get("description")
    return [f"*{description}*", ""] if isinstance(description, str) and description else []


def _set_name(root: Path) -> str:
    """A sweep folder's name for tables: the folder's, with its spec's name when that differs
    (the same spec swept twice, e.g. by two trainers, must not share a column title)."""
    try:
        spec = str(json.loads((root / "spec.json").read_text())["name"])
    except (OSError, ValueError, KeyError, TypeError):
        return root.name
    return root.name if spec == root.name else f"{root.name} (spec {spec})"


def _set_names(roots: Sequence[Path]) -> list[str]:
    """:func:`_set_name` of each sweep folder; a name two folders share becomes their paths as
    given, so that no two columns (or finals.csv sets) read alike.

    Raises:
        ValueError: the same folder given twice.
    """
    seen = [r.resolve() for r in roots]
    twice = next((r for i, r in enumerate(roots) if seen[i] in seen[:i]), None)
    if twice is not None:
        raise ValueError(f"report: {twice} is given twice (as the report's folder or --compare)")
    names = [_set_name(r) for r in roots]
    return [str(r) if names.count(n) > 1 else n for r, n in zip(roots, names, strict=True)]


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
    verdicts stand beside this one's, and whose experiments' finals stand beside each of this
    one's (:func:`crop_marl.experiments.report_compare.finals_beside`). ``analysis`` is a Markdown
    file written by a person (what the numbers mean), included after the claims as it is.
    ``arms`` adds one table per shared panel with every experiment side by side (an ablation's
    arms). Runs that cannot be read, and ``heatmap_runs`` that are not finished runs, are left out
    and named in the report's notes (and passed to ``on_note``).

    Returns:
        The path of report.md.

    Raises:
        FileNotFoundError: no run directories under ``root``.
    """
    root = Path(root)
    own_name, *other_names = _set_names([root, *map(Path, compare)])
    out = Path(out) if out is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    runs, problems = load_runs(root)
    finished = [r for r in runs if r.finished]
    grouped = group(finished)
    unfinished = group(r for r in runs if not r.finished)
    results = check_all(finished)
    other_sets: list[tuple[str, list[RunData]]] = []  # (name, finished runs) of each --compare
    for other, name in zip(compare, other_names, strict=True):
        other_runs, other_problems = load_runs(other)
        problems += [f"{other}: {p}" for p in other_problems]
        other_sets.append((name, [r for r in other_runs if r.finished]))
    others = [(name, check_all(rs)) for name, rs in other_sets]
    other_groups = [(name, group(rs)) for name, rs in other_sets]
    finals_csv = write_finals_csv([(own_name, finished), *other_sets], out / "finals.csv")
    comparisons: list[Comparison] = []

    md = [
        f"# {report_title(root, claims)}",
        "",
        *spec_description(root),
        f"Runs in `{root}`: {len(runs)} ({len(finished)} finished, {len(runs) - len(finished)} "
        f"not). Made {time.strftime('%Y-%m-%d %H:%M')} by crop-marl {__version__} from the run "
        f"directories alone ({', '.join(RunDir.READ_BY_REPORTS)}). Every finished run's final "
        f"return and success on each env{' (of every set compared)' if compare else ''}: "
        f"[`{finals_csv.name}`]({finals_csv.name}).",
        "",
    ]
    if software := software_line(runs):
        md += [software, ""]
    if claims:
        md += claims_section(own_name, results, others)
    if analysis is not None:
        md += [Path(analysis).read_text(encoding="utf-8").rstrip(), ""]
    if arms:
        md += arms_section(grouped, _experiment_order(root, list(grouped)))
    notes: list[str] = []
    stem = stems(list(grouped))
    for experiment in _experiment_order(root, list(grouped)):
        methods = grouped[experiment]
        exp_runs = [r for rs in methods.values() for r in rs]
        last = int(max(r.last_step for r in exp_runs))
        curves = plot_curves(experiment, methods, out / f"curves_{stem[experiment]}.png")
        md += [
            f"## {experiment}",
            "",
            protocol_line(methods),
            "",
            f"![learning curves of {experiment}]({curves.name})",
            "",
            f"*Figure: {experiment} learning curves. "
            + CURVE_CAPTION.format(last=last)
            + (AUTHORS_CAPTION if published_curves(exp_runs, VALIDATION) else "")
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
        for name, other_grouped in other_groups:
            beside = finals_beside(f"`{name}`", methods, other_grouped.get(experiment, {}))
            if beside:
                md += [COMPARE_CAPTION.format(name=name), "", *beside, ""]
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
                experiment, methods, out / f"heatmaps_{stem[experiment]}.png", trust_pickle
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
        labels = path_labels(heatmap_runs)  # expA/R and expB/R: one file each
        run_stem, drawn = stems(labels), set()
        for run_dir, run_label in zip(heatmap_runs, labels, strict=True):
            if run_label in drawn:  # the same run twice
                continue
            drawn.add(run_label)
            try:
                run = load_run(run_dir)
                if not run.finished:
                    raise FileNotFoundError(f"{run_dir} is not a finished run (no 'done' marker)")
                panels, n = heatmap_panels(run, "all", trust_pickle=trust_pickle)
            except (OSError, ValueError) as err:
                notes.append(f"{UNREADABLE_MODEL}{run_dir}: {unreadable(err)}")
                continue
            notes += n
            if panels:
                path = save_action_maps(panels, out / f"heatmap_{run_stem[run_label]}.png")
                md += [
                    f"![action heatmaps of {Path(run_dir).name}]({path.name})",
                    "",
                    f"*Figure: greedy actions of `{run_dir}` on its training and evaluating envs.*",
                    "",
                ]
    if comparisons and claims:
        # a paper report: after the claims (and analysis), before the experiments
        at = md.index("## " + _experiment_order(root, list(grouped))[0])
        md[at:at] = authors_summary(comparisons)
    elif comparisons:  # another sweep: a side note after its own experiments
        md += authors_summary(comparisons)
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
        "verdicts stand beside this one's, and its experiments' final returns beside each of "
        "this one's with a permutation p-value per gap; repeatable",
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


__all__ = ["add_parser", "build_report", "cmd_report"]
