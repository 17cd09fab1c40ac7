"""One training run (crop_marl.rl.train): schedule, run directory, seeding, resuming, stopping and
errors.

Fast tests train tiny budgets (PPO with ``n_steps=256`` on 2 env copies: a 512-step rollout);
the learning test at the end is marked slow.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.logger import Logger

import crop_marl.rl.rundir as rundir_module
from crop_marl.gridworld.observations import make_observation
from crop_marl.gridworld.registry import get_spec
from crop_marl.rl.algorithms import distribution_checks, fast_torch_kwargs, fast_torch_learning
from crop_marl.rl.config import EvalTarget, RunConfig
from crop_marl.rl.protocol import ProtocolEval
from crop_marl.rl.rundir import is_finished
from crop_marl.rl.targets import resolve_target
from crop_marl.rl.train import evaluate_run, load_run, train
from crop_marl.rl.vec import make_vec_env

TINY = {"n_envs": 2, "hyperparams": {"n_steps": 256}}  # 512 SB3 steps a rollout
METRICS = ("return", "success", "holes", "collisions", "length")


def read_metrics(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def eval_columns(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Every evaluated figure of every row (no wall times)."""
    return [{k: v for k, v in row.items() if "/" in k or k == "steps"} for row in rows]


def same_json(a: Any, b: Any) -> bool:
    """Equal as saved (summaries hold NaN, which is not equal to itself)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def parameters(model: Any) -> list[torch.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


def tiny_run(path: Path, **overrides: Any) -> tuple[Path, dict[str, Any]]:
    config = RunConfig(
        **{"observation": "radius", "steps": 512, "eval_every": 512, **TINY, **overrides}
    )
    return path, train(config, path)


@pytest.fixture(scope="module")
def radius_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A tiny Radius run on HoleyGrid, recording the order of its writes and what it evaluated."""
    run_dir = tmp_path_factory.mktemp("runs") / "radius"
    config = RunConfig(
        env="HoleyGrid", observation="radius", seed=0, steps=2048, eval_every=768, **TINY
    )
    writes: list[tuple[str, set[str]]] = []
    evaluated: list[tuple[int, list[torch.Tensor]]] = []
    write_atomic, evaluate_all = rundir_module.write_atomic, ProtocolEval.evaluate_all

    def recording_write(path: Path, text: str) -> None:
        writes.append((path.name, {p.name for p in path.parent.iterdir()}))
        write_atomic(path, text)

    def recording_evaluate(self: ProtocolEval) -> dict[str, float]:
        evaluated.append((self.num_timesteps, parameters(self.model)))
        return evaluate_all(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rundir_module, "write_atomic", recording_write)
        mp.setattr(ProtocolEval, "evaluate_all", recording_evaluate)
        summary = train(config, run_dir)
    return {
        "dir": run_dir,
        "config": config,
        "summary": summary,
        "writes": writes,
        "evaluated": evaluated,
    }


# --- the run directory --------------------------------------------------------------------------


