"""`crop-marl report --compare`'s finals side by side: each gap, its interval and its p-value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crop_marl.experiments.report_compare import finals_beside, mean_gap
from crop_marl.experiments.results import RunData, t_critical


def _seeds(values, first: int = 0) -> dict[int, float]:
    return {first + i: float(v) for i, v in enumerate(values)}


def test_two_sets_of_other_seeds_that_do_not_overlap_get_the_exact_smallest_p():
    # 5 and 5 other seeds, pooled: C(10, 5) = 252 relabellings, fewer than the 9,999 asked
    # for, so the test is exact; only the observed split and its mirror image have a gap as
    # large: p = 2 / 252
    g = mean_gap(_seeds([1, 2, 3, 4, 5]), _seeds([11, 12, 13, 14, 15], first=5))
    assert not g.paired and g.gap == -10.0
    assert g.p == pytest.approx(2 / 252)
    # Welch's interval: both sides' variance 2.5 over 5, so a standard error of 1 and df = 8
    assert g.half == pytest.approx(t_critical(8))


def test_the_same_seeds_are_compared_pair_by_pair():
    # each seed's finals differ by 1 to 1.4: only keeping every pair or swapping every pair gives
    # a gap as large, 2 of the 2^5 = 32 swaps; pooled, the two sets overlap and p is large
    here, there = _seeds([1.0, 5.2, 9.4, 13.3, 17.1]), _seeds([0.0, 4.0, 8.0, 12.0, 16.0])
    g = mean_gap(here, there)
    assert g.paired and g.p == pytest.approx(2 / 32)
    # the paired interval: the differences' own t-interval
    assert g.half == pytest.approx(
        t_critical(4) * np.std([1.0, 1.2, 1.4, 1.3, 1.1], ddof=1) / 5**0.5
    )
    pooled = mean_gap(here, _seeds([0.0, 4.0, 8.0, 12.0, 16.0], first=5))
    assert not pooled.paired and pooled.p > 0.5


def test_the_same_values_in_both_sets_get_p_one():
    pooled = mean_gap(_seeds([1.0, 5.0, 9.0]), _seeds([9.0, 1.0, 5.0], first=3))
    assert not pooled.paired and pooled.p == pytest.approx(1.0)
    same = mean_gap(_seeds([1.0, 5.0, 9.0]), _seeds([1.0, 5.0, 9.0]))
    assert same.paired and same.gap == 0.0 and math.isnan(same.p)  # no pair to swap


def test_sets_drawn_from_one_distribution_fall_below_005_one_time_in_twenty():
    rng = np.random.default_rng(7)
    pairs = [(rng.normal(35, 6, 32), rng.normal(35, 6, 32)) for _ in range(200)]
    for first in (0, 32):  # the same seeds (paired) and other seeds (pooled)
        gaps = [mean_gap(_seeds(a), _seeds(b, first), permutations=999) for a, b in pairs]
        assert all(g.paired == (first == 0) for g in gaps)
        rate = np.mean([g.p < 0.05 for g in gaps])
        assert 0.02 <= rate <= 0.09  # 5% ± 3 standard errors of 200 draws
    a, b = pairs[0]
    assert mean_gap(_seeds(a), _seeds(b + 10)).p < 0.001  # a gap of 1.7 standard deviations


def test_nans_are_left_out_and_too_few_values_give_nan():
    with_nan = _seeds([1, 2, math.nan, 3, 4, 5])
    g = mean_gap(with_nan, _seeds([11, 12, 13, 14, 15], first=6))
    assert (g.n_here, g.n_there) == (5, 5) and g.p == pytest.approx(2 / 252)
    # a NaN on one side only: the seeds no longer match, so the sets are pooled
    assert not mean_gap(with_nan, _seeds([1, 2, 3, 3, 4, 5])).paired
    one = mean_gap(_seeds([1.0]), _seeds([2.0, 3.0], first=1))
    assert one.gap == -1.5 and math.isnan(one.p) and math.isnan(one.half)
    assert math.isnan(mean_gap(_seeds([2.0, 2.0]), _seeds([2.0, 2.0], first=2)).p)
    assert mean_gap({}, _seeds([1.0, 2.0])).n_here == 0
    infinite = mean_gap(_seeds([1.0, math.inf, 2.0, 3.0]), _seeds([1.0, 2.0, 3.0], first=4))
    assert infinite.n_here == 3 and infinite.gap == 0.0


def _runs(method: str, finals: list[float], maze7: list[float], first: int = 0) -> list[RunData]:
    return [
        RunData(
            "Mazes7",
            method,
            first + i,
            "Mazes7",
            {
                "steps": np.array([0.0, 8192.0]),
                "validation/return": np.array([-100.0, v]),
                "Maze7/return": np.array([-100.0, e]),
            },
            eval_labels=("Maze7",),
        )
        for i, (v, e) in enumerate(zip(finals, maze7, strict=True))
    ]


def test_finals_beside_gives_a_row_per_method_and_return_both_sets_have():
    here = {
        "radius-ppo": _runs("radius-ppo", [30, 31, 32, 33, 34], [39, 39, 39, 39, math.nan]),
        "full-ppo": _runs("full-ppo", [38, 38, 39, 39, 40], [-100] * 5),
    }
    there = {"radius-ppo": _runs("radius-ppo", [40, 41, 42, 43, 44], [39, 39, 39, 39, 39], first=5)}
    rows = finals_beside("`portable`", here, there)
    assert rows[0] == "| Method | Return | Seeds | Here | `portable` | Gap | p |"
    assert len(rows) == 4  # head, rule, Radius's Validation and Maze7; FO is only here
    validation, maze7 = rows[2], rows[3]
    assert validation.startswith("| Radius CROP (`radius-ppo`) | Validation | 5 / 5 | 32.0 ± ")
    assert validation.endswith("| -10.0 ± 2.3 | 0.008 |")  # 2 / 252, three decimals below 0.1
    # the NaN final is not counted, and nothing varies: no test
    assert maze7.endswith("| Maze7 Evaluation | 4 / 5 | 39.0 ± 0.0 | 39.0 ± 0.0 | +0.0 ± 0.0 | — |")
    same_seeds = {"radius-ppo": _runs("radius-ppo", [40, 41, 42, 43, 44], [39] * 5)}
    assert "| Validation | 5, paired |" in finals_beside("x", here, same_seeds)[2]
    assert finals_beside("x", here, {}) == []
