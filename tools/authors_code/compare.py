"""The authors' code beside this package on C3: writes examples/reports/authors_code/report.md.

Run with this project's venv (it reads our run directories through ``crop_marl.experiments``)::

    python tools/authors_code/compare.py \\
        --authors examples/reports/authors_code/authors_runs.csv \\
        --ours batched=runs/authors_code_batched --ours sb3=runs/authors_code_sb3 \\
        --check RUNS/check.json --analysis tools/authors_code/analysis.md \\
        --out examples/reports/authors_code

``--authors`` is the per-seed CSV ``run_authors.py read`` wrote from the authors' logs; each
``--ours LABEL=DIR`` a sweep of examples/specs/authors_code.toml. Our runs' per-seed figures go to
``ours_runs.csv`` in the same columns. A seed *keeps the goal on the shift* when its final
HoleyGridShift return is at least 38 (the paper's shift threshold), for both codes alike.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

from crop_marl.experiments.results import clopper_pearson, load_runs, median_steps

OBSERVATIONS = ["full", "radius", "action", "object"]
LABELS = {"full": "Full", "radius": "Radius", "action": "Action", "object": "Object"}
SOLVED, SHIFT_SOLVED = 40.0, 38.0
FIELDS = [
    "seed",
    "observation",
    "steps_to_40",
    "final_step",
    "final_validation",
    "final_shift",
    "final_target",
    "keeps_goal",
]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def our_rows(root: Path) -> list[dict[str, object]]:
    """Per-seed rows of one of our sweeps' finished runs, in the authors' columns."""
    runs, problems = load_runs(root)
    if problems:
        raise ValueError(f"{root}: unreadable runs: {problems}")
    rows: list[dict[str, object]] = []
    for r in runs:
        obs = r.method.removesuffix("-ppo")
        if obs not in OBSERVATIONS or not r.finished:  # a sweep still running: finished runs only
            continue
        steps = r.steps_to(SOLVED)
        shift = r.final("HoleyGridShift/return")
        rows.append(
            {
                "seed": r.seed,
                "observation": obs,
                "steps_to_40": "" if math.isinf(steps) else int(steps),
                "final_step": int(r.last_step),
                "final_validation": r.final("validation/return"),
                "final_shift": shift,
                "final_target": r.final("HoleyGridTarget/return"),
                "keeps_goal": int(shift >= SHIFT_SOLVED),
            }
        )
    rows.sort(key=lambda x: (OBSERVATIONS.index(str(x["observation"])), int(x["seed"])))  # type: ignore[call-overload]
    return rows


def fisher_two_sided(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact p-value of k1/n1 against k2/n2 (the tables no likelier than this)."""
    total, ks = n1 + n2, k1 + k2
    lo, hi = max(0, ks - n2), min(ks, n1)

    def prob(a: int) -> float:
        return math.comb(n1, a) * math.comb(n2, ks - a) / math.comb(total, ks)

    p0 = prob(k1)
    return min(1.0, sum(prob(a) for a in range(lo, hi + 1) if prob(a) <= p0 * (1 + 1e-9)))


def stats(rows: Sequence[dict[str, object]], obs: str) -> dict[str, float | int]:
    """k, n, the exact 95% interval, median steps to 40 (inf: never), mean final returns."""
    mine = [r for r in rows if r["observation"] == obs]
    n = len(mine)
    k = sum(int(float(str(r["keeps_goal"]))) for r in mine)
    steps = [
        math.inf if r["steps_to_40"] in ("", None) else float(str(r["steps_to_40"])) for r in mine
    ]
    out: dict[str, float | int] = {"k": k, "n": n}
    if n:
        out["low"], out["high"] = clopper_pearson(k, n)
        out["median_steps"] = median_steps(steps)
        out["never"] = sum(math.isinf(s) for s in steps)
        for key in ("final_validation", "final_shift", "final_target"):
            out[key] = sum(float(str(r[key])) for r in mine) / n
        out["target_k"] = sum(float(str(r["final_target"])) >= SHIFT_SOLVED for r in mine)
    return out


def cell(s: dict[str, float | int]) -> str:
    if not s["n"]:
        return "—"
    return f"{s['k']}/{s['n']} [{s['low']:.2f}, {s['high']:.2f}]"


def steps_cell(s: dict[str, float | int]) -> str:
    if not s["n"]:
        return "—"
    m = s["median_steps"]
    text = "never" if math.isinf(m) else f"{m:,.0f}"
    return text + (f" ({s['never']} never)" if s["never"] else "")


