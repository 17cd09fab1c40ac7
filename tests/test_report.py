"""crop_marl.experiments.report and .results: reading run directories, statistics, the report.

The report tests train four tiny runs (Full and Radius PPO, two seeds, 2k steps) once per module
and then work only from their directories.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from crop_marl.cli import main
from crop_marl.experiments.reference import (
    PANEL_FILES,
    Curve,
    authors_curves,
    compare_final,
    curve_gap,
    published_curves,
)
from crop_marl.experiments.report import build_report
from crop_marl.experiments.report_runs import observation_parts, target_threshold
from crop_marl.experiments.report_tables import authors_table, methods_section, software_line
from crop_marl.experiments.results import (
    FINALS_COLUMNS,
    RunData,
    clopper_pearson,
    held_curves,
    load_run,
    load_runs,
    mean_ci,
    median_steps,
    read_metrics,
    step_grid,
    t_critical,
    write_finals_csv,
)
from crop_marl.rl.config import RunConfig
from crop_marl.rl.train import train

TINY = dict(
    env="HoleyGrid",
    steps=2048,
    stop=40.0,
    n_envs=2,
    eval_every=1024,
    hyperparams={"n_steps": 256, "batch_size": 64},
)


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    for observation in ("full", "radius"):
        for seed in (0, 1):
            config = RunConfig(observation=observation, seed=seed, **TINY)
            train(config, root / "HoleyGrid" / config.run_name)
    return root


# -- statistics ---------------------------------------------------------------------------------


def test_t_critical_matches_the_table_and_continues_smoothly():
    assert t_critical(1) == pytest.approx(12.706, abs=1e-3)
    assert t_critical(7) == pytest.approx(2.365, abs=1e-3)  # 8 seeds
    assert t_critical(30) == pytest.approx(2.042, abs=1e-3)
    assert t_critical(31) == pytest.approx(2.0395, abs=2e-4)
    assert t_critical(120) == pytest.approx(1.9799, abs=2e-4)
    assert t_critical(10**6) == pytest.approx(1.96, abs=1e-3)
    with pytest.raises(ValueError, match="degrees of freedom"):
        t_critical(0)


def test_mean_ci():
    mean, half = mean_ci([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.3027 * 1.0 / math.sqrt(3))
    mean, half = mean_ci([5.0])
    assert mean == 5.0 and math.isnan(half)
    mean, half = mean_ci(np.array([[0.0, 10.0], [2.0, 10.0]]))
    assert list(mean) == [1.0, 10.0] and half[1] == 0.0


def test_software_line_names_each_machine_and_its_runs():
    """Reruns of the same seeds on another CPU or torch build end elsewhere; the report says
    which machine and software made which runs."""
    a = {"cpu": "AMD EPYC", "python": "3.11.7", "torch": "2.13.0+cpu", "numpy": "2.4.6"}
    b = {**a, "cpu": "Intel Xeon"}
    runs = [_run([0], [0.0], seed) for seed in range(4)]
    for run, versions in zip(runs, [a, a, b, {}], strict=True):
        run.versions.update(versions)
    assert software_line(runs) == (
        "Made with: AMD EPYC, Python 3.11.7, torch 2.13.0+cpu, numpy 2.4.6 (2 runs); "
        "Intel Xeon, Python 3.11.7, torch 2.13.0+cpu, numpy 2.4.6 (1 run); "
        "1 run recorded no versions."
    )
    assert (
        software_line(runs[:2])
        == "Made with: AMD EPYC, Python 3.11.7, torch 2.13.0+cpu, numpy 2.4.6."
    )
    assert software_line(runs[3:]) == ""


def _run(steps, values, seed=0):
    return RunData(
        "e",
        "radius-ppo",
        seed,
        "HoleyGrid",
        {"steps": np.array(steps, float), "validation/return": np.array(values, float)},
    )


def test_held_curves_hold_the_last_value_of_runs_that_stopped_early():
    early = _run([0, 100, 200], [-100, 0, 40])
    full = _run([0, 100, 200, 300, 400], [-100, -100, -50, 0, 42], seed=1)
    odd = _run([0, 150], [-100, 10], seed=2)  # evaluated at other steps
    grid = step_grid([early, full, odd])
    assert list(grid) == [0, 100, 150, 200, 300, 400]
    curves = held_curves([early, full, odd], "validation/return", grid)
    assert list(curves[0]) == [-100, 0, 0, 40, 40, 40]
    assert list(curves[1]) == [-100, -100, -100, -50, 0, 42]
    assert list(curves[2]) == [-100, -100, 10, 10, 10, 10]
    assert np.isnan(held_curves([early], "nope/return", grid)).all()


def test_median_steps_counts_never_as_infinite():
    assert median_steps([10, 20, 30]) == 20
    assert math.isinf(median_steps([10, math.inf, math.inf]))
    assert math.isnan(median_steps([]))


def test_read_metrics_strict_and_lenient(tmp_path):
    path = tmp_path / "metrics.csv"
    path.write_text("steps,validation/return\n0,-100\n1024,-52\n2048,4")
    assert list(read_metrics(path)["steps"]) == [0, 1024, 2048]
    path.write_text("steps,validation/return\n0,-100\n1024,-52\n2048")  # cut mid-row
    with pytest.raises(ValueError, match=r"metrics.csv, line 4"):
        read_metrics(path)
    assert list(read_metrics(path, strict=False)["steps"]) == [0, 1024]
    path.write_text("")
    with pytest.raises(ValueError, match="no header"):
        read_metrics(path)


# -- loading run directories --------------------------------------------------------------------


def test_load_runs_reads_what_train_wrote(sweep_dir):
    runs, problems = load_runs(sweep_dir)
    assert problems == []
    assert sorted((r.method, r.seed) for r in runs) == [
        ("full-ppo", 0),
        ("full-ppo", 1),
        ("radius-ppo", 0),
        ("radius-ppo", 1),
    ]
    r = next(r for r in runs if r.method == "radius-ppo")
    assert r.experiment == "HoleyGrid" and r.env == "HoleyGrid" and r.finished
    assert r.eval_labels == ("HoleyGridShift", "HoleyGridTarget")
    assert r.threshold == 40 and r.stop == 40 and r.budget == 2048
    assert r.observation.startswith("radius(") and r.summary["run_name"] == r.run_dir.name
    assert r.steps[0] == 0 and len(r.steps) == len(r.metrics["HoleyGridShift/return"]) >= 2
    assert r.config["hyperparams"] == TINY["hyperparams"]


def test_load_runs_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a folder"):
        load_runs(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no run directories"):
        load_runs(tmp_path)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_run(tmp_path)


# -- the report ---------------------------------------------------------------------------------


def test_report_has_every_figure_and_table(sweep_dir, tmp_path):
    out = tmp_path / "report"
    assert main(["report", str(sweep_dir), "--out", str(out)]) == 0
    for name in ("report.md", "curves_HoleyGrid.png", "heatmaps_HoleyGrid.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 1000, name
    assert (out / "curves_HoleyGrid.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "## The paper's claims" in md and "## HoleyGrid" in md
    # the claims table: all eight, none measurable from these runs but C1-C3 found the experiment
    for i in range(1, 9):
        assert f"| **C{i}**" in md
    assert md.count("| not run |") == 8
    assert "no finished runs of action-ppo, object-ppo in HoleyGrid" in md
    # the experiment table: header and a row per method with seeds, returns, steps, success
    assert (
        "| Method | Seeds | Validation | HoleyGridShift Evaluation | HoleyGridTarget Evaluation |"
        in md
    )
    rows = [
        line
        for line in md.splitlines()
        if line.startswith("| FO (PPO) (`") or line.startswith("| Radius CROP (`")
    ]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == "2"
        assert "±" in cells[2]  # mean ± CI over the two seeds
        assert cells[6].endswith("/2")
    assert "![learning curves of HoleyGrid](curves_HoleyGrid.png)" in md
    assert "![action heatmaps of HoleyGrid](heatmaps_HoleyGrid.png)" in md
    assert "hold their last value" in md  # the caption says how early stops are averaged
    assert "`radius(rho=2,2)`" in md and "n_steps" in md
    statistics = md.split("## Aggregate statistics", 1)[1]
    if importlib.util.find_spec("rliable") is None:
        assert statistics.lstrip().startswith("*rliable is not installed")
    else:
        assert statistics.lstrip().startswith("IQM of final returns")


def test_report_default_folder_and_unfinished_and_failed_runs(sweep_dir, tmp_path):
    root = tmp_path / "runs"
    shutil.copytree(sweep_dir, root)
    exp = root / "HoleyGrid"
    # an unfinished run, its metrics.csv cut mid-row, and a failed one
    shutil.copytree(exp / "HoleyGrid__radius-ppo__s1", exp / "HoleyGrid__radius-ppo__s7")
    cut = exp / "HoleyGrid__radius-ppo__s7"
    (cut / "done").unlink()
    text = (cut / "metrics.csv").read_text()
    (cut / "metrics.csv").write_text(text[: len(text) - 20])
    config = json.loads((cut / "config.json").read_text())
    config["config"]["seed"] = 7
    (cut / "config.json").write_text(json.dumps(config))
    failed = exp / "HoleyGrid__full-ppo__s9"
    shutil.copytree(exp / "HoleyGrid__full-ppo__s0", failed)
    (failed / "done").unlink()
    (failed / "error.txt").write_text("Traceback ...\nAssertionError: boom\n")
    (exp / ".HoleyGrid__full-ppo__s0.lock").write_text("")  # a sweep's lock file is ignored

    path = build_report(root)
    assert path == root / "report" / "report.md"
    md = path.read_text()
    assert "Runs in" in md and "6 (4 finished, 2 not)" in md
    assert re.search(r"^Made with: .+, Python 3\.\d+\.\d+, torch \S+, numpy \S+", md, re.M)
    assert "| 2 (+1 unfinished) |" in md and "| 2 (+1 unfinished, 1 failed) |" in md
    assert "HoleyGrid__radius-ppo__s7`: unfinished" in md
    assert "HoleyGrid__full-ppo__s9`: failed: AssertionError: boom" in md


def test_report_of_chosen_runs_and_without_heatmaps(sweep_dir, tmp_path):
    run = sweep_dir / "HoleyGrid" / "HoleyGrid__radius-ppo__s0"
    out = tmp_path / "r"
    assert main(["report", str(sweep_dir), "--out", str(out), "--heatmap", str(run)]) == 0
    assert (out / "heatmap_HoleyGrid__radius-ppo__s0.png").is_file()
    assert not (out / "heatmaps_HoleyGrid.png").exists()
    md = (out / "report.md").read_text()
    assert "## Action heatmaps" in md
    out2 = tmp_path / "r2"
    assert main(["report", str(sweep_dir), "--out", str(out2), "--no-heatmaps"]) == 0
    assert not list(out2.glob("heat*.png")) and (out2 / "curves_HoleyGrid.png").is_file()


def test_rliable_statistics_when_it_is_installed(sweep_dir, monkeypatch):
    """rliable is optional; a stand-in with its API (get_interval_estimates, aggregate_iqm)."""
    import sys
    import types

    from crop_marl.experiments.report_rliable import rliable_section
    from crop_marl.experiments.results import group

    calls = []

    def get_interval_estimates(score_dict, func, reps, random_state=None):
        assert random_state is not None  # seeded: the same runs give the same intervals
        calls.append({m: s.shape for m, s in score_dict.items()})
        points = {m: func(s) for m, s in score_dict.items()}
        return points, {m: np.array([p - 1, p + 1]) for m, p in points.items()}

    library = types.SimpleNamespace(get_interval_estimates=get_interval_estimates)
    metrics = types.SimpleNamespace(aggregate_iqm=lambda x: float(np.mean(x)))
    package = types.ModuleType("rliable")
    package.library, package.metrics = library, metrics
    monkeypatch.setitem(sys.modules, "rliable", package)
    monkeypatch.setitem(sys.modules, "rliable.library", library)
    monkeypatch.setitem(sys.modules, "rliable.metrics", metrics)
    runs, _ = load_runs(sweep_dir)
    lines = rliable_section(group(runs))
    assert calls and calls[0] == {"full-ppo": (2, 1), "radius-ppo": (2, 1)}  # (seeds, tasks)
    assert any(line.startswith("- HoleyGrid, validation: IQM full-ppo ") for line in lines)
    assert any("HoleyGridShift" in line and "[" in line for line in lines)


def _old_format(root: Path) -> Path:
    """A copy of the runs under ``root`` as the code before config.json's recorded facts wrote
    them (no ``targets``, no ``observation_params``)."""
    old = root.parent / f"{root.name}-old-format"
    shutil.copytree(root, old)
    for config_file in old.rglob("config.json"):
        data = json.loads(config_file.read_text())
        del data["targets"], data["observation_params"]
        config_file.write_text(json.dumps(data))
    return old


def test_report_reads_recorded_facts_and_still_reads_runs_without_them(sweep_dir, tmp_path):
    root = tmp_path / "runs"
    shutil.copytree(sweep_dir, root)
    old = _old_format(root)
    new_runs, _ = load_runs(root)
    old_runs, _ = load_runs(old)
    assert all(r.targets and r.observation_params for r in new_runs)
    assert not any(r.targets or r.observation_params for r in old_runs)
    # the same figures from the facts and from the fallback
    for label in ("HoleyGridShift", "HoleyGridTarget"):
        assert target_threshold(new_runs, label) == target_threshold(old_runs, label) == 38
    assert methods_section(new_runs) == methods_section(old_runs)
    new_md = build_report(root, tmp_path / "new", heatmaps=False).read_text()
    old_md = build_report(old, tmp_path / "old", heatmaps=False).read_text()
    assert new_md.split("## Methods")[1] == old_md.split("## Methods")[1]
    # what is recorded is what is read: a changed fact shows, the registry is not asked
    for run in new_runs:
        run.targets["HoleyGridShift"]["threshold"] = 12.5
    assert target_threshold(new_runs, "HoleyGridShift") == 12.5


def test_methods_read_the_observation_parameters_and_parse_older_descriptions():
    def run(observation: str, params: Any = None) -> RunData:
        return RunData("e", "object-ppo", 0, "HoleyGrid", {}, observation=observation,
                       observation_params=params)  # fmt: skip

    recorded = [{"type": "radius", "rho": [2, 2]}, {"type": "object", "eta": 3, "objects": []}]
    assert observation_parts(run("radius(rho=2,2)+object(eta=1,objects=wall)", recorded)) == (
        recorded
    )
    assert "Object η = 3" in methods_section([run("anything", recorded)])[0]
    older = run("radius(rho=2,2)+object(eta=2,objects=wall/goal)")
    assert observation_parts(older) == [{"type": "radius"}, {"type": "object", "eta": 2}]
    assert "Object η = 2" in methods_section([older])[0]
    rad = run("rad(crop=0.84,cutout=0.04-0.24)[unaugmented]")
    assert "RAD evaluated on" in methods_section([rad])[0]


def test_report_cli_errors(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no run directories" in capsys.readouterr().err


def test_report_without_claims_and_with_evaluations_a_policy_cannot_make(tmp_path):
    # A Full policy of Maze7 cannot act on Maze9: the report names the evaluation and why.
    root = tmp_path / "sweep"
    for observation in ("full", "radius"):
        config = RunConfig(
            env="Maze7",
            observation=observation,
            eval_envs=["Maze9"],
            eval_episodes=2,
            **{k: v for k, v in TINY.items() if k != "env"},
        )
        train(config, root / "size" / config.run_name)
    out = tmp_path / "r"
    assert main(["report", str(root), "--out", str(out), "--no-claims", "--no-heatmaps"]) == 0
    md = (out / "report.md").read_text()
    assert "The paper's claims" not in md
    assert "cannot be evaluated on Maze9" in md and "(9, 9) != the policy's (7, 7)" in md
    assert "Radius CROP (PPO) cannot" not in md and "Radius CROP cannot" not in md


# -- the authors' curves, exact binomial intervals, protocols side by side -----------------------


def test_clopper_pearson_known_values_and_errors():
    assert clopper_pearson(4, 8) == pytest.approx((0.15701, 0.84299), abs=1e-5)
    assert clopper_pearson(0, 8) == pytest.approx((0.0, 0.36942), abs=1e-5)
    assert clopper_pearson(8, 8) == pytest.approx((0.63058, 1.0), abs=1e-5)
    low, high = clopper_pearson(3, 32)
    assert (1 - high, 1 - low) == pytest.approx(clopper_pearson(29, 32))  # symmetric in k, n − k
    for k, n in ((3, 2), (-1, 4), (1, 0)):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            clopper_pearson(k, n)


def test_authors_curves_cover_their_five_panels_with_our_method_names():
    assert len(PANEL_FILES) == 5
    mazes7 = authors_curves("Mazes7", "validation")
    assert sorted(mazes7) == sorted(
        ["full-ppo", "radius-ppo", "action-ppo", "object-ppo", "rad-ppo", "full-a2c"]
    )
    # the last row of their Mazes7 training plot: FO-PPO 38.19 at 200k
    assert mazes7["full-ppo"].steps[-1] == 200_000 and mazes7["full-ppo"].final == 38.19
    assert authors_curves("Mazes11", "Maze11")["radius-ppo"].final == 28.35
    assert authors_curves("Maze11", "validation") == {}  # they published no Maze11 plot
    assert sorted(authors_curves("HoleyGrid", "validation")) == sorted(
        ["full-ppo", "radius-ppo", "action-ppo", "object-ppo"]
    )


def test_compare_final_says_whether_the_authors_value_is_inside_our_interval():
    # the authors' Mazes7 finals: FO-PPO 38.19, Radius 34.21
    found = compare_final(
        "Mazes7", "validation", {"full-ppo": [37.0, 39.0, 38.0], "radius-ppo": [20.0, 22.0]}
    )
    by = {c.method: c for c in found}
    assert set(by) == {"full-ppo", "radius-ppo"}
    assert by["full-ppo"].inside and by["full-ppo"].n == 3
    assert not by["radius-ppo"].inside
    one_seed = compare_final("Mazes7", "validation", {"full-ppo": [38.19]})
    assert not one_seed[0].inside  # no interval from one seed
    # a zero-width interval still holds the authors' value within the ±0.5 of reading their plot
    assert compare_final("Mazes7", "validation", {"full-ppo": [38.6, 38.6]})[0].inside
    assert not compare_final("Mazes7", "validation", {"full-ppo": [38.8, 38.8]})[0].inside
    # their Mazes7 lines end at 200k: a 200k budget is compared, a 150k one is not
    values = {"full-ppo": [37.0, 39.0]}
    assert len(compare_final("Mazes7", "validation", values, budget=200_000)) == 1
    assert compare_final("Mazes7", "validation", values, budget=150_000) == []


@pytest.mark.parametrize(
    ("config", "compared"),
    [
        ({}, True),  # a run older than config.json's fields
        ({"random_start": False, "n_agents": None, "max_steps": None}, True),
        ({"random_start": False, "n_agents": 1, "max_steps": None}, True),
        ({"random_start": True, "n_agents": None, "max_steps": None}, False),
        ({"random_start": False, "n_agents": 2, "max_steps": None}, False),
        ({"random_start": False, "n_agents": None, "max_steps": 30}, False),
    ],
)
def test_the_authors_curves_stand_only_beside_runs_trained_as_theirs(config, compared):
    """Their HoleyGrid curves are of runs from the layout's fixed start, alone, with its step
    limit: a sweep that trains HoleyGrid from random starts (the multi-agent sweep's start shift)
    gets neither their grey curves nor a comparison with them."""
    steps, values = np.array([0.0, 8192.0]), np.array([-100.0, 42.0])
    runs = {
        m: [
            RunData(
                "HoleyGrid",
                m,
                seed,
                "HoleyGrid",
                {"steps": steps, "validation/return": values},
                stop=40,
                config=dict(config),
            )
            for seed in range(2)
        ]
        for m in ("full-ppo", "radius-ppo")
    }
    all_runs = [r for rs in runs.values() for r in rs]
    assert bool(published_curves(all_runs, "validation")) is compared
    rows, found = authors_table("HoleyGrid", runs)
    assert (len(found) == 2) is compared and bool(rows) is compared
    if not compared:  # one such run is enough: the experiment is not the authors'
        mixed = all_runs[:1] + [
            RunData("HoleyGrid", "full-ppo", 9, "HoleyGrid", {"steps": steps}, config={})
        ]
        assert published_curves(mixed, "validation") == {}


def test_curve_gap_compares_our_held_mean_with_their_read_points():
    theirs = Curve(
        steps=np.array([0.0, 8192, 16384, 24576, 32768]),
        returns=np.array([-100.0, -50, 0, 10, 20]),
        interpolated=np.array([False, False, True, False, False]),
    )
    # ours every 8192 steps to 24576: 2 above theirs at 0 and 8192, 4 below at 24576; their
    # interpolated point (16384) and the one past our last step (32768) do not count
    steps = np.array([0.0, 8192, 16384, 24576])
    assert curve_gap(theirs, steps, np.array([-98.0, -48, 99, 6])) == pytest.approx(8 / 3)
    # between our evaluations ours holds its last value: at 8192 it is still 0's -98
    assert curve_gap(theirs, np.array([0.0, 24576]), np.array([-98.0, 6])) == pytest.approx(
        (2 + 48 + 4) / 3
    )
    assert math.isnan(curve_gap(theirs, np.zeros(0), np.zeros(0)))
    assert math.isnan(curve_gap(theirs, np.array([40000.0]), np.array([1.0])))  # after theirs


def test_report_compares_with_the_authors_and_another_protocol(sweep_dir, tmp_path):
    other, same_spec = tmp_path / "paper_modern", tmp_path / "paper_sb3"
    shutil.copytree(sweep_dir, other)
    shutil.copytree(sweep_dir, same_spec)
    (other / "spec.json").write_text(json.dumps({"name": "paper_modern"}))
    (same_spec / "spec.json").write_text(json.dumps({"name": "paper"}))
    analysis = tmp_path / "analysis.md"
    analysis.write_text("## Analysis\n\nWhat the numbers mean.\n")
    out = tmp_path / "report"
    args = ["report", str(sweep_dir), "--out", str(out), "--no-heatmaps"]
    compare = ["--compare", str(other), "--compare", str(same_spec)]
    assert main([*args, *compare, "--analysis", str(analysis)]) == 0
    md = (out / "report.md").read_text()
    assert "| Measured (paper_modern) | Verdict (paper_modern) |" in md
    # the same spec swept again (another trainer) is told apart by its folder
    assert "| Measured (paper_sb3 (spec paper)) | Verdict (paper_sb3 (spec paper)) |" in md
    assert "## Analysis\n\nWhat the numbers mean." in md
    # the per-seed numbers behind the means, of every set, for readers to recompute them
    assert "[`finals.csv`](finals.csv)" in md
    with (out / "finals.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == FINALS_COLUMNS
    runs = [r for r in load_runs(sweep_dir)[0] if r.finished]
    per_set = sum(1 + len(r.eval_labels) for r in runs)
    sets = [row["set"] for row in rows]
    assert len(rows) == 3 * per_set and sets.count("paper_modern") == per_set
    first = runs[0]
    row = next(
        row
        for row in rows
        if (row["set"], row["method"], row["seed"], row["env"])
        == (sets[0], first.method, str(first.seed), "validation")
    )
    assert float(row["return"]) == pytest.approx(first.final("validation/return"), rel=1e-5)
    # 2 seeds a method: no 8-seed draws, and no word of them
    assert "8-seed draws" not in md
    # each experiment's finals beside the other set's: the copies differ by nothing
    assert "Final returns beside `paper_modern` (the same experiment there)" in md
    # (the same seeds, compared pair by pair; every pair equal, so nothing to test)
    beside = [line for line in md.splitlines() if "| Validation | 2, paired |" in line]
    assert beside and all(line.endswith("| +0.0 ± 0.0 | — |") for line in beside), beside
    # the authors' HoleyGrid (Train) curves: FO and Radius compared, with a verdict each
    assert "## Against the authors' published curves" in md
    rows = [line for line in md.splitlines() if line.startswith("| Validation on HoleyGrid |")]
    # ... and the distance of our mean curve from theirs over the steps both have
    assert len(rows) == 2
    assert all(re.search(r"\| (yes|\*\*no\*\*) \| \d+\.\d \|$", row) for row in rows), rows
    assert "of 2** final values" in md
    # exact binomial intervals of the seeds that reached the goal
    assert "Clopper–Pearson" in md
    assert any(line.startswith("| FO (PPO) | ") and "/2 [" in line for line in md.splitlines())
    assert "Grey: the paper authors' published mean curves" in md


def test_finals_csv_writes_nan_empty_and_runs_in_order(tmp_path):
    def run(method: str, seed: int, val: float, shift: float) -> RunData:
        metrics = {
            "steps": np.array([0.0, 8192.0]),
            "validation/return": np.array([-100.0, val]),
            "validation/success": np.array([0.0, 1.0]),
            "HoleyGridShift/return": np.array([-100.0, shift]),
        }
        return RunData("e", method, seed, "HoleyGrid", metrics, eval_labels=("HoleyGridShift",))

    runs = [
        run("radius-ppo", 1, 40, 38),
        run("full-ppo", 0, 42, math.nan),
        run("radius-ppo", 0, 41, 1),
    ]
    unfinished = run("full-ppo", 1, 0, 0)
    unfinished.finished = False
    path = write_finals_csv([("a", [*runs, unfinished]), ("b", runs[:1])], tmp_path / "f.csv")
    with path.open(newline="") as f:
        rows = [tuple(row) for row in csv.reader(f)]
    assert rows == [
        FINALS_COLUMNS,
        ("a", "e", "full-ppo", "0", "8192", "validation", "42", "1"),
        ("a", "e", "full-ppo", "0", "8192", "HoleyGridShift", "", ""),
        ("a", "e", "radius-ppo", "0", "8192", "validation", "41", "1"),
        ("a", "e", "radius-ppo", "0", "8192", "HoleyGridShift", "1", ""),
        ("a", "e", "radius-ppo", "1", "8192", "validation", "40", "1"),
        ("a", "e", "radius-ppo", "1", "8192", "HoleyGridShift", "38", ""),
        ("b", "e", "radius-ppo", "1", "8192", "validation", "40", "1"),
        ("b", "e", "radius-ppo", "1", "8192", "HoleyGridShift", "38", ""),
    ]


def test_the_same_folder_twice_is_refused_and_two_of_one_name_are_told_apart(sweep_dir, tmp_path):
    with pytest.raises(ValueError, match="is given twice"):
        build_report(sweep_dir, tmp_path / "r", compare=[sweep_dir], heatmaps=False)
    twin = tmp_path / "elsewhere" / sweep_dir.name
    shutil.copytree(sweep_dir, twin)
    out = tmp_path / "r2"
    md = build_report(sweep_dir, out, compare=[twin], heatmaps=False).read_text()
    assert f"| Measured ({twin}) | Verdict ({twin}) |" in md
    with (out / "finals.csv").open(newline="") as f:
        assert {row["set"] for row in csv.DictReader(f)} == {str(sweep_dir), str(twin)}


def test_real_rliable_intervals_are_the_same_whatever_numpys_global_state(tmp_path):
    """rliable 1.2 resamples with numpy's global generator, ignoring its random_state: the
    report seeds that generator for each estimate and puts it back."""
    pytest.importorskip("rliable")
    from crop_marl.experiments.report_rliable import rliable_section

    finals = np.random.default_rng(3).normal(0.0, 20.0, size=(2, 8))
    methods = {
        m: [
            RunData("e", m, seed, "HoleyGrid", {"steps": np.array([0.0]),
                    "validation/return": np.array([value])})
            for seed, value in enumerate(row)
        ]
        for m, row in zip(("full-ppo", "radius-ppo"), finals, strict=True)
    }  # fmt: skip
    sections = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)  # noqa: NPY002 - the global generator is the point
        sections.append(rliable_section({"e": methods}))
        # ... and it is left as it was found
        expected = np.random.RandomState(global_seed).randint(1 << 30)
        assert np.random.randint(1 << 30) == expected  # noqa: NPY002
    assert not any("rliable failed" in line for line in sections[0]), sections[0]
    assert any(line.startswith("- e, validation: IQM full-ppo ") for line in sections[0])
    assert sections[0] == sections[1]


def test_real_rliable_draws_iqm_and_probability_of_improvement(sweep_dir, tmp_path):
    pytest.importorskip("rliable")
    from crop_marl.experiments.report_rliable import rliable_section
    from crop_marl.experiments.results import group

    runs, _ = load_runs(sweep_dir)
    lines = rliable_section(group(runs), tmp_path)
    assert not any("rliable failed" in line for line in lines), lines
    figures = [line for line in lines if line.strip().startswith("![")]
    text = [line for line in lines if line not in figures]
    assert figures and rliable_section(group(runs)) == text  # seeded: the same runs, the same CIs
    assert any(line.strip().startswith("- P(X > full-ppo): radius-ppo 0.") for line in lines)
    for name in ("iqm_HoleyGrid.png", "improvement_HoleyGrid_validation.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_arms_put_every_experiment_side_by_side(sweep_dir, tmp_path):
    root = tmp_path / "runs"
    shutil.copytree(sweep_dir / "HoleyGrid", root / "stop40")
    shutil.copytree(sweep_dir / "HoleyGrid", root / "fixed")
    out = tmp_path / "report"
    assert (
        main(["report", str(root), "--out", str(out), "--no-heatmaps", "--no-claims", "--arms"])
        == 0
    )
    md = (out / "report.md").read_text()
    assert "## The experiments side by side" in md
    assert "| Method | fixed | stop40 |" in md  # no spec.json: alphabetical
    assert "**HoleyGridShift**" in md
    row = next(
        line for line in md.splitlines() if line.startswith("| Radius CROP | ") and "(2)" in line
    )
    assert row.count("goal ") == 2 and row.count("(2)") == 2


def test_report_names_the_trainer_and_shares_a_batch_wall_time_among_its_runs(sweep_dir, tmp_path):
    root = tmp_path / "runs"
    shutil.copytree(sweep_dir, root)
    radius = sorted((root / "HoleyGrid").glob("HoleyGrid__radius*"))
    assert len(radius) == 2
    for run_dir in radius:  # as the batched trainer writes them: one batch of both seeds
        config_file, summary_file = run_dir / "config.json", run_dir / "summary.json"
        data = json.loads(config_file.read_text())
        data["config"]["trainer"] = "batched"
        data["trainer"] = {"name": "batched", "device": "cpu", "batch": [p.name for p in radius]}
        config_file.write_text(json.dumps(data))
        summary = json.loads(summary_file.read_text())
        summary["wall_seconds"] = 100.0
        summary_file.write_text(json.dumps(summary))
    runs = {r.method: r for r in load_runs(root)[0]}
    assert (runs["radius-ppo"].trainer, runs["radius-ppo"].batch_size) == ("batched", 2)
    assert runs["radius-ppo"].wall_per_run == 50.0
    assert (runs["full-ppo"].trainer, runs["full-ppo"].batch_size) == ("sb3", 1)
    md = build_report(root, tmp_path / "report", heatmaps=False).read_text()
    assert (
        "trained by the batched trainer (`--trainer batched`) (2 runs), SB3 (`learn()`) (2 runs)"
        in md
    )
    row = next(line for line in md.splitlines() if line.startswith("| Radius CROP (`"))
    assert row.rstrip(" |").endswith("| 50")  # 100 s of batch wall time over its 2 runs
    only_sb3 = build_report(sweep_dir, tmp_path / "sb3", heatmaps=False).read_text()
    assert "trained by SB3 (`learn()`)." in only_sb3


def test_arms_tables_take_each_panel_with_the_experiments_that_have_it(sweep_dir, tmp_path):
    root = tmp_path / "runs"
    for arm in ("a", "b", "c"):
        shutil.copytree(sweep_dir / "HoleyGrid", root / arm)
    for metrics in (root / "c").glob("*/metrics.csv"):  # arm c evaluated elsewhere
        metrics.write_text(metrics.read_text().replace("HoleyGridShift/", "Elsewhere/"))
    md = build_report(root, tmp_path / "report", heatmaps=False, claims=False, arms=True)
    side = md.read_text().split("## The experiments side by side")[1].split("\n## ")[0]
    validation, shift = side.split("**HoleyGridShift**")[0], side.split("**HoleyGridShift**")[1]
    assert "| Method | a | b | c |" in validation  # every arm has a Validation
    assert "| Method | a | b |" in shift.split("**")[0] and "| c |" not in shift.split("**")[0]
    assert "**Elsewhere**" not in side  # one experiment alone has nothing to set beside
