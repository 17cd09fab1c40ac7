"""crop_marl.experiments.claims: the paper's claims C1-C8 over synthetic metrics tables.

A "paper-like" table — numbers shaped like the paper's Figures 3 and 5 — holds every claim; each
test then changes one thing and checks the verdict moves to "not held" or "not run".
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from crop_marl.experiments import claims
from crop_marl.experiments.claims import (
    A2C,
    ACTION,
    CROPS,
    FO,
    HELD,
    NOT_HELD,
    NOT_RUN,
    OBJECT,
    RAD,
    RADIUS,
    check_all,
    curve_max,
    final_mean,
    find_experiment,
    steps_to_median,
)
from crop_marl.experiments.results import RunData, group

EVERY = 8192
SEEDS = range(8)


@pytest.fixture(autouse=True)
def few_resamples(monkeypatch):
    """The verdicts' seed resamples (claims.RESAMPLES, 1,000 in reports) cut to 50: enough for
    the shares' tests, and the rest of this file checks verdicts, not shares."""
    monkeypatch.setattr(claims, "RESAMPLES", 50)


def make_run(
    experiment: str,
    method: str,
    seed: int,
    env: str,
    eval_env: str,
    budget: int,
    validation,
    evaluation,
    stop_at: float | None = None,
    finished: bool = True,
) -> RunData:
    """A run evaluated every 8192 steps; ``validation``/``evaluation`` map a step to a return.

    With ``stop_at``, the run ends at the first evaluation whose validation reaches it.
    """
    steps, val, ev = [], [], []
    for s in range(0, budget + 1, EVERY):
        steps.append(s)
        val.append(validation(s))
        ev.append(evaluation(s))
        if stop_at is not None and val[-1] >= stop_at:
            break
    metrics = {
        "steps": np.array(steps, float),
        "validation/return": np.array(val, float),
        f"{eval_env}/return": np.array(ev, float),
    }
    return RunData(
        experiment,
        method,
        seed,
        env,
        metrics,
        budget=budget,
        stop=stop_at,
        eval_labels=(eval_env,),
        finished=finished,
    )


def step_fn(before: float, after: float, at: float):
    return lambda s: after if s >= at else before


def const(v: float):
    return lambda s: v


def holey(method: str, reach: float, shift_final: float, seed: int = 0) -> RunData:
    jitter = EVERY * (seed % 2)
    return make_run(
        "HoleyGrid",
        method,
        seed,
        "HoleyGrid",
        "HoleyGridShift",
        1_000_000,
        step_fn(-100, 42, reach + jitter),
        step_fn(-100, shift_final, reach + jitter),
        stop_at=40,
    )


def paper_like() -> list[RunData]:
    runs: list[RunData] = []
    for seed in SEEDS:
        # Figure 3: all solve HoleyGrid within 150k, Radius/Object in under half FO's steps
        runs += [
            holey(FO, 122_880, -52, seed),
            holey(RADIUS, 40_960, 40, seed),
            holey(OBJECT, 49_152, 40, seed),
            holey(ACTION, 98_304, 40, seed),
        ]
        # Figure 5a/b: Mazes7 -> Maze7, 200k
        m7 = {
            FO: (38, -90),
            RADIUS: (40, 40),
            ACTION: (30, 39),
            OBJECT: (37, 38),
            A2C: (-40, 35),
            RAD: (-30, 36),
        }
        for m, (val, ev) in m7.items():
            runs.append(
                make_run(
                    "Mazes7",
                    m,
                    seed,
                    "Mazes7",
                    "Maze7",
                    200_000,
                    step_fn(-100, val, 100_000),
                    step_fn(0, ev, 100_000),
                )
            )
        # Figure 5c/d: Maze11 -> Mazes11, 150k
        m11 = {
            FO: (29, -40),
            RADIUS: (30, -20),
            ACTION: (28, -5),
            OBJECT: (29, -45),
            A2C: (-95, -90),
            RAD: (-92, -95),
        }
        for m, (val, ev) in m11.items():
            reach = 131_072 if val > 20 else 0
            runs.append(
                make_run(
                    "Maze11",
                    m,
                    seed,
                    "Maze11",
                    "Mazes11",
                    150_000,
                    step_fn(-100, val, reach),
                    const(ev),
                )
            )
        # Figure 5e/f: Mazes11 -> Maze11, 300k
        ms11 = {
            FO: (-70, -60),
            RADIUS: (-10, 20),
            ACTION: (-60, -50),
            OBJECT: (-75, -70),
            A2C: (-99, -100),
            RAD: (-95, -98),
        }
        for m, (val, ev) in ms11.items():
            runs.append(
                make_run(
                    "Mazes11",
                    m,
                    seed,
                    "Mazes11",
                    "Maze11",
                    300_000,
                    step_fn(-100, val, 200_000),
                    step_fn(-100, ev, 200_000),
                )
            )
    return runs


