"""Faults of issue 21, each as a test that fails on the code before it: no silently wrong
observation, no output overwritten, no budget silently exceeded, bounded maze generation, one bad
value that does not sink a report, runs that can be evaluated from anywhere, and clear errors.

Like tests/test_faults.py, the tests use the public commands and functions, so each can be run
against older code; what is new is imported inside the tests that need it.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest
from test_faults import (  # the CLI helpers of the first fault list
    _wide_console,  # noqa: F401  (autouse: rich prints whole lines)
    one_line,
    run,
)

from crop_marl.gridworld.generate import maze_pool
from crop_marl.gridworld.parallel_env import GridParallelEnv
from crop_marl.gridworld.registry import envs_dir, get_spec
from crop_marl.rl.config import RunConfig
from crop_marl.rl.train import evaluate_run, train

TINY = {"steps": 512, "eval_every": 512, "n_envs": 2, "hyperparams": {"n_steps": 256}}
RUN = "HoleyGrid__full-ppo__s0"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two finished tiny runs as a sweep lays them out: ROOT/HoleyGrid/<run_name>."""
    root = tmp_path_factory.mktemp("runs21")
    for observation in ("full", "radius"):
        config = RunConfig(observation=observation, **TINY)
        train(config, root / "HoleyGrid" / config.run_name)
    return root


def place(runs: Path, dest: Path, name: str = RUN) -> Path:
    """A copy of one of ``runs`` at ``dest``."""
    shutil.copytree(runs / "HoleyGrid" / name, dest)
    return dest


# -- 1. observations inside their dtype and their declared space --------------------------------


def test_mazes_stop_at_the_largest_layout_and_object_offsets_are_exact_up_to_it() -> None:
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"maze size .*<= 101.*got 131"):
        GridParallelEnv("Mazes", observation="object", size=131, pool_size=1)
    assert time.perf_counter() - start < 2
    env = GridParallelEnv(
        "Mazes", observation={"type": "object", "objects": ["goal"]}, size=101, pool_size=1
    )
    obs, _ = env.reset(seed=0)
    space = env.observation_space("agent_0")
    assert space.contains(obs["agent_0"])
    # agent at (99, 1), goal at (1, 99): the offset is (-98, 98), not a wrapped int8
    assert obs["agent_0"].tolist() == [[-98, 98]]


# -- 2. file names derived from names are unique -------------------------------------------------


