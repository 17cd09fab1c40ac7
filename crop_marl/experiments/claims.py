"""The paper's claims C1-C8 (docs/rules.md) as checks over measured runs.

Each claim is a pure function of :class:`crop_marl.experiments.results.RunData` tables — what a
sweep's run directories hold, or synthetic tables in tests — and gives a :class:`ClaimResult`:
**held**, **not held**, or **not run** (its experiment or one of its methods has no finished run),
with the measured numbers beside the paper's.

How each claim is made precise (the thresholds are the constants below):

- Method ids are the run method labels: ``full-ppo`` (FO), ``radius-ppo``, ``action-ppo``,
  ``object-ppo`` (the CROPs), ``rad-ppo`` (RAD), ``full-a2c`` (FO with A2C).
- An experiment is found by its training env and an evaluating env (C1-C3: HoleyGrid with
  HoleyGridShift; C4-C5: Mazes7 with Maze7; C6-C7: Maze11 with Mazes11; C8: Mazes11 with Maze11);
  of several, the one with the paper's budget, else the largest. A budget other than the paper's
  is noted beside the verdict.
- "Final" is the mean over seeds of each run's last evaluation; "steps to 40" is the median over
  seeds of the first evaluation step with Validation Return >= 40 (never counts as infinite).
- A verdict comes with how firmly the seeds back it (:func:`held_share`): the share of
  :data:`RESAMPLES` bootstrap resamples of the seeds (with replacement, each method's seeds of
  the experiment drawn on their own, a generator seeded per claim) in which the claim holds. A
  share near 0 or 1 is a verdict other seeds would repeat; one in between is a coin toss over
  seeds, which another machine's rounding may toss either way. With more seeds than the paper's
  8, a second share draws 8 distinct seeds per method instead: how often an 8-seed sweep would
  hold the claim.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .results import VALIDATION, RunData, group, held_curves, median_steps, ret, step_grid

HELD, NOT_HELD, NOT_RUN = "held", "not held", "not run"

FO, RADIUS, ACTION, OBJECT, RAD, A2C = (
    "full-ppo", "radius-ppo", "action-ppo", "object-ppo", "rad-ppo", "full-a2c",
)  # fmt: skip
CROPS = (RADIUS, ACTION, OBJECT)
PPO_METHODS = (FO, *CROPS)
ALL_METHODS = (*PPO_METHODS, RAD, A2C)

# C1, C2: HoleyGrid, early stop at 40, at most 1M steps
HOLEY_SOLVED = 40.0
"""The Validation Return that counts as solving HoleyGrid (optimal 42 − 2)."""
C1_MAX_STEPS = 150_000
"""C1: every method's median steps to 40 is at most this."""
C2_MAX_RATIO = 0.6
"""C2 "about 50% fewer steps": Radius's and Object's median steps to 40 <= this × FO's."""
# C3: HoleyGridShift
C3_FO_MAX = -50.0
"""C3: FO's final HoleyGridShift Evaluation Return stays at or below this."""
C3_CROP_MIN = 38.0
"""C3: each CROP's final HoleyGridShift Evaluation Return reaches this (the shift's threshold)."""
# C4, C5: Mazes7 -> Maze7, 200k steps
C4_GOOD_MIN = 35.0
"""C4 "≈ 40": FO-PPO's and Radius's final Validation Return at least this."""
C4_BAD_MAX = -20.0
"""C4 "< −20": FO-A2C's and RAD's final Validation Return below this."""
C5_CROP_MIN = 30.0
"""C5 "near 40": each CROP's final Maze7 Evaluation Return at least this."""
C5_FO_MAX = -50.0
"""C5 "falls toward −100": FO's final Maze7 Evaluation Return at most this."""
# C6, C7: Maze11 -> Mazes11, 150k steps
C6_GOOD_MIN = 28.0
"""C6 "near optimal (30)": the seed-mean Validation curve of the CROPs and FO-PPO reaches this..."""
C6_BY_STEP = 140_000
"""...at some evaluation at or before this step."""
C6_BAD_MAX = -80.0
"""C6 "near −100": FO-A2C's and RAD's final Validation Return at most this."""
# C8: Mazes11 -> Maze11, 300k steps
C8_VALIDATION_BAR = -50.0
"""C8: Radius's final Validation Return exceeds this and no other method's does."""
C8_RADIUS_EVAL_MIN = 10.0
"""C8 "≈ 20 Evaluation": Radius's final Maze11 Evaluation Return at least this."""