def verdicts(runs) -> dict[str, str]:
    return {c.id: c.status for c in check_all(runs)}


def replace(runs, experiment, method, **changes):
    """Rebuild the runs of one (experiment, method) with new curves."""
    out = [r for r in runs if not (r.experiment == experiment and r.method == method)]
    template = next(r for r in runs if r.experiment == experiment and r.method == method)
    for seed in SEEDS:
        kwargs = dict(
            experiment=experiment,
            method=method,
            seed=seed,
            env=template.env,
            eval_env=template.eval_labels[0],
            budget=template.budget,
            stop_at=template.stop,
        )
        kwargs.update(changes)
        out.append(make_run(**kwargs))
    return out


def test_paper_like_numbers_hold_every_claim():
    results = check_all(paper_like())
    assert [c.id for c in results] == [f"C{i}" for i in range(1, 9)]
    assert {c.id: c.status for c in results} == {f"C{i}": HELD for i in range(1, 9)}
    for c in results:
        assert c.measured and c.rule and c.paper_numbers and c.notes == []


def test_measured_numbers_are_the_operationalisation():
    by_id = {c.id: c for c in check_all(paper_like())}
    c1 = by_id["C1"]
    # seeds alternate between reaching at `reach` and one evaluation later: median in between
    assert c1.values[FO] == pytest.approx(122_880 + EVERY / 2)
    assert c1.values[RADIUS] == pytest.approx(40_960 + EVERY / 2)
    assert "median steps to 40" in c1.measured and "full-ppo 127.0k" in c1.measured
    assert by_id["C3"].values[FO] == -52 and by_id["C3"].values[RADIUS] == 40
    assert by_id["C2"].values[f"{RADIUS}/ratio"] == pytest.approx(45_056 / 126_976)
    assert by_id["C6"].values[f"{RADIUS}/peak"] == 30
    assert by_id["C8"].values[f"{RADIUS}/evaluation"] == 20
    assert by_id["C1"].experiment == "HoleyGrid" and by_id["C8"].experiment == "Mazes11"


@pytest.mark.parametrize(
    ("claim", "experiment", "method", "changes"),
    [
        # C1: Action needs 200k steps to 40
        (
            "C1",
            "HoleyGrid",
            ACTION,
            {"validation": step_fn(-100, 42, 200_000), "evaluation": const(40)},
        ),
        # C2: Object only 30% faster than FO (ratio 0.7 > 0.6)
        (
            "C2",
            "HoleyGrid",
            OBJECT,
            {"validation": step_fn(-100, 42, 86_016), "evaluation": const(40)},
        ),
        # C3: FO happens to generalise (-40 > -50)
        (
            "C3",
            "HoleyGrid",
            FO,
            {"validation": step_fn(-100, 42, 122_880), "evaluation": const(-40)},
        ),
        # C3: Object misses the shift's threshold
        (
            "C3",
            "HoleyGrid",
            OBJECT,
            {"validation": step_fn(-100, 42, 49_152), "evaluation": const(36)},
        ),
        # C4: RAD learns Mazes7 after all
        ("C4", "Mazes7", RAD, {"validation": const(10), "evaluation": const(30)}),
        # C4: exactly -20 is not "< -20"
        ("C4", "Mazes7", A2C, {"validation": const(-20), "evaluation": const(30)}),
        # C5: FO keeps generalising to Maze7
        ("C5", "Mazes7", FO, {"validation": const(38), "evaluation": const(-10)}),
        # C6: FO-PPO only gets near optimal after 140k
        ("C6", "Maze11", FO, {"validation": step_fn(-100, 29, 147_456), "evaluation": const(-40)}),
        # C6: A2C learns something
        ("C6", "Maze11", A2C, {"validation": const(-50), "evaluation": const(-90)}),
        # C7: Radius generalises best
        (
            "C7",
            "Maze11",
            RADIUS,
            {"validation": step_fn(-100, 30, 131_072), "evaluation": const(0)},
        ),
        # C8: Object also exceeds -50
        ("C8", "Mazes11", OBJECT, {"validation": const(-30), "evaluation": const(-70)}),
        # C8: Radius's Evaluation on Maze11 only 5
        ("C8", "Mazes11", RADIUS, {"validation": const(-10), "evaluation": const(5)}),
    ],
)
def test_a_broken_number_fails_its_claim(claim, experiment, method, changes):
    runs = replace(paper_like(), experiment, method, **changes)
    v = verdicts(runs)
    assert v[claim] == NOT_HELD
    assert sum(s == NOT_HELD for s in v.values()) >= 1
    assert all(s != NOT_RUN for s in v.values())