def report(
    sources: dict[str, list[dict[str, object]]], check: dict[str, object] | None, analysis: str
) -> str:
    names = list(sources)
    table = {name: {o: stats(rows, o) for o in OBSERVATIONS} for name, rows in sources.items()}
    lines = [
        "# C3 beside the authors' own code",
        "",
        "HoleyGrid, PPO, stop at a Validation Return of 40 (at most 1M steps), evaluated on "
        "HoleyGridShift (the authors' `Obstacle`, their `evaluation-0`) and HoleyGridTarget "
        "(`Target`, `evaluation-1`). A seed **keeps the goal on the shift** when its final "
        "HoleyGridShift return (the evaluation logged when the stop rule ended training) is at "
        "least 38, the paper's shift threshold. Intervals: exact (Clopper–Pearson) 95% "
        "intervals of the share of seeds, from `crop_marl.experiments.results.clopper_pearson`. "
        "How it was made: [tools/authors_code/README.md](../../../tools/authors_code/README.md); "
        "per-seed values: [authors_runs.csv](authors_runs.csv), [ours_runs.csv](ours_runs.csv).",
        "",
        "## Seeds that keep the goal on HoleyGridShift",
        "",
        "| Observation | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for o in OBSERVATIONS:
        lines.append(f"| {LABELS[o]} | " + " | ".join(cell(table[n][o]) for n in names) + " |")
    lines += [
        "",
        "## Median steps to a Validation Return of 40",
        "",
        "| Observation | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for o in OBSERVATIONS:
        lines.append(
            f"| {LABELS[o]} | " + " | ".join(steps_cell(table[n][o]) for n in names) + " |"
        )
    lines += [
        "",
        "## Mean final returns (validation / HoleyGridShift / HoleyGridTarget)",
        "",
        "| Observation | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for o in OBSERVATIONS:
        cells = []
        for n in names:
            s = table[n][o]
            cells.append(
                "—"
                if not s["n"]
                else f"{s['final_validation']:.1f} / {s['final_shift']:.1f} / "
                f"{s['final_target']:.1f} (Target ≥ 38: {s['target_k']}/{s['n']})"
            )
        lines.append(f"| {LABELS[o]} | " + " | ".join(cells) + " |")
    first = names[0]
    if len(names) > 1:
        lines += [
            "",
            f"## {first} against each of ours (two-sided Fisher exact test, keeps the goal)",
            "",
            "| Observation | " + " | ".join(names[1:]) + " |",
            "|---|" + "---|" * (len(names) - 1),
        ]
        for o in OBSERVATIONS:
            a = table[first][o]
            cells = []
            for n in names[1:]:
                b = table[n][o]
                if not (a["n"] and b["n"]):
                    cells.append("—")
                    continue
                pval = fisher_two_sided(int(a["k"]), int(a["n"]), int(b["k"]), int(b["n"]))
                cells.append(f"p = {pval:.2f}")
            lines.append(f"| {LABELS[o]} | " + " | ".join(cells) + " |")
    if check is not None:
        p, u = check["patched"], check["unpatched"]  # type: ignore[index]
        lines += [
            "",
            "## The patch check",
            "",
            f"{str(check['observation']).capitalize()}, seed {check['seed']}, run with and without "
            "the patch that skips the videos and heatmap figures (`run_authors.py check`, one "
            f"torch thread each, side by side): {check['values']} logged "
            f"`rewards/*` values across {len(check['tags'])} tags "  # type: ignore[arg-type]
            f"are {'identical' if check['identical'] else 'NOT identical'}. "
            f"Patched: steps to 40 {p['steps_to_40']}, final shift {p['final_shift']}; "  # type: ignore[index]
            f"unpatched: {u['steps_to_40']}, {u['final_shift']}.",  # type: ignore[index]
        ]
    if analysis:
        lines += ["", analysis.strip()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--authors", required=True, type=Path, help="run_authors.py read's CSV")
    p.add_argument("--authors-label", default="authors' code")
    p.add_argument("--ours", action="append", default=[], help="LABEL=SWEEP_DIR, repeatable")
    p.add_argument("--check", type=Path, help="run_authors.py check's check.json")
    p.add_argument("--analysis", type=Path, help="Markdown appended after the tables")
    p.add_argument("--out", required=True, type=Path)
    a = p.parse_args(argv)
    sources: dict[str, list[dict[str, object]]] = {a.authors_label: list(read_csv(a.authors))}
    ours: list[dict[str, object]] = []
    for spec in a.ours:
        label, _, root = spec.partition("=")
        rows = our_rows(Path(root))
        sources[f"crop_marl {label}"] = rows
        ours += [{"trainer": label, **r} for r in rows]
    a.out.mkdir(parents=True, exist_ok=True)
    if ours:
        with open(a.out / "ours_runs.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["trainer", *FIELDS])
            w.writeheader()
            w.writerows(ours)
    check = json.loads(a.check.read_text()) if a.check else None
    analysis = a.analysis.read_text() if a.analysis else ""
    (a.out / "report.md").write_text(report(sources, check, analysis))
    print(f"wrote {a.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