RESAMPLES = 1000
"""Bootstrap resamples of the seeds behind each verdict's share (:func:`held_share`)."""
RESAMPLE_SEED = 0
"""Seeds the resampling (with the claim's number), so a report made twice gives the same shares."""
PAPER_SEEDS = 8
"""Seeds per method in the paper; a run set with more also says how often this many would hold a
claim (:attr:`ClaimResult.paper_seeds_share`)."""

PAPER_BUDGETS = {"HoleyGrid": 1_000_000, "Mazes7": 200_000, "Maze11": 150_000, "Mazes11": 300_000}


@dataclass
class ClaimResult:
    """A claim's verdict.

    Attributes:
        id, setting, paper: the claim as docs/rules.md states it.
        rule: how it is checked here (the operationalisation, with its thresholds).
        status: "held", "not held" or "not run".
        measured: the measured numbers, in words.
        paper_numbers: the paper's numbers, in words.
        values: the measured numbers by name (e.g. ``"radius-ppo"``), for tests and tables.
        experiment: the experiment it was checked on.
        notes: caveats (a budget other than the paper's, few seeds, missing optional methods).
        held_share: the share of seed resamples in which the claim holds (:func:`held_share`);
            None when not run or not resampled.
        paper_seeds_share: when every method the claim requires has more seeds than the paper's
            :data:`PAPER_SEEDS`, the share of draws of that many distinct seeds per method in
            which the claim holds (how often an 8-seed sweep would hold it); None otherwise.
    """

    id: str
    setting: str
    paper: str
    rule: str
    paper_numbers: str
    status: str = NOT_RUN
    measured: str = ""
    values: dict[str, float] = field(default_factory=dict)
    experiment: str | None = None
    notes: list[str] = field(default_factory=list)
    held_share: float | None = None
    paper_seeds_share: float | None = None


Methods = dict[str, list[RunData]]


@dataclass(frozen=True)
class Claim:
    id: str
    setting: str
    paper: str
    rule: str
    paper_numbers: str
    env: str
    eval_env: str
    required: tuple[str, ...]
    judge: Callable[[Methods, str, ClaimResult], bool]


def fmt_steps(value: float) -> str:
    if math.isnan(value):
        return "—"
    if math.isinf(value):
        return "never"
    return f"{value / 1000:.1f}k"


def fmt_return(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.1f}"


def final_mean(runs: Sequence[RunData], key: str) -> float:
    """Mean over runs of each run's last value of ``key`` (NaN when none has it)."""
    values = [r.final(key) for r in runs if r.has(key)]
    return float(np.mean(values)) if values else math.nan


def steps_to_median(runs: Sequence[RunData], threshold: float) -> float:
    return median_steps(r.steps_to(threshold) for r in runs)


def curve_max(runs: Sequence[RunData], key: str, until: float) -> float:
    """Max of the seed-mean held curve of ``key`` over evaluation steps <= ``until``."""
    grid = step_grid(runs)
    grid = grid[grid <= until]
    if not len(grid):
        return math.nan
    mean = np.nanmean(held_curves(runs, key, grid), axis=0)
    return float(np.nanmax(mean))


def _finals(methods: Methods, names: Iterable[str], key: str, res: ClaimResult) -> dict[str, float]:
    out = {m: final_mean(methods[m], key) for m in names if m in methods}
    res.values.update(out)
    return out


def _describe(values: dict[str, float], fmt: Callable[[float], str] = fmt_return) -> str:
    return ", ".join(f"{m} {fmt(v)}" for m, v in values.items())