def test_a_missing_method_means_not_run():
    runs = [r for r in paper_like() if not (r.experiment == "Mazes7" and r.method == RAD)]
    v = verdicts(runs)
    assert v["C4"] == NOT_RUN  # needs RAD
    assert v["C5"] == HELD  # does not
    c4 = next(c for c in check_all(runs) if c.id == "C4")
    assert "rad-ppo" in c4.measured


def test_optional_methods_are_compared_only_when_run():
    # C7 needs the four PPO methods; without RAD and A2C it still runs, with them they count
    runs = [r for r in paper_like() if not (r.experiment == "Maze11" and r.method in (RAD, A2C))]
    v = verdicts(runs)
    assert v["C7"] == HELD and v["C6"] == NOT_RUN
    runs = replace(paper_like(), "Maze11", RAD, validation=const(-90), evaluation=const(20))
    assert verdicts(runs)["C7"] == NOT_HELD


def test_a_missing_experiment_means_not_run():
    runs = [r for r in paper_like() if r.env != "Mazes11"]
    v = verdicts(runs)
    assert v["C8"] == NOT_RUN and v["C1"] == HELD
    c8 = next(c for c in check_all(runs) if c.id == "C8")
    assert "Mazes11" in c8.measured and c8.experiment is None
    assert set(verdicts([]).values()) == {NOT_RUN}


def test_unfinished_runs_do_not_count():
    runs = [
        RunData(**{**r.__dict__, "finished": False})
        if r.method == ACTION and r.env == "HoleyGrid"
        else r
        for r in paper_like()
    ]
    v = verdicts(runs)
    assert v["C1"] == NOT_RUN and v["C3"] == NOT_RUN
    assert v["C2"] == HELD  # needs FO, Radius and Object only


def test_experiments_are_found_by_env_and_eval_env_not_by_folder_name():
    runs = paper_like()
    for r in runs:
        r.experiment = "exp-" + r.experiment.lower()
    assert set(verdicts(runs).values()) == {HELD}
    # an experiment on the same env but without the claim's evaluating env does not count
    for r in runs:
        if r.env == "Mazes11":
            r.eval_labels = ("Maze9",)
    assert verdicts(runs)["C8"] == NOT_RUN


def test_the_paper_budget_is_preferred_and_other_budgets_are_noted():
    runs = paper_like()
    # a quick check of Mazes7 at 5% of the budget beside the full one
    quick = [
        make_run("Mazes7-quick", m, s, "Mazes7", "Maze7", 10_000, const(-100), const(-100))
        for m in (FO, RADIUS, ACTION, OBJECT, A2C, RAD)
        for s in range(2)
    ]
    name, _ = find_experiment(group(runs + quick), "Mazes7", "Maze7")
    assert name == "Mazes7"
    only_quick = [r for r in runs if r.env != "Mazes7"] + quick
    c4 = next(c for c in check_all(only_quick) if c.id == "C4")
    assert c4.experiment == "Mazes7-quick" and c4.status == NOT_HELD
    assert any("budget 10,000" in n and "200,000" in n for n in c4.notes)
    assert any("2 seeds" in n for n in c4.notes)


def test_c2_when_fo_never_reaches_40():
    runs = replace(paper_like(), "HoleyGrid", FO, validation=const(-100), evaluation=const(-100))
    v = verdicts(runs)
    assert v["C2"] == HELD and v["C1"] == NOT_HELD
    runs = replace(runs, "HoleyGrid", RADIUS, validation=const(-100), evaluation=const(-100))
    assert verdicts(runs)["C2"] == NOT_HELD


