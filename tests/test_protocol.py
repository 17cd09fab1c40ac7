"""The authors' protocol as options: the step limit as a termination, A2C's schedules, evaluation
before the update, and Object's tie rules (docs: README "Reproducing the paper")."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import PAPER_A2C
from stable_baselines3 import A2C

from crop_marl import parallel_env
from crop_marl.experiments.sweep_spec import SpecError, load_spec
from crop_marl.gridworld.crop import Object, object_offsets
from crop_marl.gridworld.grid import FIELD, GOAL, WALL
from crop_marl.rl.config import RunConfig
from crop_marl.rl.schedules import LinearSchedule, parse_schedule, resolve
from crop_marl.rl.train import load_run, train
from crop_marl.rl.vec import make_vec_env

SPECS = Path(__file__).parent.parent / "examples" / "specs"


def read_rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


# --- the step limit -----------------------------------------------------------------------------


@pytest.mark.parametrize("vec", ["native", "supersuit"])
def test_terminate_step_limit_reaches_sb3_as_a_done_without_timeout(vec: str) -> None:
    options = {"env": "Maze11", "observation": "radius", "max_steps": 3}
    for step_limit, bootstrapped in (("truncate", True), ("terminate", False)):
        venv = make_vec_env({**options, "step_limit": step_limit}, 2, seed=0, backend=vec)
        venv.reset()
        for _ in range(3):
            _, _, dones, infos = venv.step(np.zeros(2, dtype=np.int64))  # Up: a wall at start
        assert dones.all()
        assert [info["TimeLimit.truncated"] for info in infos] == [bootstrapped] * 2
        venv.close()


def test_parallel_env_terminates_at_the_limit_when_asked() -> None:
    env = parallel_env("HoleyGrid_2a", max_steps=1, step_limit="terminate")
    env.reset(seed=0)
    _, _, terms, truncs, infos = env.step({a: 3 for a in env.agents})  # Left: into the wall
    assert all(terms.values()) and not any(truncs.values())
    assert not any(info["TimeLimit.truncated"] for info in infos.values())
    assert env.agents == []


# --- schedules ----------------------------------------------------------------------------------


def test_linear_schedules_are_the_papers_a2c_formulas() -> None:
    lr = parse_schedule("learning_rate", {"schedule": "linear", "start": 5e-4, "end": 0.0})
    ent = parse_schedule(
        "ent_coef", {"schedule": "linear", "start": 0.1, "end": 0.001, "steps": 495_000}
    )
    total = 200_000
    for t in (0, 8192, 100_000, 199_980, 200_000, 600_000):
        assert ent.value(t, total) == pytest.approx(0.1 * max(1 - t / 5e5, 0.01))
    sb3_lr = lr.sb3(total)
    for remaining in (1.0, 0.5, 0.01, 0.0):
        assert sb3_lr(remaining) == pytest.approx(remaining * 5e-4)


@pytest.mark.parametrize(
    ("name", "table", "message"),
    [
        ("gamma", {"schedule": "linear", "start": 1, "end": 0}, "cannot be a schedule"),
        ("ent_coef", {"schedule": "cosine", "start": 1, "end": 0}, "kind must be one of"),
        ("ent_coef", {"schedule": "linear", "start": "a", "end": 0}, "start must be a finite"),
        ("ent_coef", {"schedule": "linear", "start": 1, "end": 0, "stpes": 3}, "unknown keys"),
        ("ent_coef", {"schedule": "linear", "start": 1, "end": 0, "steps": 0}, "steps must be"),
    ],
)
def test_bad_schedules_are_refused_naming_the_problem(
    name: str, table: dict[str, Any], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        parse_schedule(name, table)
    with pytest.raises(ValueError, match=message):
        RunConfig(algo="a2c", hyperparams={name: table}).validate()


def test_a2c_with_the_papers_schedules_updates_with_them(tmp_path: Path) -> None:
    hyper = dict(PAPER_A2C)
    kwargs, per_update = resolve(hyper, 1000)
    assert kwargs["ent_coef"] == 0.1 and set(per_update) == {"ent_coef"}
    assert isinstance(per_update["ent_coef"], LinearSchedule)
    config = RunConfig(
        env="Maze7", observation="full", algo="a2c", steps=1000, eval_every=1000, n_envs=2,
        eval_episodes=2, eval_envs=[], hyperparams=hyper,
    )  # fmt: skip
    train(config, tmp_path / "run")
    _, model = load_run(tmp_path / "run")
    assert isinstance(model, A2C)
    # the last update ran at 1000 steps (A2C: 5 steps x 2 envs a rollout)
    assert model.ent_coef == pytest.approx(0.1 * (1 - 1000 / 5e5))
    # SB3 sets the rate from the progress after each rollout: 0 for the last update
    assert model.policy.optimizer.param_groups[0]["lr"] == 0.0
    assert model.lr_schedule(0.5) == pytest.approx(2.5e-4)
    assert model.policy.optimizer.defaults["eps"] == 0.1 and model.vf_coef == 0.25


# --- evaluation timing --------------------------------------------------------------------------


def test_before_update_timing_scores_the_same_models_one_rollout_later(tmp_path: Path) -> None:
    # PPO with a 512-step rollout evaluated every rollout: the before-update row at step k·512
    # scores the model the after-update row at (k−1)·512 scored (the same training, seeded)
    common = {
        "observation": "radius", "steps": 2048, "eval_every": 512, "n_envs": 2,
        "hyperparams": {"n_steps": 256}, "eval_episodes": 3, "eval_deterministic": False,
        "eval_envs": ["HoleyGridShift"],
    }  # fmt: skip
    train(RunConfig(**common), tmp_path / "a")
    train(RunConfig(**common, eval_timing="before_update"), tmp_path / "b")
    after, before = read_rows(tmp_path / "a"), read_rows(tmp_path / "b")
    assert [int(r["steps"]) for r in after] == [0, 512, 1024, 1536, 2048]
    assert [int(r["steps"]) for r in before] == [0, 512, 1024, 1536, 2048]
    keys = [k for k in after[0] if "/" in k]
    shifted = [{k: r[k] for k in keys} for r in before[1:]]
    assert shifted == [{k: r[k] for k in keys} for r in after[:-1]]


def test_before_update_stop_keeps_the_model_it_scored(tmp_path: Path) -> None:
    config = RunConfig(
        observation="radius", steps=4096, eval_every=512, n_envs=2, stop=-1000,
        hyperparams={"n_steps": 256}, eval_timing="before_update",
    )  # fmt: skip
    summary = train(config, tmp_path / "run")
    rows = read_rows(tmp_path / "run")
    # step 0 does not stop a run; the first rollout's evaluation does, before any update
    assert [int(r["steps"]) for r in rows] == [0, 512]
    assert summary["stopped_early"] and summary["steps"] == 512


def test_protocol_options_are_checked() -> None:
    with pytest.raises(ValueError, match="eval_timing must be one of"):
        RunConfig(eval_timing="sometimes").validate()
    with pytest.raises(ValueError, match="step_limit must be one of"):
        RunConfig(step_limit="never").validate()


# --- Object's ties ------------------------------------------------------------------------------


def test_object_tie_rules_pick_different_equally_near_cells() -> None:
    grid = np.full((5, 5), FIELD, dtype=np.int8)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = WALL
    grid[2, 2] = 2  # the agent; goals left and right of it, at the same distance
    grid[2, 1] = grid[2, 3] = GOAL
    reading = object_offsets(grid, (GOAL,), 1, (2, 2), "reading")
    reverse = object_offsets(grid, (GOAL,), 1, (2, 2), "reverse")
    assert reading.tolist() == [[0, -1]] and reverse.tolist() == [[0, 1]]
    # nearest first still holds under every rule
    grid[2, 3] = FIELD
    for ties in ("reading", "reverse", "authors", "numpy"):
        assert object_offsets(grid, (GOAL,), 1, (2, 2), ties).tolist() == [[0, -1]]
    with pytest.raises(ValueError, match="ties must be one of"):
        Object(ties="random")
    assert Object(ties="reverse").describe().endswith(",ties=reverse)")


# --- the specs ----------------------------------------------------------------------------------


def test_paper_spec_is_the_authors_protocol_and_modern_keeps_todays() -> None:
    paper = load_spec(SPECS / "paper.toml").runs()
    modern = load_spec(SPECS / "paper_modern.toml").runs()
    assert len(paper) == len(modern) == 176
    objects = 0
    for run in paper:
        assert run.config.step_limit == "terminate"
        assert run.config.eval_timing == "before_update"
        if isinstance(run.config.observation, dict) and run.config.observation["type"] == "object":
            assert run.config.observation["ties"] == "authors"  # the authors' tie order
            # the paper's text: eta = 1 on the holey grids, eta = 2 in every maze
            assert run.config.observation["eta"] == (1 if run.experiment == "HoleyGrid" else 2)
            objects += 1
        if run.config.algo == "a2c":
            assert run.config.hyperparams["vf_coef"] == 0.25
            assert run.config.hyperparams["ent_coef"]["schedule"] == "linear"
            assert run.config.hyperparams == PAPER_A2C
    for run in modern:
        assert run.config.step_limit == "truncate" and run.config.eval_timing == "after_update"
        assert run.config.hyperparams == {}
    assert objects == 4 * 8
    keys = [r.key for r in paper]
    assert keys == [r.key for r in modern]


def test_spec_refuses_unknown_protocol_values(tmp_path: Path) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(
        '[defaults]\nstep_limit = "stop"\n[[experiment]]\nenv = "HoleyGrid"\n'
        '[[method]]\nobservation = "full"\n'
    )
    with pytest.raises(SpecError, match="step_limit"):
        load_spec(spec)


def test_ablation_specs_hold_every_arm_with_the_seeds_the_issue_asks_for() -> None:
    def count(name: str) -> dict[str, int]:
        runs = load_spec(SPECS / f"ablation_{name}.toml").runs()
        counts: dict[str, int] = {}
        for run in runs:
            counts[run.experiment] = counts.get(run.experiment, 0) + 1
        return counts

    # (a) four observations: 32 seeds stopping at 40, 16 at 42, 16 on a fixed 150k budget
    assert count("stop_rule") == {"stop40": 128, "stop42": 64, "fixed150k": 64}
    stop_rule = {
        r.experiment: r.config for r in load_spec(SPECS / "ablation_stop_rule.toml").runs()
    }
    assert (stop_rule["stop42"].stop, stop_rule["fixed150k"].stop) == (42.0, None)
    assert stop_rule["fixed150k"].steps == 150_000
    # (b) both step limits on Mazes7 and Mazes11, five PPO methods, 8 seeds
    assert count("step_limit") == dict.fromkeys(
        ["Mazes7-terminate", "Mazes7-truncate", "Mazes11-terminate", "Mazes11-truncate"], 40
    )
    # (c) four tie rules on HoleyGrid, Mazes7 and Mazes11; (d) both pools, every method
    assert count("object_ties") == {
        f"{env}-{rule}": 8
        for env in ("HoleyGrid", "Mazes7", "Mazes11")
        for rule in ("reading", "reverse", "numpy", "authors")
    }
    assert count("pool_diversity") == {"Mazes7": 48, "DistinctMazes7": 48}
    # (e) Object's eta 1 and 2 on the three maze benchmarks, the authors' tie order
    assert count("object_eta") == {
        f"{env}-eta{eta}": 8 for env in ("Mazes7", "Maze11", "Mazes11") for eta in (1, 2)
    }
    for run in load_spec(SPECS / "ablation_object_eta.toml").runs():
        assert run.config.observation["ties"] == "authors"
        assert run.config.observation["eta"] == int(run.experiment[-1])


def test_experiment_seeds_override_the_spec_and_runs_stay_seed_major(tmp_path: Path) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(
        'seeds = 2\n[[experiment]]\nenv = "HoleyGrid"\nname = "a"\nseeds = [0, 5]\n'
        '[[experiment]]\nenv = "HoleyGrid"\nname = "b"\n[[method]]\nobservation = "full"\n'
    )
    runs = load_spec(spec).runs()
    assert [(r.experiment, r.config.seed) for r in runs] == [("a", 0), ("b", 0), ("b", 1), ("a", 5)]
    assert [r.config.seed for r in load_spec(spec).runs(seeds=1)] == [0, 0]  # --seeds overrides
    spec.write_text(spec.read_text().replace("[0, 5]", "[1, 1]"))
    with pytest.raises(SpecError, match="seeds"):
        load_spec(spec)
