"""Two run sets' final returns side by side, method by method (``crop-marl report --compare``).

The same experiment run twice — under another protocol, trainer or arithmetic — gives other
seeds' worth of numbers. For every method and return both sets have, the table gives each set's
mean over seeds and the p-value of a two-sided permutation test of the difference of the means:
how often relabelling the pooled seeds between the two sets gives a gap at least as large. A
small p says the two sets differ by more than their seeds do; a large one says the gap is the
size seeds alone make.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.stats import permutation_test

from .report_runs import eval_labels, label, order_methods
from .results import VALIDATION, RunData, mean_ci, ret

PERMUTATIONS = 9_999
"""Random relabellings behind each p-value (an exact test when the pooled seeds have fewer)."""
PERMUTATION_SEED = 0
"""Seeds the relabellings, so a report made twice gives the same p-values."""

COMPARE_CAPTION = (
    "Final returns beside `{name}` (the same experiment there): mean ± 95% t-interval over seeds "
    "in each set; *Gap*: here minus there; *p*: a two-sided permutation test of the gap ("
    f"{PERMUTATIONS:,} relabellings of the pooled seeds between the two sets). One row in twenty "
    "falls below 0.05 by seed chance alone."
)


def _mean_gap(x: NDArray[np.float64], y: NDArray[np.float64], axis: int) -> NDArray[np.float64]:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def mean_gap_p(
    ours: Sequence[float], theirs: Sequence[float], permutations: int = PERMUTATIONS
) -> float:
    """The two-sided permutation p-value of ``mean(ours) - mean(theirs)`` (NaNs left out);
    NaN when either side has fewer than 2 values or every value is the same."""
    a = np.asarray([v for v in ours if not math.isnan(v)], dtype=np.float64)
    b = np.asarray([v for v in theirs if not math.isnan(v)], dtype=np.float64)
    if len(a) < 2 or len(b) < 2 or np.ptp(np.concatenate([a, b])) == 0:
        return math.nan
    result = permutation_test(
        (a, b),
        _mean_gap,
        permutation_type="independent",
        vectorized=True,
        n_resamples=permutations,
        alternative="two-sided",
        rng=np.random.default_rng(PERMUTATION_SEED),
    )
    return float(result.pvalue)


def _mean_pm(values: list[float]) -> str:
    kept = [v for v in values if not math.isnan(v)]
    if not kept:
        return "—"
    mean, half = mean_ci(kept)
    return f"{mean:.1f}" if len(kept) < 2 else f"{mean:.1f} ± {half:.1f}"


def _p(p: float) -> str:
    """Two decimals, three below 0.1 (so 0.046 and 0.054 are told apart); — for no test."""
    if math.isnan(p):
        return "—"
    return f"{p:.3f}" if p < 0.1 else f"{p:.2f}"


def finals_beside(
    name: str, methods: dict[str, list[RunData]], theirs: dict[str, list[RunData]]
) -> list[str]:
    """Markdown rows: one per method and return (Validation, then each evaluating env) that both
    ``methods`` and ``theirs`` (the other set, called ``name``) have, with both means ± 95%
    t-intervals over seeds, the gap and its permutation p-value. Empty when they share none."""
    head = ["Method", "Return", "Seeds", "Here", name, "Gap", "p"]
    rows = []
    for m in order_methods([m for m in methods if m in theirs]):
        for x in [VALIDATION, *eval_labels({m: methods[m]})]:
            here = [r.final(ret(x)) for r in methods[m]]
            there = [r.final(ret(x)) for r in theirs[m]]
            if all(math.isnan(v) for v in here) or all(math.isnan(v) for v in there):
                continue
            gap = float(np.nanmean(here) - np.nanmean(there))
            p = mean_gap_p(here, there)
            rows.append(
                [
                    f"{label(m)} (`{m}`)",
                    "Validation" if x == VALIDATION else f"{x} Evaluation",
                    f"{len(here)} / {len(there)}",
                    _mean_pm(here),
                    _mean_pm(there),
                    f"{gap:+.1f}",
                    _p(p),
                ]
            )
    if not rows:
        return []
    table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return table + ["| " + " | ".join(row) + " |" for row in rows]