def test_helpers():
    a = make_run("e", FO, 0, "HoleyGrid", "X", 40_000, step_fn(-100, 42, 16_384), const(0))
    b = make_run("e", FO, 1, "HoleyGrid", "X", 40_000, const(-100), const(0))
    c = make_run("e", FO, 2, "HoleyGrid", "X", 40_000, step_fn(-100, 42, 32_768), const(0))
    assert a.steps_to(40) == 16_384 and math.isinf(b.steps_to(40))
    assert steps_to_median([a, c], 40) == (16_384 + 32_768) / 2
    assert math.isinf(steps_to_median([a, b, b], 40))  # most never reached it
    assert steps_to_median([a, b, c], 40) == 32_768
    assert final_mean([a, b], "validation/return") == (42 - 100) / 2
    assert math.isnan(final_mean([a], "nope/return"))
    # curve_max: seed-mean at each step, max over steps <= until
    assert curve_max([a, c], "validation/return", 20_000) == (42 - 100) / 2
    assert curve_max([a, c], "validation/return", 40_000) == 42
    assert math.isnan(curve_max([a], "validation/return", -1))


def test_thresholds_are_named_constants():
    assert claims.HOLEY_SOLVED == 40 and claims.C1_MAX_STEPS == 150_000
    assert claims.C3_CROP_MIN == 38 and claims.C6_BY_STEP == 140_000
    # the rule text quotes the constants, so report and code cannot drift apart
    c6 = next(c for c in claims.CLAIMS if c.id == "C6")
    assert "≥ 28" in c6.rule and "140k" in c6.rule


def _fo_generalises_on(seeds: set[int]) -> list[RunData]:
    """paper_like with Mazes7's FO generalising to Maze7 (-10) on ``seeds``, failing (-100) on
    the others."""
    runs = [r for r in paper_like() if not (r.experiment == "Mazes7" and r.method == FO)]
    for seed in SEEDS:
        final = -10 if seed in seeds else -100
        runs.append(
            make_run(
                "Mazes7", FO, seed, "Mazes7", "Maze7", 200_000, const(38), step_fn(0, final, 1)
            )
        )
    return runs


def test_a_verdict_other_seeds_would_repeat_holds_in_every_resample():
    results = check_all(paper_like())
    assert {c.id: c.held_share for c in results} == {f"C{i}": 1.0 for i in range(1, 9)}
    v = {c.id: c for c in check_all(_fo_generalises_on(set(SEEDS)))}
    assert v["C5"].status == NOT_HELD and v["C5"].held_share == 0.0


def test_a_verdict_that_rests_on_few_seeds_holds_in_some_resamples_only():
    # FO's Maze7 mean: 3 of 8 seeds at -10, 5 at -100: -66.25 <= -50, held; a resample with
    # 5+ of the good seeds (mean -43.75 or more) does not hold
    runs = _fo_generalises_on({0, 1, 2})
    c5 = next(c for c in check_all(runs, resamples=1000) if c.id == "C5")
    assert c5.status == HELD
    # the exact share: P(binomial(8, 3/8) <= 4), the resamples in which FO's mean stays <= -50
    exact = sum(math.comb(8, k) * (3 / 8) ** k * (5 / 8) ** (8 - k) for k in range(5))
    assert 0.8 < exact < 0.95
    assert abs(c5.held_share - exact) < 0.05
    again = next(c for c in check_all(runs, resamples=1000) if c.id == "C5")
    assert again.held_share == c5.held_share  # seeded: the same report twice


def _mazes7_with_fo_generalising_on(good: int, seeds: int) -> list[RunData]:
    """Mazes7 only, ``seeds`` seeds of every C5 method; FO reaches -10 on Maze7 in its first
    ``good`` seeds and -100 in the rest, every CROP 38."""
    runs = []
    for seed in range(seeds):
        for m in (*CROPS, FO):
            final = 38 if m != FO else (-10 if seed < good else -100)
            runs.append(
                make_run("Mazes7", m, seed, "Mazes7", "Maze7", 200_000, const(38), const(final))
            )
    return runs