def test_run_directory_contents(radius_run: dict[str, Any]) -> None:
    run_dir = radius_run["dir"]
    names = {p.name for p in run_dir.iterdir()}
    assert names == {"config.json", "metrics.csv", "tb", "model.zip", "summary.json", "done"}
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["config"]["seed"] == 0 and saved["config"] == radius_run["config"].to_json()
    assert saved["run_name"] == "HoleyGrid__radius-ppo__s0"
    for package in ("python", "cpu", "numpy", "torch", "stable-baselines3", "supersuit"):
        assert saved["versions"][package]
    events = list((run_dir / "tb").rglob("events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert same_json(summary, radius_run["summary"])
    config, model = load_run(run_dir)
    assert config == radius_run["config"] and model.num_timesteps == summary["steps"]


def test_config_json_records_the_resolved_targets_and_observation(
    radius_run: dict[str, Any],
) -> None:
    """What reports read instead of re-deriving it: each target's env, bar and protocol."""
    saved = json.loads((radius_run["dir"] / "config.json").read_text())
    targets = {t["label"]: t for t in saved["targets"]}
    assert list(targets) == ["validation", "HoleyGridShift", "HoleyGridTarget"]
    columns = {k.split("/")[0] for k in read_metrics(radius_run["dir"])[0] if "/" in k}
    assert columns == set(targets)
    validation = targets["validation"]
    assert validation["env"] == "HoleyGrid" and validation["threshold"] == 40
    assert validation["threshold"] == radius_run["summary"]["threshold"]
    shift = targets["HoleyGridShift"]
    assert shift["threshold"] == get_spec("HoleyGridShift").threshold == 38
    assert (shift["episodes"], shift["deterministic"], shift["is_pool"]) == (1, True, False)
    assert (shift["n_agents"], shift["max_steps"], shift["step_limit"]) == (1, 100, "truncate")
    assert saved["observation_params"] == {"type": "radius", "rho": [2, 2]}
    assert make_observation(saved["observation_params"]) == make_observation("radius")
    assert shift["observation_params"] == saved["observation_params"]


def test_resolve_target_gives_the_run_protocol_and_the_envs_own() -> None:
    config = RunConfig(env="Maze7", observation="object", eval_episodes=5)
    validation = resolve_target(config)
    assert validation.label == "validation" and validation.options == config.env_options()
    pool = resolve_target(config, "Mazes7")
    assert (
        pool.label == "Mazes7" and pool.is_pool and pool.threshold == get_spec("Mazes7").threshold
    )
    assert (pool.episodes, pool.deterministic) == (5, False)  # the run's override
    assert (pool.protocol.episodes, pool.protocol.deterministic) == (100, False)  # the env's
    # Object's types are the env's: a maze has no holes, so three types, bound per target
    assert (
        pool.observation.types == validation.observation.types and len(pool.observation.types) == 3
    )
    holey = resolve_target(config, "HoleyGrid:n_agents=2")
    assert holey.label == "HoleyGrid@2a" and holey.n_agents == 2
    assert holey.unfit(pool.observation_space) == (
        "HoleyGrid@2a: observation shape (5, 2) != the policy's (3, 2)"
    )
    assert pool.unfit(validation.observation_space) is None


def test_done_is_written_last(radius_run: dict[str, Any]) -> None:
    writes = radius_run["writes"]
    assert [name for name, _ in writes] == ["config.json", "summary.json", "done"]
    _, present = writes[-1]
    assert {"config.json", "metrics.csv", "tb", "model.zip", "summary.json"} <= present


def test_evaluation_schedule_and_columns(radius_run: dict[str, Any]) -> None:
    rows = read_metrics(radius_run["dir"])
    # Evaluations run when a rollout starts (after an update) once eval_every steps have
    # passed, and once more at the end: crossings of 768 and 1536 are scored at the rollouts
    # starting at 1024 and 1536, the end at 2048.
    assert [int(float(r["steps"])) for r in rows] == [0, 1024, 1536, 2048]
    labels = ["validation", "HoleyGridShift", "HoleyGridTarget"]
    expected = ["steps"] + [f"{label}/{m}" for label in labels for m in METRICS]
    assert list(rows[0]) == expected + ["wall_time", "eval_seconds"]
    summary = radius_run["summary"]
    assert summary["steps"] == 2048 and summary["stopped_early"] is False
    assert summary["final"] == pytest.approx({k: float(v) for k, v in rows[-1].items() if "/" in k})
    assert summary["skipped_eval_envs"] == {}


def test_every_evaluation_scores_the_model_of_its_step(radius_run: dict[str, Any]) -> None:
    evaluated = radius_run["evaluated"]
    assert [step for step, _ in evaluated] == [0, 1024, 1536, 2048]
    _, model = load_run(radius_run["dir"])
    final = parameters(model)
    assert all(torch.equal(a, b) for a, b in zip(evaluated[-1][1], final, strict=True))
    # each evaluation saw a model updated since the one before
    for (_, before), (_, after) in zip(evaluated, evaluated[1:], strict=False):
        assert not all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_evaluation_does_not_train(tmp_path: Path) -> None:
    config = RunConfig(env="Maze7", observation="radius", eval_episodes=5, n_envs=2)
    model = PPO("MlpPolicy", make_vec_env(config.env_options(), 2, seed=0), seed=0, device="cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))
    callback = ProtocolEval(config, tmp_path, model.observation_space)
    callback.init_callback(model)
    assert [(t.label, t.episodes, t.deterministic) for t in callback.targets] == [
        ("validation", 5, False),
        ("Mazes7", 5, False),
    ]
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    optimizer = repr(model.policy.optimizer.state_dict())
    rng = torch.get_rng_state()
    row = callback.evaluate_all()
    assert row["steps"] == 0 and {"validation/return", "Mazes7/return"} <= set(row)
    after = model.policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert repr(model.policy.optimizer.state_dict()) == optimizer
    assert torch.equal(torch.get_rng_state(), rng)  # sampled evaluation left no trace
    assert model.num_timesteps == 0


def test_how_often_a_run_evaluates_does_not_change_its_training(tmp_path: Path) -> None:
    # Maze evaluations sample actions; they must not draw from the training run's generators
    models = []
    for every in (256, 4096):
        run_dir, _ = tiny_run(
            tmp_path / str(every),
            env="Maze7",
            steps=1024,
            eval_every=every,
            eval_episodes=5,
            eval_envs=[],
        )
        models.append(parameters(load_run(run_dir)[1]))
    assert len(read_metrics(tmp_path / "256")) == 3 and len(read_metrics(tmp_path / "4096")) == 2
    assert all(torch.equal(a, b) for a, b in zip(*models, strict=True))


def test_multi_agent_run_counts_every_agent_slot_and_reports_each_agent(tmp_path: Path) -> None:
    # 2 copies x 2 agents: 4 SB3 steps per env step, a 1024-step rollout
    run_dir, summary = tiny_run(tmp_path / "run", env="HoleyGrid_2a", steps=2048, eval_every=1024)
    rows = read_metrics(run_dir)
    assert [r["steps"] for r in rows] == ["0", "1024", "2048"]
    for label in ("validation", "HoleyGridShift_2a", "HoleyGridShift2_2a", "HoleyGridTarget_2a"):
        assert {f"{label}/return_agent0", f"{label}/return_agent1"} <= set(rows[0])
    for row in rows:
        agents = (
            float(row["validation/return_agent0"]) + float(row["validation/return_agent1"])
        ) / 2
        assert float(row["validation/return"]) == pytest.approx(agents)
    assert summary["steps"] == 2048


def test_a2c_run(tmp_path: Path) -> None:
    run_dir, summary = tiny_run(tmp_path / "run", algo="a2c", hyperparams={})
    config, model = load_run(run_dir)
    assert config.algo == "a2c" and type(model).__name__ == "A2C"
    assert summary["method"] == "radius-a2c" and summary["steps"] >= 512


# --- seeding ------------------------------------------------------------------------------------


def test_same_seed_same_metrics_other_seed_other_metrics(tmp_path: Path) -> None:
    # sampled evaluation episodes make the figures sensitive to every difference
    common = {
        "steps": 1024,
        "eval_episodes": 4,
        "eval_deterministic": False,
        "eval_envs": ["HoleyGridShift"],
    }
    a = eval_columns(read_metrics(tiny_run(tmp_path / "a", seed=1, **common)[0]))
    b = eval_columns(read_metrics(tiny_run(tmp_path / "b", seed=1, **common)[0]))
    c = eval_columns(read_metrics(tiny_run(tmp_path / "c", seed=2, **common)[0]))
    assert [int(float(r["steps"])) for r in a] == [0, 512, 1024]  # the end is not evaluated twice
    assert a == b
    assert [r["validation/return"] for r in a] != [r["validation/return"] for r in c]


# --- resuming -----------------------------------------------------------------------------------


def test_unfinished_run_is_redone_finished_run_left_alone_unless_forced(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    (run_dir / "tb").mkdir(parents=True)
    # a crashed run's leftovers: run files only (anything else is refused, tests/test_faults.py)
    (run_dir / "metrics.csv").write_text("steps\n999999\n")
    (run_dir / ".model.tmp.zip").write_text("half a model")
    (run_dir / "tb" / "events.out.tfevents.1.host.1.0").write_text("")
    config = RunConfig(observation="radius", steps=512, eval_every=512, **TINY)

    summary = train(config, run_dir)
    assert is_finished(run_dir) and not (run_dir / ".model.tmp.zip").exists()
    assert [r["steps"] for r in read_metrics(run_dir)] == ["0", "512"]
    assert not (run_dir / "tb" / "events.out.tfevents.1.host.1.0").exists()

    done, model = (run_dir / "done").read_text(), (run_dir / "model.zip").read_bytes()
    (run_dir / "error.txt").write_text("from an earlier attempt\n")
    assert same_json(train(config, run_dir), summary)  # finished: nothing is redone
    assert (run_dir / "error.txt").exists() and (run_dir / "done").read_text() == done
    assert (run_dir / "model.zip").read_bytes() == model

    train(config, run_dir, force=True)
    assert is_finished(run_dir) and not (run_dir / "error.txt").exists()


# --- early stopping -----------------------------------------------------------------------------


def test_reachable_stop_ends_the_run_after_the_first_evaluation_past_the_start(
    tmp_path: Path,
) -> None:
    run_dir, summary = tiny_run(tmp_path / "run", steps=100_000, stop=-1000)
    assert [r["steps"] for r in read_metrics(run_dir)] == ["0", "512"]
    assert summary["stopped_early"] is True
    # learn() ends at the first step of the next rollout, before any further update
    assert 512 <= summary["steps"] < 1024
    assert is_finished(run_dir)


# --- loading and evaluating a finished run ------------------------------------------------------


def test_full_observation_does_not_evaluate_on_another_grid_size(tmp_path: Path) -> None:
    run_dir, summary = tiny_run(
        tmp_path / "full", observation="full", eval_envs=["HoleyGridShift", "Maze11"]
    )
    assert "shape (11, 11)" in summary["skipped_eval_envs"]["Maze11"]
    assert not any(k.startswith("Maze11/") for k in read_metrics(run_dir)[0])
    with pytest.raises(ValueError, match=r"observation shape \(11, 11\) != the policy's \(7, 9\)"):
        evaluate_run(run_dir, "Maze11")
    assert evaluate_run(run_dir, "HoleyGridShift").returns.shape == (1, 1)  # same size: fine


def test_evaluate_run_needs_a_finished_run(tmp_path: Path, radius_run: dict[str, Any]) -> None:
    with pytest.raises(FileNotFoundError, match="no 'done' marker"):
        evaluate_run(tmp_path / "missing", "HoleyGrid")
    unfinished = tmp_path / "unfinished"
    shutil.copytree(radius_run["dir"], unfinished)
    (unfinished / "done").unlink()
    with pytest.raises(FileNotFoundError, match="not a finished run"):
        evaluate_run(unfinished, "HoleyGrid")


def test_evaluate_run_uses_each_envs_protocol(radius_run: dict[str, Any]) -> None:
    run_dir, summary = radius_run["dir"], radius_run["summary"]
    holey = evaluate_run(run_dir, "HoleyGrid")
    assert holey.returns.shape == (1, 1)  # one greedy episode
    assert holey.mean_return == summary["final"]["validation/return"]  # the saved model's
    maze = evaluate_run(run_dir, "Maze7")  # Radius is size-independent
    assert maze.returns.shape == (100, 1)
    again = evaluate_run(run_dir, "Maze7")
    assert np.array_equal(maze.returns, again.returns) and np.array_equal(
        maze.lengths, again.lengths
    )
    greedy = evaluate_run(run_dir, "Maze7", episodes=3, deterministic=True)
    assert greedy.returns.shape == (3, 1) and len(set(greedy.returns[:, 0])) == 1


@pytest.mark.parametrize(
    "observation",
    [
        "radius",
        "action",
        {"type": "object", "objects": ["wall", "field", "goal", "hole", "other"]},
    ],
    ids=["radius", "action", "object"],
)
def test_one_agent_policy_plays_with_four_agents(tmp_path: Path, observation: Any) -> None:
    run_dir, _ = tiny_run(tmp_path / "run", observation=observation, eval_envs=[])
    result = evaluate_run(run_dir, "HoleyGrid:n_agents=4")
    assert result.returns.shape == (1, 4) and result.lengths.shape == (1,)
    assert 1 <= result.lengths[0] <= 100


def test_default_object_observation_grows_with_other_agents(tmp_path: Path) -> None:
    # Object's default types are what the env holds: a fifth type (Other) with several agents
    run_dir, _ = tiny_run(tmp_path / "run", observation="object", eval_envs=[])
    with pytest.raises(ValueError, match=r"shape \(5, 2\) != the policy's \(4, 2\)"):
        evaluate_run(run_dir, "HoleyGrid:n_agents=4")


# --- configuration ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("algo", "dqn", "algo must be one of"),
        ("steps", 0, "steps must be a positive integer"),
        ("n_envs", 0, "n_envs must be a positive integer"),
        ("eval_every", True, "eval_every must be a positive integer"),
        ("eval_episodes", 0, "eval_episodes must be >= 1"),
        ("env", "Nope", "unknown environment 'Nope'"),
        ("observation", "nosuch", "unknown observation type 'nosuch'"),
        ("eval_envs", ["HoleyGrid:foo=1"], "options are n_agents=N and random_start=0|1"),
        ("eval_envs", ["Nope"], "unknown environment 'Nope'"),
        ("fast_torch", "yes", "fast_torch must be true or false"),
    ],
)
def test_bad_config_fails_before_anything_is_written(
    tmp_path: Path, field: str, value: Any, message: str
) -> None:
    config = RunConfig(**{field: value})
    with pytest.raises(ValueError, match=message):
        train(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_config_round_trips_through_json() -> None:
    config = RunConfig(env="Maze7", observation={"type": "radius", "rho": 3}, eval_envs=["Maze11"])
    assert RunConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="unknown run config keys"):
        RunConfig.from_json({**config.to_json(), "stepz": 3})


def test_eval_target_parsing() -> None:
    assert EvalTarget.parse("HoleyGrid:n_agents=4") == EvalTarget("HoleyGrid", n_agents=4)
    assert EvalTarget.parse("HoleyGrid:n_agents=4").label == "HoleyGrid@4a"
    target = EvalTarget.parse("Maze7:random_start=1,n_agents=2")
    assert (target.random_start, target.n_agents, target.label) == (True, 2, "Maze7@2a@random")
    assert EvalTarget.parse({"env": "Maze7"}) == EvalTarget("Maze7")
    for bad in ("HoleyGrid:n_agents=x", "HoleyGrid:foo=1", {"env": "Maze7", "x": 1}, {}):
        with pytest.raises(ValueError, match="eval env"):
            EvalTarget.parse(bad)


# --- fast_torch: the same algorithm, faster ----------------------------------------------------


def _ppo_parameters_after(
    updates: int, fast_torch: bool, optimizer: str = "policy_kwargs"
) -> torch.Tensor:
    """PPO's parameters after ``updates`` updates; ``optimizer`` says how a fused Adam is made:
    ``policy_kwargs`` (what train() does), ``rebuilt`` (replaced after construction, as this
    project did before) or ``fused_only`` (``optimizer_kwargs=dict(fused=True)`` alone)."""
    venv = make_vec_env({"env": "HoleyGrid", "observation": "radius"}, 2, seed=0, backend="native")
    hyper: dict = {"n_steps": 64, "batch_size": 32}
    if optimizer == "policy_kwargs":
        hyper = fast_torch_kwargs("ppo", fast_torch, hyper)
    elif optimizer == "fused_only":
        hyper["policy_kwargs"] = {"optimizer_kwargs": {"fused": True}}
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", **hyper)
    if optimizer == "rebuilt":
        settings = {k: v for k, v in model.policy.optimizer.defaults.items() if k != "foreach"}
        model.policy.optimizer = torch.optim.Adam(
            model.policy.parameters(), **{**settings, "fused": True}
        )
    with fast_torch_learning(model, fast_torch):  # what train() runs
        assert bool(model.policy.optimizer.defaults.get("fused")) is (
            fast_torch or optimizer != "policy_kwargs"
        )
        model.learn(total_timesteps=updates * 128)
    return torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach()


def test_fast_torch_trains_the_same_parameters_to_float_rounding() -> None:
    reference = _ppo_parameters_after(4, fast_torch=False)
    fast = _ppo_parameters_after(4, fast_torch=True)
    assert not torch.equal(reference, _ppo_parameters_after(3, fast_torch=False))  # it trains
    # 4 updates x 10 epochs x 4 minibatches of Adam steps: only rounding apart (measured ~1e-7;
    # dropping SB3's eps = 1e-5 for torch's 1e-8 instead moves them by ~1e-2)
    assert torch.allclose(reference, fast, rtol=0, atol=1e-5)


def test_sb3_building_fused_adam_equals_rebuilding_it_but_only_with_sb3s_eps() -> None:
    built = _ppo_parameters_after(4, fast_torch=True)
    # the optimizer SB3 builds from policy_kwargs is the one this project rebuilt before: the
    # same parameters bit for bit
    assert torch.equal(built, _ppo_parameters_after(4, fast_torch=True, optimizer="rebuilt"))
    # optimizer_kwargs=dict(fused=True) alone drops the eps = 1e-5 SB3 sets only without any
    # optimizer_kwargs: torch's 1e-8 then gives other updates
    fused_only = _ppo_parameters_after(4, fast_torch=True, optimizer="fused_only")
    assert not torch.allclose(built, fused_only, rtol=0, atol=1e-4)


def test_fast_torch_kwargs_set_fused_adam_for_ppo_only_and_keep_a_runs_own_optimizer() -> None:
    venv = make_vec_env({"env": "HoleyGrid", "observation": "full"}, 2, seed=0)
    hyper = fast_torch_kwargs(
        "ppo", True, {"learning_rate": 1e-3, "policy_kwargs": {"net_arch": [8]}}
    )
    ppo = PPO("MlpPolicy", venv, seed=0, device="cpu", **hyper)
    settings = ppo.policy.optimizer.defaults
    assert settings["fused"] is True and settings["eps"] == 1e-5 and settings["lr"] == 1e-3
    assert ppo.policy.net_arch == [8]  # the run's other policy_kwargs stay
    default = PPO("MlpPolicy", venv, seed=0, device="cpu", learning_rate=1e-3)
    assert {k: v for k, v in settings.items() if k not in ("fused", "foreach")} == {
        k: v for k, v in default.policy.optimizer.defaults.items() if k not in ("fused", "foreach")
    }
    assert fast_torch_kwargs("ppo", False, {"n_steps": 8}) == {"n_steps": 8}
    assert fast_torch_kwargs("a2c", True, {}) == {}  # RMSprop has no fused kernel
    own = {"policy_kwargs": {"optimizer_kwargs": {"eps": 1e-3}}}
    assert fast_torch_kwargs("ppo", True, own) == own
    a2c = A2C("MlpPolicy", venv, seed=0, device="cpu", **fast_torch_kwargs("a2c", True, {}))
    assert type(a2c.policy.optimizer) is torch.optim.RMSprop


def test_distribution_checks_are_restored_and_a_diverged_run_still_fails() -> None:
    from torch.distributions import Distribution

    default = Distribution._validate_args
    venv = make_vec_env({"env": "HoleyGrid", "observation": "radius"}, 2, seed=0, backend="native")
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", n_steps=64, batch_size=32)
    with torch.no_grad():
        for parameter in model.policy.action_net.parameters():
            parameter.fill_(float("nan"))
    with (
        pytest.raises(RuntimeError, match="probability tensor contains"),
        distribution_checks(False),
    ):
        assert Distribution._validate_args is False
        model.learn(total_timesteps=128)
    assert Distribution._validate_args is default


def test_runs_record_fast_torch_and_train_with_it_off(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train(RunConfig(steps=512, fast_torch=False, **TINY), run_dir)
    assert json.loads((run_dir / "config.json").read_text())["config"]["fast_torch"] is False
    assert RunConfig().fast_torch is True


# --- learning (slow) ----------------------------------------------------------------------------


@pytest.mark.slow
def test_radius_ppo_solves_holey_grid_and_its_shift(tmp_path: Path, record_property: Any) -> None:
    # The paper's C1/C3 for Radius CROP, seed 0. Measured here: Validation 40 at 24,576 steps
    # (~27 s on a shared 2-core machine), HoleyGridShift 40.
    config = RunConfig(env="HoleyGrid", observation="radius", seed=0, steps=150_000, stop=40)
    summary = train(config, tmp_path / "radius")
    record_property("radius_summary", json.dumps(summary))
    print("radius:", summary["steps_to_threshold"], summary["final"])
    assert summary["stopped_early"] and summary["final"]["validation/return"] >= 40
    assert summary["steps_to_threshold"] <= 150_000
    assert summary["final"]["HoleyGridShift/return"] >= 38
    assert evaluate_run(tmp_path / "radius", "HoleyGridShift").mean_return >= 38


@pytest.mark.slow
def test_full_observation_ppo_with_the_same_budget(tmp_path: Path, record_property: Any) -> None:
    # Reported, not asserted: Full Observation may or may not reach 40 in 150k steps, and the
    # paper's claim is that it fails the shift (measured here: 42 at 122,880 steps, shift -52;
    # ~50 s of CPU).
    config = RunConfig(env="HoleyGrid", observation="full", seed=0, steps=150_000, stop=40)
    summary = train(config, tmp_path / "full")
    record_property("full_summary", json.dumps(summary))
    print("full:", summary["steps_to_threshold"], summary["final"])
    rows = read_metrics(tmp_path / "full")
    assert len(rows) >= 2 and is_finished(tmp_path / "full")
    assert {"validation/return", "HoleyGridShift/return"} <= set(summary["final"])