def _c1(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    steps = {m: steps_to_median(methods[m], HOLEY_SOLVED) for m in PPO_METHODS}
    res.values.update(steps)
    res.measured = "median steps to 40: " + _describe(steps, fmt_steps)
    return all(v <= C1_MAX_STEPS for v in steps.values())


def _c2(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    steps = {m: steps_to_median(methods[m], HOLEY_SOLVED) for m in (FO, RADIUS, OBJECT)}
    res.values.update(steps)
    fo = steps[FO]
    ratios = {
        m: (steps[m] / fo if math.isfinite(fo) else (0.0 if math.isfinite(steps[m]) else math.inf))
        for m in (RADIUS, OBJECT)
    }
    res.values.update({f"{m}/ratio": r for m, r in ratios.items()})
    res.measured = (
        "median steps to 40: "
        + _describe(steps, fmt_steps)
        + (
            "; ratio to FO: " + ", ".join(f"{m} {r:.2f}" for m, r in ratios.items())
            if math.isfinite(fo)
            else f"; {FO} never reached 40"
        )
    )
    return all(math.isfinite(steps[m]) and r <= C2_MAX_RATIO for m, r in ratios.items())


def _c3(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    finals = _finals(methods, PPO_METHODS, ret(eval_env), res)
    res.measured = f"final {eval_env} Evaluation: " + _describe(finals)
    return finals[FO] <= C3_FO_MAX and all(finals[m] >= C3_CROP_MIN for m in CROPS)


def _c4(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    finals = _finals(methods, (FO, RADIUS, A2C, RAD), ret(VALIDATION), res)
    res.measured = "final Validation: " + _describe(finals)
    good = all(finals[m] >= C4_GOOD_MIN for m in (FO, RADIUS))
    return good and all(finals[m] < C4_BAD_MAX for m in (A2C, RAD))


def _c5(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    finals = _finals(methods, (*CROPS, FO), ret(eval_env), res)
    res.measured = f"final {eval_env} Evaluation: " + _describe(finals)
    return all(finals[m] >= C5_CROP_MIN for m in CROPS) and finals[FO] <= C5_FO_MAX


def _c6(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    peaks = {m: curve_max(methods[m], ret(VALIDATION), C6_BY_STEP) for m in (*CROPS, FO)}
    res.values.update({f"{m}/peak": v for m, v in peaks.items()})
    bad = _finals(methods, (A2C, RAD), ret(VALIDATION), res)
    res.measured = (
        f"best seed-mean Validation by {C6_BY_STEP // 1000}k: "
        + _describe(peaks)
        + "; final Validation: "
        + _describe(bad)
    )
    return all(v >= C6_GOOD_MIN for v in peaks.values()) and all(
        v <= C6_BAD_MAX for v in bad.values()
    )


def _c7(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    finals = _finals(methods, ALL_METHODS, ret(eval_env), res)
    res.measured = f"final {eval_env} Evaluation: " + _describe(finals)
    others = [v for m, v in finals.items() if m != ACTION]
    return finals[ACTION] >= max(others)


def _c8(methods: Methods, eval_env: str, res: ClaimResult) -> bool:
    finals = _finals(methods, ALL_METHODS, ret(VALIDATION), res)
    evaluation = final_mean(methods[RADIUS], ret(eval_env))
    res.values[f"{RADIUS}/evaluation"] = evaluation
    res.measured = (
        "final Validation: "
        + _describe(finals)
        + f"; {RADIUS} final {eval_env} Evaluation {fmt_return(evaluation)}"
    )
    only = finals[RADIUS] > C8_VALIDATION_BAR and all(
        v <= C8_VALIDATION_BAR for m, v in finals.items() if m != RADIUS
    )
    return only and evaluation >= C8_RADIUS_EVAL_MIN


CLAIMS: tuple[Claim, ...] = (
    Claim("C1", "HoleyGrid train",
          "FO, Radius, Action, Object PPO all reach Validation ≥ 40 within 150k steps",
          f"each of {', '.join(PPO_METHODS)}: median steps to Validation ≥ {HOLEY_SOLVED:g} "
          f"≤ {C1_MAX_STEPS // 1000}k",
          "all four ≤ 150k (Fig. 3a)", "HoleyGrid", "HoleyGridShift", PPO_METHODS, _c1),
    Claim("C2", "HoleyGrid train", "Radius and Object need about 50% fewer steps to 40 than FO",
          f"median steps to {HOLEY_SOLVED:g} of {RADIUS} and of {OBJECT} ≤ {C2_MAX_RATIO:g} × "
          f"{FO}'s",
          "Radius, Object ≈ 0.5 × FO", "HoleyGrid", "HoleyGridShift", (FO, RADIUS, OBJECT), _c2),
    Claim("C3", "HoleyGridShift eval", "FO Evaluation stays ≤ −50; all three CROPs reach ≥ 38",
          f"final HoleyGridShift Evaluation: {FO} mean ≤ {C3_FO_MAX:g}, each CROP's mean ≥ "
          f"{C3_CROP_MIN:g}",
          "FO ≤ −50; CROPs ≥ 38 (Fig. 3b)", "HoleyGrid", "HoleyGridShift", PPO_METHODS, _c3),
    Claim("C4", "Mazes7 (200k)",
          "FO-PPO and Radius reach Validation ≈ 40; FO-A2C and RAD stay < −20",
          f"final Validation: {FO} and {RADIUS} means ≥ {C4_GOOD_MIN:g}; {A2C} and {RAD} means "
          f"< {C4_BAD_MAX:g}",
          "FO-PPO, Radius ≈ 40; FO-A2C, RAD < −20 (Fig. 5a)", "Mazes7", "Maze7",
          (FO, RADIUS, A2C, RAD), _c4),
    Claim("C5", "Mazes7 → Maze7", "the CROPs end near 40 Evaluation; FO falls toward −100",
          f"final Maze7 Evaluation: each CROP's mean ≥ {C5_CROP_MIN:g}; {FO} mean ≤ {C5_FO_MAX:g}",
          "CROPs ≈ 40; FO ≈ −100 at 200k (Fig. 5b)", "Mazes7", "Maze7", (*CROPS, FO), _c5),
    Claim("C6", "Maze11 (150k)",
          "CROPs and FO-PPO near optimal (30) within 140k; A2C and RAD near −100",
          f"seed-mean Validation of each CROP and {FO} ≥ {C6_GOOD_MIN:g} at some evaluation ≤ "
          f"{C6_BY_STEP // 1000}k; final Validation of {A2C} and {RAD} ≤ {C6_BAD_MAX:g}",
          "CROPs, FO-PPO ≈ 30 by 140k; A2C, RAD ≈ −100 (Fig. 5c; the paper's text also puts "
          "Action's training return at ≈ 15)", "Maze11", "Mazes11",
          ALL_METHODS, _c6),
    Claim("C7", "Maze11 → Mazes11", "Action CROP reaches the highest Evaluation Return",
          f"final Mazes11 Evaluation: {ACTION}'s mean ≥ every other method's (the four PPO "
          f"methods required; {RAD}, {A2C} compared when run)",
          "Action highest (Fig. 5d)", "Maze11", "Mazes11", PPO_METHODS, _c7),
    Claim("C8", "Mazes11 (300k)",
          "only Radius exceeds −50 Validation (≈ −10 final); ≈ 20 Evaluation on Maze11",
          f"final Validation: {RADIUS}'s mean > {C8_VALIDATION_BAR:g}, every other method's ≤ "
          f"{C8_VALIDATION_BAR:g} (the four PPO methods required; {RAD}, {A2C} when run); "
          f"{RADIUS}'s final Maze11 Evaluation mean ≥ {C8_RADIUS_EVAL_MIN:g}",
          "Radius ≈ −10 Validation, others < −50; Radius ≈ 20 Evaluation (Fig. 5e, f)",
          "Mazes11", "Maze11", PPO_METHODS, _c8),
)  # fmt: skip


def find_experiment(
    grouped: dict[str, Methods], env: str, eval_env: str
) -> tuple[str, Methods] | None:
    """The experiment training on ``env`` and evaluating on ``eval_env`` (see module doc)."""
    candidates = []
    for name, methods in grouped.items():
        runs = [r for rs in methods.values() for r in rs]
        if any(r.env == env and eval_env in r.eval_labels for r in runs):
            budget = max(r.budget for r in runs)
            candidates.append((budget == PAPER_BUDGETS.get(env), budget, name))
    if not candidates:
        return None
    _, _, name = max(candidates)
    return name, grouped[name]


def held_share(
    claim: Claim,
    methods: Methods,
    resamples: int | None = None,
    seed: int = RESAMPLE_SEED,
    draw: int | None = None,
) -> float:
    """The share of ``resamples`` resamples of the seeds in which ``claim`` holds.

    Each resample draws, for each method of the experiment on its own, as many runs as it has,
    with replacement, and judges the claim on them as :func:`check` does. ``draw`` instead draws
    that many distinct runs of each method (without replacement; a method with fewer keeps all
    of them): the share of ``draw``-seed sweeps, taken from the measured seeds, that would hold
    the claim. The generator is seeded with ``(seed, claim number)``, so the share is the same
    each time and one claim's does not depend on which others are checked. ``resamples`` None:
    :data:`RESAMPLES`.

    Raises:
        ValueError: ``draw`` given and below 1.
    """
    if draw is not None and draw < 1:
        raise ValueError(f"held_share: draw must be at least 1 seed per method, got {draw}")
    resamples = RESAMPLES if resamples is None else resamples
    number = int(claim.id.lstrip("C")) if claim.id.lstrip("C").isdigit() else 0
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, number])))

    def indices(n: int) -> np.ndarray:
        if draw is None:
            return rng.integers(0, n, n)
        return rng.permutation(n)[:draw]

    held = 0
    for _ in range(resamples):
        drawn = {m: [rs[i] for i in indices(len(rs))] for m, rs in methods.items()}
        scratch = ClaimResult(claim.id, claim.setting, claim.paper, claim.rule, claim.paper_numbers)
        held += bool(claim.judge(drawn, claim.eval_env, scratch))
    return held / resamples


def check(claim: Claim, runs: Iterable[RunData], resamples: int | None = None) -> ClaimResult:
    """One claim over ``runs`` (only finished runs count), with its verdict's share of seed
    resamples (:func:`held_share`; ``resamples`` None: :data:`RESAMPLES`, 0: none)."""
    res = ClaimResult(claim.id, claim.setting, claim.paper, claim.rule, claim.paper_numbers)
    grouped = group(r for r in runs if r.finished)
    found = find_experiment(grouped, claim.env, claim.eval_env)
    if found is None:
        res.measured = f"no finished runs train on {claim.env} and evaluate on {claim.eval_env}"
        return res
    res.experiment, methods = found
    missing = [m for m in claim.required if m not in methods]
    if missing:
        res.measured = f"no finished runs of {', '.join(missing)} in {res.experiment}"
        return res
    res.status = HELD if claim.judge(methods, claim.eval_env, res) else NOT_HELD
    if resamples is None or resamples > 0:
        res.held_share = held_share(claim, methods, resamples)
        if min(len(methods[m]) for m in claim.required) > PAPER_SEEDS:
            res.paper_seeds_share = held_share(claim, methods, resamples, draw=PAPER_SEEDS)
    budget = max(r.budget for rs in methods.values() for r in rs)
    paper_budget = PAPER_BUDGETS.get(claim.env)
    if paper_budget and budget != paper_budget:
        res.notes.append(f"budget {budget:,} steps, the paper's {paper_budget:,}: not comparable")
    seeds = sorted({len(methods[m]) for m in claim.required})
    if seeds != [PAPER_SEEDS]:
        count = "/".join(map(str, seeds))
        res.notes.append(
            f"{count} seed{'' if seeds == [1] else 's'} per method (the paper: {PAPER_SEEDS})"
        )
    return res


def check_all(runs: Iterable[RunData], resamples: int | None = None) -> list[ClaimResult]:
    """Every claim of :data:`CLAIMS` over ``runs`` (``resamples``: see :func:`check`)."""
    runs = list(runs)
    return [check(claim, runs, resamples) for claim in CLAIMS]