def test_experiments_whose_names_sanitise_alike_get_figures_of_their_own(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "sweep"
    for experiment in ("exp one", "exp_one"):
        place(runs, root / experiment / RUN)
    code, _, err = run(["report", str(root), "--no-heatmaps", "--no-claims"], capsys)
    assert code == 0, err
    md = (root / "report" / "report.md").read_text()
    curves = sorted({line.split("(")[1].rstrip(")") for line in md.splitlines()
                     if line.startswith("![learning curves")})  # fmt: skip
    assert len(curves) == 2, curves
    assert "curves_exp_one.png" in curves  # a name that was already a file name keeps it
    assert all((root / "report" / c).is_file() for c in curves)


def test_heatmaps_of_runs_of_one_name_in_two_experiments_are_two_files(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = (place(runs, tmp_path / "sweep" / e / RUN) for e in ("expA", "expB"))
    out = tmp_path / "rep"
    code, _, err = run(
        ["report", str(tmp_path / "sweep"), "--out", str(out), "--no-claims", "--heatmap"]
        + [str(a), str(b)],
        capsys,
    )
    assert code == 0, err
    maps = sorted(p.name for p in out.glob("heatmap_*.png"))
    assert maps == [f"heatmap_expA-{RUN}.png", f"heatmap_expB-{RUN}.png"], maps


def test_videos_of_runs_of_one_name_in_two_experiments_are_two_files(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = (place(runs, tmp_path / e / RUN) for e in ("expA", "expB"))
    video = tmp_path / "v.gif"
    code, out, err = run(
        ["evaluate", str(a), str(b), "--env", "HoleyGrid", "--video", str(video)], capsys
    )
    assert code == 0, err
    written = sorted(p.name for p in tmp_path.glob("v-*.gif"))
    assert written == [f"v-expA-{RUN}-HoleyGrid.gif", f"v-expB-{RUN}-HoleyGrid.gif"], out
    code, _, err = run(
        ["evaluate", str(a), "--env", "HoleyGrid", "--env", "HoleyGrid", "--video", str(video)],
        capsys,
    )
    assert code == 2 and "error: --video:" in one_line(err) and "twice" in err


# -- 3. budgets below one rollout ----------------------------------------------------------------


def test_a_budget_below_one_rollout_is_refused_before_training(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ValueError, match=r"steps=512 is less than one rollout of 32,768 steps"):
        RunConfig(steps=512, n_envs=16).validate()
    argv = ["train", "--steps", "8", "--n-envs", "2", "--hyperparams", '{"n_steps": 64}']
    code, _, err = run([*argv, "--out", str(tmp_path), "--no-progress"], capsys)
    assert code == 2
    assert "error: steps=8 is less than one rollout of 128 steps" in one_line(err)
    assert not any(tmp_path.iterdir())  # nothing trained, nothing written


def test_a_large_grid_with_many_copies_is_refused_at_once(tmp_path: Path) -> None:
    layout = tmp_path / "big.txt"
    layout.write_text(get_spec("Mazes", size=101, pool_size=1).layouts[0].to_text())
    config = RunConfig(env=str(layout), observation="radius", n_envs=1024, steps=4096)
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"steps=4,096 is less than one rollout of 2,097,152"):
        config.validate()
    assert time.perf_counter() - start < 10


def test_a_steps_scale_below_one_rollout_is_refused_before_the_sweep(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(
        "seeds = 1\n[defaults]\nn_envs = 2\neval_every = 512\nhyperparams = { n_steps = 256 }\n"
        '[[experiment]]\nenv = "HoleyGrid"\nsteps = 512\n[[method]]\nobservation = "full"\n'
    )
    argv = ["sweep", str(spec), "--out", str(tmp_path / "o"), "--steps-scale", "0.5", "--dry-run"]
    code, _, err = run(argv, capsys)
    assert code == 2
    assert "--steps-scale 0.5" in one_line(err) and "steps=256 is less than one rollout" in err


# -- 4. bounded generation -----------------------------------------------------------------------


@pytest.mark.parametrize("size", [257, 10001])
def test_huge_mazes_are_refused_at_once_with_the_bound(size: int) -> None:
    # 257 was a traceback from bytes(); 10001 was still building after 60 s at 500 MB
    start = time.perf_counter()
    with pytest.raises(ValueError, match=rf"maze size .*<= 101.*got {size}"):
        get_spec("Mazes", size=size, pool_size=1)
    with pytest.raises(ValueError, match=rf"maze size .*<= 101.*got {size}"):
        GridParallelEnv("Mazes", size=size, pool_size=0)  # a fresh maze at every reset
    assert time.perf_counter() - start < 1


def test_impossible_distinct_pools_are_refused_at_once() -> None:
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"50 distinct 5x5 mazes.*'dfs'.*only 2 "):
        maze_pool(5, 50, distinct=True)
    with pytest.raises(ValueError, match=r"1,000 distinct 5x5 mazes"):
        get_spec("Mazes", size=5, pool_size=1000, distinct=True)
    with pytest.raises(ValueError, match=r"only 13 .*\(one excluded\)"):
        maze_pool(7, 14, distinct=True, exclude=get_spec("Maze7").layouts[0])
    assert time.perf_counter() - start < 1
    assert len(set(maze_pool(7, 14, distinct=True))) == 14  # the limit itself is reachable


def test_the_counts_of_what_a_size_can_hold_are_those_enumerated() -> None:
    from crop_marl.gridworld.generate import DFS_MAZES, count_dfs_mazes, spanning_trees

    assert [count_dfs_mazes(n) for n in (5, 7, 9)] == [DFS_MAZES[n] for n in (5, 7, 9)]
    assert [spanning_trees(n) for n in (5, 7, 9)] == [4, 192, 100352]  # OEIS A007341
    assert spanning_trees(101) == float("inf")


# -- 5. a non-finite value in one run's metrics --------------------------------------------------


def test_an_inf_in_one_runs_metrics_is_named_and_the_rest_reported(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "sweep"
    shutil.copytree(runs / "HoleyGrid", root / "HoleyGrid")
    bad = root / "HoleyGrid" / RUN / "metrics.csv"
    header, first, *rest = bad.read_text().splitlines()
    column = header.split(",").index("validation/return")
    cells = first.split(",")
    cells[column] = "inf"
    bad.write_text("\n".join([header, ",".join(cells), *rest]) + "\n")
    code, _, err = run(["report", str(root), "--no-heatmaps", "--no-claims"], capsys)
    assert code == 0, err
    md = (root / "report" / "report.md").read_text()
    assert f"{bad}, line 2: column 'validation/return' is 'inf', not a finite number" in md
    assert "radius" in md  # the other run is reported


# -- 6. evaluation needs only what it evaluates on -----------------------------------------------


def test_a_run_whose_training_env_is_gone_evaluates_on_another(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = place(runs, tmp_path / RUN)
    config_file = run_dir / "config.json"
    data = json.loads(config_file.read_text())
    data["config"]["env"] = "HoleyGridRetired"  # a name the registry no longer holds
    config_file.write_text(json.dumps(data))
    code, out, err = run(["evaluate", str(run_dir), "--env", "HoleyGridShift"], capsys)
    assert code == 0, err
    assert "HoleyGridShift" in out


def test_a_run_trained_on_a_relative_layout_path_evaluates_from_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    train_dir, other = tmp_path / "a", tmp_path / "b"
    (train_dir / "maps").mkdir(parents=True)
    other.mkdir()
    shutil.copy(envs_dir() / "holey_grid.txt", train_dir / "maps" / "grid.txt")
    monkeypatch.chdir(train_dir)
    config = RunConfig(env="maps/grid.txt", **{**TINY, "eval_envs": []})
    train(config, tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["config"]["env"]
    assert saved == str(train_dir / "maps" / "grid.txt")
    monkeypatch.chdir(other)
    result = evaluate_run(tmp_path / "run", "HoleyGrid")
    assert len(result.lengths) == 1
    os.remove(train_dir / "maps" / "grid.txt")  # nor does it need the layout it trained on
    assert len(evaluate_run(tmp_path / "run", "HoleyGridShift").lengths) == 1


# -- 7. clear errors -----------------------------------------------------------------------------


def test_step_and_reset_name_what_is_wrong() -> None:
    env = GridParallelEnv("HoleyGrid")
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"actions must be a dict .*got None"):
        env.step(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"actions for agent_9: no such agent"):
        env.step({"agent_0": 1, "agent_9": 0})
    with pytest.raises(ValueError, match=r"'layuot_index' .*did you mean 'layout_index'"):
        env.reset(options={"layuot_index": 0})
    env.reset(options={"options": 1})  # what PettingZoo's API test passes: still ignored


@pytest.mark.parametrize(
    ("options", "pattern"),
    [
        ({"pool_seed": -1}, r"pool_seed must be an integer >= 0 .*got -1"),
        ({"pool_seed": 2**32, "generator": "paper"}, r"pool_seed must be .*4294967295.*got 4294"),
    ],
)
def test_a_bad_pool_seed_is_named(options: dict, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        get_spec("Mazes", pool_size=1, **options)


def test_a_fifo_or_a_dangling_link_as_a_layout_says_what_it_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fifo, link = tmp_path / "pipe.txt", tmp_path / "link.txt"
    os.mkfifo(fifo)
    link.symlink_to(tmp_path / "gone.txt")
    for path, says in ((fifo, "is a FIFO, not a regular file"), (link, "which does not exist")):
        code, _, err = run(["render", str(path), "--out", str(tmp_path / "x.png")], capsys)
        assert code == 2
        assert says in one_line(err)
    assert f"is a link to {tmp_path / 'gone.txt'}" in err


def test_a_dry_run_shows_the_steps_a_finished_run_holds_and_the_mismatch(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o"
    run_dir = place(runs, out / "HoleyGrid" / RUN)
    data = json.loads((run_dir / "config.json").read_text())
    data["config"]["steps"] = 1024
    (run_dir / "config.json").write_text(json.dumps(data))
    spec = tmp_path / "s.toml"
    spec.write_text(
        "seeds = 1\n[defaults]\nn_envs = 2\neval_every = 512\nhyperparams = { n_steps = 256 }\n"
        '[[experiment]]\nenv = "HoleyGrid"\nsteps = 512\n[[method]]\nobservation = "full"\n'
    )
    code, _, err = run(["sweep", str(spec), "--out", str(out), "--dry-run"], capsys)
    assert code == 0, err
    assert "[finished]  steps 1,024 (planned 512)" in err
    assert f"note finished run HoleyGrid/{RUN}: steps 1024 (planned 512)" in err
