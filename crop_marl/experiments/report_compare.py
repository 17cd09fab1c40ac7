"""Two run sets' final returns side by side, method by method (``crop-marl report --compare``).

The same experiment run twice — under another protocol, trainer or arithmetic — gives other
seeds' worth of numbers. For every method and return both sets have, :func:`finals_beside` gives
each set's mean over seeds, the gap between them with its 95% t-interval, and the p-value of a
permutation test: the share of relabellings of the seeds between the two sets whose gap is at
least as large in absolute value. When both sets ran the same seeds, each seed's pair of finals is
kept together (the test swaps within a pair; the interval is the paired one), which is sharper
where a method's finals follow the seed more than the set; otherwise the seeds are pooled and
relabelled (and the interval is Welch's). A small p says the sets differ by more than their
seeds do; a large one says the test cannot tell their gap from the seeds' spread: the interval
says how large a gap it leaves possible.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .report_runs import eval_labels, label, order_methods
from .report_tables import fmt_mean_ci
from .results import VALIDATION, RunData, mean_ci, ret, t_critical

PERMUTATIONS = 9_999
"""Random relabellings behind each p-value; the test is exact (every relabelling) when there are
no more distinct ones than this (5 + 5 pooled seeds have 252, 8 pairs 256; 8 + 8 pooled 12,870)."""
PERMUTATION_SEED = 0
"""Seeds the relabellings, so a report made twice gives the same p-values."""

COMPARE_CAPTION = (
    "Final returns beside `{name}` (the same experiment there): mean ± 95% t-interval over seeds "
    "in each set; *Gap*: here minus there, with its 95% t-interval; *p*: a permutation test of "
    f"the gap ({PERMUTATIONS:,} relabellings of the seeds between the two sets, or all of them "
    "when fewer; *paired*: both sets ran these seeds, and each seed's two finals stay together). "
    "With no real gap, about one row in twenty is expected below 0.05."
)


@dataclass(frozen=True)
class Gap:
    """``here − there`` for one method and return.

    Attributes:
        gap: the difference of the two sets' means over seeds.
        half: the half-width of its 95% t-interval (NaN with fewer than 2 values on a side).
        p: the permutation p-value of ``|gap|`` (NaN when there is nothing to relabel).
        paired: whether both sets had the same seeds, compared seed by seed.
        n_here, n_there: the finite finals on each side.
    """

    gap: float
    half: float
    p: float
    paired: bool
    n_here: int
    n_there: int


def _abs_mean_gap(x: NDArray[np.float64], y: NDArray[np.float64], axis: int) -> NDArray[np.float64]:
    return np.abs(np.mean(x, axis=axis) - np.mean(y, axis=axis))


def _welch_half(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return 0.0
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return t_critical(max(1, math.floor(df))) * se  # floor: the wider interval


def mean_gap(
    here: Mapping[int, float], there: Mapping[int, float], permutations: int = PERMUTATIONS
) -> Gap:
    """The gap between two sets' finals, each given as seed → final (non-finite ones left out).

    Paired when both sides have finite finals for exactly the same seeds (at least 2); pooled
    otherwise. ``p`` and ``half`` are NaN with fewer than 2 values on a side; ``p`` is NaN too when
    there is nothing to relabel: every value the same (paired: each pair's two finals equal).
    """
    from scipy.stats import permutation_test  # the train extra's; the CLI imports this module

    a_by_seed = {s: float(v) for s, v in here.items() if math.isfinite(v)}
    b_by_seed = {s: float(v) for s, v in there.items() if math.isfinite(v)}
    paired = len(a_by_seed) >= 2 and a_by_seed.keys() == b_by_seed.keys()
    seeds = sorted(a_by_seed)
    a = np.array([a_by_seed[s] for s in seeds] if paired else list(a_by_seed.values()))
    b = np.array([b_by_seed[s] for s in seeds] if paired else list(b_by_seed.values()))
    nan = math.nan
    if len(a) == 0 or len(b) == 0:
        return Gap(nan, nan, nan, paired, len(a), len(b))
    gap = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return Gap(gap, nan, nan, paired, len(a), len(b))
    if paired:
        half = float(mean_ci(a - b)[1])
        spread = bool(np.any(a != b))  # swapping within pairs changes nothing only if all equal
    else:
        half = _welch_half(a, b)
        spread = np.ptp(np.concatenate([a, b])) > 0
    if not spread:
        return Gap(gap, half, nan, paired, len(a), len(b))
    result = permutation_test(
        (a, b),
        _abs_mean_gap,
        permutation_type="samples" if paired else "independent",
        vectorized=True,
        n_resamples=permutations,
        alternative="greater",
        rng=np.random.default_rng(PERMUTATION_SEED),
    )
    return Gap(gap, half, float(result.pvalue), paired, len(a), len(b))


def _p(p: float) -> str:
    """Two decimals, three below 0.1 (so 0.046 and 0.054 are told apart); — for no test."""
    if math.isnan(p):
        return "—"
    return f"{p:.3f}" if p < 0.1 else f"{p:.2f}"


def _gap_cell(g: Gap) -> str:
    return f"{g.gap:+.1f}" if math.isnan(g.half) else f"{g.gap:+.1f} ± {g.half:.1f}"


def finals_beside(
    name: str, methods: dict[str, list[RunData]], theirs: dict[str, list[RunData]]
) -> list[str]:
    """Markdown rows of each method's finals here beside ``theirs`` (the set called ``name``).

    One row per method and return (Validation, then each evaluating env) both sets have: both
    means ± 95% t-intervals over seeds, the gap with its interval and its permutation p-value
    (:func:`mean_gap`). Empty when they share none.
    """
    head = ["Method", "Return", "Seeds", "Here", name, "Gap", "p"]
    rows = []
    for m in order_methods([m for m in methods if m in theirs]):
        for x in [VALIDATION, *eval_labels({m: methods[m]})]:
            here = {r.seed: r.final(ret(x)) for r in methods[m]}
            there = {r.seed: r.final(ret(x)) for r in theirs[m]}
            g = mean_gap(here, there)
            if g.n_here == 0 or g.n_there == 0:
                continue
            rows.append(
                [
                    f"{label(m)} (`{m}`)",
                    "Validation" if x == VALIDATION else f"{x} Evaluation",
                    f"{g.n_here}, paired" if g.paired else f"{g.n_here} / {g.n_there}",
                    fmt_mean_ci(list(here.values())),
                    fmt_mean_ci(list(there.values())),
                    _gap_cell(g),
                    _p(g.p),
                ]
            )
    if not rows:
        return []
    table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return table + ["| " + " | ".join(row) + " |" for row in rows]