def test_more_seeds_than_the_papers_say_how_often_eight_of_them_hold_the_claim(monkeypatch):
    monkeypatch.setattr(claims, "RESAMPLES", 2000)
    # 32 seeds, FO generalising on 12: FO's Maze7 mean -66.25 <= -50, held. An 8-seed draw
    # holds it when FO's mean stays <= -50, that is with at most 4 of the 12 good seeds:
    # the hypergeometric P(X <= 4), X ~ H(32, 12, 8)
    c5 = next(c for c in check_all(_mazes7_with_fo_generalising_on(12, 32)) if c.id == "C5")
    assert c5.status == HELD
    exact = sum(math.comb(12, k) * math.comb(20, 8 - k) for k in range(5)) / math.comb(32, 8)
    assert 0.8 < exact < 0.95
    assert abs(c5.paper_seeds_share - exact) < 0.025
    # with replacement (the bootstrap) the 32 seeds back the verdict more firmly than 8 do
    assert c5.held_share > exact + 0.05
    # the paper's 8 seeds, or fewer: nothing to draw, and the table says only the resamples
    assert all(
        c.paper_seeds_share is None for c in check_all(_mazes7_with_fo_generalising_on(3, 8))
    )
    from crop_marl.experiments.report_tables import claims_table

    row = next(r for r in claims_table([c5]) if r.startswith("| **C5**"))
    assert f"of resamples; in {c5.paper_seeds_share:.0%} of 8-seed draws)" in row


def test_the_claims_section_explains_the_draws_only_where_a_verdict_shows_them():
    from crop_marl.experiments.report_tables import DRAWS_INTRO, claims_section

    eight = check_all(_mazes7_with_fo_generalising_on(3, 8))
    many = check_all(_mazes7_with_fo_generalising_on(12, 32))
    assert DRAWS_INTRO not in claims_section("a", eight)
    assert DRAWS_INTRO in claims_section("a", many)
    assert DRAWS_INTRO in claims_section("a", eight, [("b", many)])  # shown in b's column
    beside = claims_section("a", eight, [("b", many)])
    assert "this report's runs (`a`); the columns after them are the same claims on `b`." in (
        " ".join(beside)
    )


def test_an_eight_seed_draw_takes_distinct_seeds():
    # 9 seeds, FO generalising on 4: 8 distinct seeds hold 3 or 4 good ones, FO's mean -66.25 or
    # -55 <= -50, so every draw holds C5; a bootstrap resample draws 9 seeds with replacement
    # and fails with 6+ good ones (FO's mean -100 + 10 k > -50): P(Bin(9, 4/9) >= 6), about 16%
    c5 = next(c for c in check_all(_mazes7_with_fo_generalising_on(4, 9)) if c.id == "C5")
    assert c5.status == HELD and c5.paper_seeds_share == 1.0
    assert c5.held_share < 0.9
    # every seed good: FO's mean -10 > -50 in every draw
    c5 = next(c for c in check_all(_mazes7_with_fo_generalising_on(9, 9)) if c.id == "C5")
    assert c5.status == NOT_HELD and c5.paper_seeds_share == 0.0


def test_no_eight_seed_draws_unless_every_required_method_has_more_than_eight_seeds():
    for seeds in (3, 8):
        c5 = next(c for c in check_all(_mazes7_with_fo_generalising_on(1, seeds)) if c.id == "C5")
        assert c5.held_share is not None and c5.paper_seeds_share is None
    # one required method (Action) at 8 seeds, the others at 32
    runs = [
        r
        for r in _mazes7_with_fo_generalising_on(4, 32)
        if not (r.method == ACTION and r.seed >= 8)
    ]
    c5 = next(c for c in check_all(runs) if c.id == "C5")
    assert c5.paper_seeds_share is None
    assert "8/32 seeds per method (the paper: 8)" in c5.notes


def test_a_draw_of_no_seeds_is_refused():
    claim = next(c for c in claims.CLAIMS if c.id == "C5")
    methods = group(_mazes7_with_fo_generalising_on(1, 9))["Mazes7"]
    with pytest.raises(ValueError, match="draw must be at least 1 seed per method, got 0"):
        claims.held_share(claim, methods, draw=0)


def test_the_claims_table_prints_the_share_beside_the_verdict():
    from crop_marl.experiments.report_tables import claims_table

    rows = claims_table(check_all(_fo_generalises_on({0, 1, 2}), resamples=200))
    c5 = next(r for r in rows if r.startswith("| **C5**"))
    assert "**held** (holds in " in c5 and "% of resamples)" in c5
    c1 = next(r for r in rows if r.startswith("| **C1**"))
    assert "**held** (holds in 100% of resamples)" in c1
    unrun = claims_table(check_all([r for r in paper_like() if r.method != RAD], resamples=10))
    c4 = next(r for r in unrun if r.startswith("| **C4**"))
    assert c4.endswith("| not run |")
