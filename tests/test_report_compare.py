"""`crop-marl report --compare`'s finals side by side: the permutation p-value of a gap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crop_marl.experiments.report_compare import finals_beside, mean_gap_p
from crop_marl.experiments.results import RunData


def test_two_sets_that_do_not_overlap_get_the_exact_smallest_p():
    # 5 and 5 seeds: C(10, 5) = 252 relabellings, fewer than the 9,999 asked for, so the test
    # is exact; only the observed split and its mirror image are as far apart: p = 2 / 252
    assert mean_gap_p([1, 2, 3, 4, 5], [11, 12, 13, 14, 15]) == pytest.approx(2 / 252)


def test_the_same_values_in_both_sets_get_p_one():
    assert mean_gap_p([1.0, 5.0, 9.0], [9.0, 1.0, 5.0]) == pytest.approx(1.0)


def test_sets_drawn_from_one_distribution_fall_below_005_one_time_in_twenty():
    rng = np.random.default_rng(7)
    pairs = [(rng.normal(35, 6, 32), rng.normal(35, 6, 32)) for _ in range(200)]
    rate = np.mean([mean_gap_p(list(a), list(b), permutations=999) < 0.05 for a, b in pairs])
    assert 0.02 <= rate <= 0.09  # 5% ± 3 standard errors of 200 draws
    a, b = pairs[0]
    assert mean_gap_p(list(a), list(b + 10)) < 0.001  # a gap of 1.7 standard deviations


def test_nans_are_left_out_and_too_few_values_give_nan():
    assert mean_gap_p([1, 2, math.nan, 3, 4, 5], [11, 12, 13, 14, 15]) == pytest.approx(2 / 252)
    assert math.isnan(mean_gap_p([1.0], [2.0, 3.0]))
    assert math.isnan(mean_gap_p([2.0, 2.0], [2.0, 2.0]))  # nothing to relabel


def _runs(method: str, finals: list[float], maze7: list[float]) -> list[RunData]:
    return [
        RunData(
            "Mazes7",
            method,
            seed,
            "Mazes7",
            {
                "steps": np.array([0.0, 8192.0]),
                "validation/return": np.array([-100.0, v]),
                "Maze7/return": np.array([-100.0, e]),
            },
            eval_labels=("Maze7",),
        )
        for seed, (v, e) in enumerate(zip(finals, maze7, strict=True))
    ]


def test_finals_beside_gives_a_row_per_method_and_return_both_sets_have():
    here = {
        "radius-ppo": _runs("radius-ppo", [30, 31, 32, 33, 34], [39, 39, 39, 39, 39]),
        "full-ppo": _runs("full-ppo", [38, 38, 39, 39, 40], [-100] * 5),
    }
    there = {"radius-ppo": _runs("radius-ppo", [40, 41, 42, 43, 44], [39, 39, 39, 39, 39])}
    rows = finals_beside("`portable`", here, there)
    assert rows[0] == "| Method | Return | Seeds | Here | `portable` | Gap | p |"
    assert len(rows) == 4  # head, rule, Radius's Validation and Maze7; FO is only here
    validation, maze7 = rows[2], rows[3]
    assert validation.startswith("| Radius CROP (`radius-ppo`) | Validation | 5 / 5 | 32.0 ± ")
    assert validation.endswith("| -10.0 | 0.008 |")  # 2 / 252, three decimals below 0.1
    assert maze7.endswith("| Maze7 Evaluation | 5 / 5 | 39.0 ± 0.0 | 39.0 ± 0.0 | +0.0 | — |")
    assert finals_beside("x", here, {}) == []
