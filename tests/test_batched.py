"""The batched trainer (crop_marl.rl.batched): run directories as SB3's, batches equal to single
runs, early stops, budgets, resumption, A2C, multi-agent, refusals.

Tiny budgets (PPO rollouts of 128 steps on 2 env copies); the distribution-level comparison with
SB3 (16 seeds each) is marked slow.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import PAPER_A2C
from stable_baselines3 import A2C, PPO

from crop_marl.rl.batched import batch_key, resolve_device, train_batch, unsupported
from crop_marl.rl.config import RunConfig
from crop_marl.rl.train import load_run, train
from crop_marl.rl.vec import make_vec_env

TINY = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}  # 256 steps a rollout on 2 copies


def config(seed: int = 0, **overrides: Any) -> RunConfig:
    values: dict[str, Any] = {
        "env": "HoleyGrid",
        "observation": "radius",
        "seed": seed,
        "steps": 1024,
        "eval_every": 512,
        "n_envs": 2,
        "hyperparams": dict(TINY),
        "trainer": "batched",
        **overrides,
    }
    return RunConfig(**values)


def rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def evaluated(run_dir: Path) -> list[dict[str, str]]:
    """metrics.csv without the wall-clock columns."""
    return [
        {k: v for k, v in row.items() if k not in ("wall_time", "eval_seconds")}
        for row in rows(run_dir)
    ]


def tensorboard_tags(run_dir: Path) -> set[str]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags: set[str] = set()
    for events in (run_dir / "tb").iterdir():
        acc = EventAccumulator(str(events))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
    return tags


def parameters(model: Any) -> list[torch.Tensor]:
    return [p.detach() for p in model.policy.parameters()]


def test_run_directory_is_sb3s(tmp_path: Path) -> None:
    """Same files, columns, evaluation steps, summary keys and initial evaluation as an SB3 run of
    the same config; model.zip loads with PPO.load and acts; config.json says who trained it."""
    ours = config(seed=3)
    sb3 = config(seed=3, trainer="sb3", vec="native")
    train_batch([ours], [tmp_path / "batched"], device="cpu")
    train(sb3, tmp_path / "sb3")
    a, b = tmp_path / "batched", tmp_path / "sb3"
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    assert list(rows(a)[0]) == list(rows(b)[0])
    assert [r["steps"] for r in rows(a)] == [r["steps"] for r in rows(b)] == ["0", "512", "1024"]
    # the same seed gives SB3's initial parameters: the step-0 evaluation is identical
    assert evaluated(a)[0] == evaluated(b)[0]
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa.keys() == sb.keys() and sa["steps"] == sb["steps"] == 1024
    assert sa["final"].keys() == sb["final"].keys()
    ca, cb = (json.loads((d / "config.json").read_text()) for d in (a, b))
    assert ca["config"]["trainer"] == "batched" and cb["config"]["trainer"] == "sb3"
    assert ca["trainer"] == {
        "name": "batched",
        "device": "cpu",
        "vec": "native",
        "batch": [ours.run_name],
    }
    assert "trainer" not in cb
    assert tensorboard_tags(a) == tensorboard_tags(b)  # SB3's train/, rollout/, time/ and eval/
    model = PPO.load(a / "model.zip", device="cpu")
    assert model.num_timesteps == 1024
    action, _ = model.predict(np.zeros(model.observation_space.shape, dtype=np.int8))
    assert 0 <= int(action) < 4
    # the saved optimizer state is the trained Adam's: as many steps as SB3's (4 x 2 x 4)
    state = model.policy.optimizer.state_dict()["state"]
    theirs = PPO.load(b / "model.zip", device="cpu").policy.optimizer.state_dict()["state"]
    assert float(state[0]["step"]) == float(theirs[0]["step"]) == 32
    # load_run and evaluate work on it like on any run
    loaded_config, _ = load_run(a)
    assert loaded_config.trainer == "batched"


def test_train_dispatches_to_the_batched_trainer(tmp_path: Path) -> None:
    summary = train(config(steps=256), tmp_path / "run")
    assert summary["steps"] == 256
    assert json.loads((tmp_path / "run" / "config.json").read_text())["trainer"]["name"] == (
        "batched"
    )


def test_a_batch_of_eight_trains_each_run_as_alone(tmp_path: Path) -> None:
    configs = [config(seed=s, steps=768) for s in range(8)]
    train_batch(configs, [tmp_path / "batch" / c.run_name for c in configs], device="cpu")
    for c in configs:
        alone, batched = tmp_path / "alone" / c.run_name, tmp_path / "batch" / c.run_name
        train_batch([c], [alone], device="cpu")
        assert evaluated(alone) == evaluated(batched)
        for p, q in zip(
            parameters(PPO.load(alone / "model.zip")),
            parameters(PPO.load(batched / "model.zip")),
            strict=True,
        ):
            # the stacked products round differently for 8 runs than for 1
            torch.testing.assert_close(p, q, rtol=0, atol=1e-6)


def test_seeds_differ_and_runs_learn(tmp_path: Path) -> None:
    configs = [config(seed=s, steps=512) for s in range(2)]
    dirs = [tmp_path / c.run_name for c in configs]
    train_batch(configs, dirs, device="cpu")
    first, second = (parameters(PPO.load(d / "model.zip")) for d in dirs)
    assert any(not torch.equal(p, q) for p, q in zip(first, second, strict=True))
    # the seed-0 policy moved away from SB3's initialisation for seed 0
    venv = make_vec_env(configs[0].env_options(), 2, 0, backend="native")
    initial = parameters(PPO("MlpPolicy", venv, seed=0, device="cpu", **TINY))
    moved = max((p - q).abs().max().item() for p, q in zip(first, initial, strict=True))
    assert moved > 1e-3


def test_early_stop_matches_sb3(tmp_path: Path) -> None:
    """A run that stops ends at the same step as SB3's (the step after the evaluation that
    reached ``stop``), while a run beside it without a stop trains on to its budget."""
    stopping = config(seed=1, stop=-1000.0)  # every evaluation reaches it
    going_on = config(seed=2)
    train_batch([stopping, going_on], [tmp_path / "a", tmp_path / "b"], device="cpu")
    train(RunConfig(**{**stopping.to_json(), "trainer": "sb3", "vec": "native"}), tmp_path / "c")
    sa, sc = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("a", "c"))
    assert sa["stopped_early"] and sc["stopped_early"]
    assert sa["steps"] == sc["steps"] == 512 + 2  # one env step (2 slots) after the evaluation
    assert [r["steps"] for r in rows(tmp_path / "a")] == [r["steps"] for r in rows(tmp_path / "c")]
    assert PPO.load(tmp_path / "a" / "model.zip").num_timesteps == 514
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert not sb["stopped_early"] and sb["steps"] == 1024
    # the run beside it trained as it would have alone
    train_batch([going_on], [tmp_path / "alone"], device="cpu")
    assert evaluated(tmp_path / "alone") == evaluated(tmp_path / "b")


def test_runs_with_different_budgets_and_learning_rates_share_a_batch(tmp_path: Path) -> None:
    short = config(seed=0, steps=512)
    long = config(seed=1, steps=1024, hyperparams={**TINY, "learning_rate": 1e-3})
    assert batch_key(short) == batch_key(long)
    train_batch([short, long], [tmp_path / "s", tmp_path / "l"], device="cpu")
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["steps"] == 512
    assert json.loads((tmp_path / "l" / "summary.json").read_text())["steps"] == 1024
    train_batch([long], [tmp_path / "alone"], device="cpu")
    assert evaluated(tmp_path / "alone") == evaluated(tmp_path / "l")
    for p, q in zip(
        parameters(PPO.load(tmp_path / "alone" / "model.zip")),
        parameters(PPO.load(tmp_path / "l" / "model.zip")),
        strict=True,
    ):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)


def test_finished_runs_are_kept_and_unfinished_ones_redone(tmp_path: Path) -> None:
    first, second = config(seed=0, steps=256), config(seed=1, steps=256)
    dirs = [tmp_path / "a", tmp_path / "b"]
    train_batch([first], dirs[:1], device="cpu")
    done_at = (dirs[0] / "done").stat().st_mtime_ns
    dirs[1].mkdir()
    (dirs[1] / "metrics.csv").write_text("half a run\n")  # a batch that died
    summaries = train_batch([first, second], dirs, device="cpu")
    assert (dirs[0] / "done").stat().st_mtime_ns == done_at
    assert [s["seed"] for s in summaries] == [0, 1]
    assert (dirs[1] / "done").is_file() and rows(dirs[1])[0]["steps"] == "0"
    assert json.loads((dirs[0] / "config.json").read_text())["trainer"]["batch"] == [first.run_name]
    assert json.loads((dirs[1] / "config.json").read_text())["trainer"]["batch"] == [
        second.run_name
    ]


def test_a2c_batch(tmp_path: Path) -> None:
    configs = [
        config(seed=s, algo="a2c", steps=400, eval_every=200, hyperparams={}) for s in range(2)
    ]
    dirs = [tmp_path / c.run_name for c in configs]
    train_batch(configs, dirs, device="cpu")
    sb3_dir = tmp_path / "sb3"
    train(RunConfig(**{**configs[0].to_json(), "trainer": "sb3", "vec": "native"}), sb3_dir)
    assert [r["steps"] for r in rows(dirs[0])] == [r["steps"] for r in rows(sb3_dir)]
    assert evaluated(dirs[0])[0] == evaluated(sb3_dir)[0]
    model = A2C.load(dirs[0] / "model.zip", device="cpu")
    assert model.num_timesteps == 400
    assert type(model.policy.optimizer).__name__ == "RMSprop"
    assert float(model.policy.optimizer.state_dict()["state"][0]["step"]) == 400 // 10


def test_multi_agent_batch(tmp_path: Path) -> None:
    configs = [config(seed=s, env="HoleyGrid_2a", steps=512) for s in range(2)]
    dirs = [tmp_path / c.run_name for c in configs]
    train_batch(configs, dirs, device="cpu")
    header = list(rows(dirs[0])[0])
    assert "validation/return_agent1" in header
    assert PPO.load(dirs[0] / "model.zip").num_timesteps == 512


def test_methods_of_equal_observation_size_share_a_batch(tmp_path: Path) -> None:
    full, rad = config(observation="full", steps=256), config(observation="rad", steps=256)
    assert batch_key(full) == batch_key(rad)
    assert batch_key(full) != batch_key(config())  # radius: another size
    train_batch([full, rad], [tmp_path / "f", tmp_path / "r"], device="cpu")
    assert (tmp_path / "r" / "done").is_file()
    with pytest.raises(ValueError, match="cannot share a batch"):
        train_batch([full, config()], [tmp_path / "x", tmp_path / "y"], device="cpu")


@pytest.mark.parametrize(
    "hyper",
    [
        {"target_kl": 0.01},
        {"use_sde": True},
        {"policy_kwargs": {"net_arch": [32]}},
        {"clip_range_vf": 0.2},
    ],
    ids=lambda h: next(iter(h)),
)
def test_sb3_features_it_does_not_implement_are_refused(hyper: dict[str, Any]) -> None:
    bad = config(hyperparams=hyper)
    (key,) = hyper
    reason = unsupported(bad)
    assert reason is not None and key in reason and "trainer 'sb3'" in reason
    with pytest.raises(ValueError, match=f"trainer 'batched' cannot train this run.*{key}"):
        bad.check_fields()
    config(trainer="sb3", hyperparams=hyper).check_fields()  # names and types are SB3's


@pytest.mark.parametrize(
    ("hyper", "match"),
    [
        ({"learning_rate": "lin_3e-4"}, "learning_rate must be a number or a schedule"),
        ({"n_epochs": 2.5}, "n_epochs must be an integer"),
    ],
)
def test_values_it_cannot_stack_are_named(hyper: dict[str, Any], match: str) -> None:
    reason = unsupported(config(hyperparams=hyper))
    assert reason is not None and match in reason
    with pytest.raises(ValueError, match="must be"):  # the run's own checks refuse them first
        config(hyperparams=hyper).check_fields()


def test_bad_trainer_and_device() -> None:
    with pytest.raises(ValueError, match="trainer must be one of"):
        config(trainer="jax").validate()
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("tpu", 1)
    assert resolve_device("cpu", 100).type == "cpu"
    if not torch.cuda.is_available():
        assert resolve_device("auto", 1000).type == "cpu"
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda", 1)


def ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, ties sharing their mean rank (inf ranks last)."""
    order = np.argsort(values, kind="stable")
    out = np.empty(len(values))
    out[order] = np.arange(1, len(values) + 1)
    for v in np.unique(values):
        tied = values == v
        out[tied] = out[tied].mean()
    return out


def permutation_p_value(a: np.ndarray, b: np.ndarray, rounds: int = 20_000) -> float:
    """Two-sided permutation test of the difference of mean ranks (Mann-Whitney's statistic)."""
    r = ranks(np.concatenate([a, b]))
    observed = abs(r[: len(a)].mean() - r[len(a) :].mean())
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(rounds):
        p = rng.permutation(r)
        hits += abs(p[: len(a)].mean() - p[len(a) :].mean()) >= observed - 1e-12
    return (hits + 1) / (rounds + 1)


def test_permutation_test_tells_apart_and_not() -> None:
    same = permutation_p_value(np.arange(16.0), np.arange(16.0) + 0.5)
    apart = permutation_p_value(np.arange(16.0), np.arange(16.0) + 100)
    assert same > 0.5 and apart < 0.001


def steps_to(summary_dir: Path) -> float:
    s = json.loads((summary_dir / "summary.json").read_text())
    return np.inf if s["steps_to_threshold"] is None else s["steps_to_threshold"]


@pytest.mark.slow
def test_steps_to_40_distribution_matches_sb3(tmp_path: Path) -> None:
    """16 seeds of HoleyGrid Radius-PPO (the paper's protocol, SB3 defaults, stop at 40) under
    both trainers: their steps to 40 pass a two-sided permutation test at 1% (p printed)."""
    seeds = range(16)
    base = {"env": "HoleyGrid", "observation": "radius", "steps": 300_000, "stop": 40.0}
    batched = [RunConfig(**base, seed=s, trainer="batched") for s in seeds]
    train_batch(batched, [tmp_path / "b" / c.run_name for c in batched], device="cpu")
    ours = np.array([steps_to(tmp_path / "b" / c.run_name) for c in batched])
    theirs = []
    for s in seeds:
        c = RunConfig(**base, seed=s, vec="native")
        train(c, tmp_path / "s" / c.run_name)
        theirs.append(steps_to(tmp_path / "s" / c.run_name))
    p = permutation_p_value(ours, np.array(theirs))
    print(
        f"\nsteps to 40, 16 seeds: batched {sorted(ours.tolist())} (median {np.median(ours):.0f})"
        f"\n                      SB3     {sorted(theirs)} (median {np.median(theirs):.0f})"
        f"\ntwo-sided permutation test of the mean ranks (Mann-Whitney's statistic): p = {p:.3f}"
    )
    assert p > 0.01


# -- the authors' protocol options (step_limit, schedules, eval_timing) --------------------------


def test_terminate_step_limit_is_not_bootstrapped(tmp_path: Path, monkeypatch) -> None:
    """With step_limit='terminate' no slot is ever bootstrapped; with 'truncate' some are."""
    import crop_marl.rl.batched as batched

    calls: list[int] = []
    real = batched.BatchTrainer._bootstrap

    def counting(self, rewards, items):  # type: ignore[no-untyped-def]
        calls.append(len(items))
        return real(self, rewards, items)

    monkeypatch.setattr(batched.BatchTrainer, "_bootstrap", counting)
    short = {"max_steps": 5, "steps": 512}
    train_batch([config(**short)], [tmp_path / "t"], device="cpu")
    assert sum(calls) > 0
    calls.clear()
    train_batch([config(**short, step_limit="terminate")], [tmp_path / "x"], device="cpu")
    assert calls == []
    saved = json.loads((tmp_path / "x" / "config.json").read_text())["config"]
    assert saved["step_limit"] == "terminate"


def test_a2c_schedules_are_applied_per_update(tmp_path: Path) -> None:
    hyper = dict(PAPER_A2C)
    common = {"algo": "a2c", "steps": 1000, "eval_every": 1000, "hyperparams": hyper}
    assert unsupported(config(**common)) is None
    train_batch([config(**common)], [tmp_path / "b"], device="cpu")
    train(config(**common, trainer="sb3", vec="native"), tmp_path / "s")
    ours, theirs = (A2C.load(tmp_path / d / "model.zip", device="cpu") for d in ("b", "s"))
    assert ours.ent_coef == pytest.approx(theirs.ent_coef) == pytest.approx(0.1 * (1 - 1000 / 5e5))
    assert ours.policy.optimizer.param_groups[0]["lr"] == 0.0  # the last update's rate
    assert ours.policy.optimizer.defaults["eps"] == 0.1
    assert [r["steps"] for r in rows(tmp_path / "b")] == [r["steps"] for r in rows(tmp_path / "s")]


def test_a2c_schedule_changes_the_update(tmp_path: Path) -> None:
    """A decaying learning rate trains other parameters than the constant start value."""
    constant = config(algo="a2c", steps=200, eval_every=200, hyperparams={"learning_rate": 5e-4})
    decaying = config(
        algo="a2c",
        steps=200,
        eval_every=200,
        hyperparams={"learning_rate": {"schedule": "linear", "start": 5e-4, "end": 0.0}},
    )
    train_batch([constant, decaying], [tmp_path / "c", tmp_path / "d"], device="cpu")
    a, b = (parameters(A2C.load(tmp_path / d / "model.zip")) for d in ("c", "d"))
    assert any(not torch.allclose(p, q, atol=1e-6) for p, q in zip(a, b, strict=True))


@pytest.mark.parametrize("stop", [None, -1000.0])
def test_before_update_timing_matches_sb3(tmp_path: Path, stop: float | None) -> None:
    common = {"eval_timing": "before_update", "steps": 1024, "eval_every": 256, "stop": stop}
    train_batch([config(**common)], [tmp_path / "b"], device="cpu")
    train(config(**common, trainer="sb3", vec="native"), tmp_path / "s")
    assert [r["steps"] for r in rows(tmp_path / "b")] == [r["steps"] for r in rows(tmp_path / "s")]
    sb, ss = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("b", "s"))
    assert sb["steps"] == ss["steps"] and sb["stopped_early"] == ss["stopped_early"]
    assert evaluated(tmp_path / "b")[:2] == evaluated(tmp_path / "s")[:2]  # 0 and before update 1
    if stop is not None:
        assert sb["steps"] == 256  # the first rollout's evaluation stops it, before any update


@pytest.mark.parametrize("P", [1, 2])
def test_explained_variances_are_sb3s_per_run(P: int) -> None:
    """All runs at once, each over its own networks' samples, as SB3's explained_variance."""
    from stable_baselines3.common.utils import explained_variance

    from crop_marl.rl.batched import explained_variances

    rng = np.random.default_rng(0)
    R, T, m = 3, 5, 4
    values = rng.standard_normal((T, R * P, m)).astype(np.float32)
    returns = (values + rng.standard_normal((T, R * P, m))).astype(np.float32)
    returns[:, :P] = 1.0  # run 0: constant returns, explained variance undefined (nan)
    got = explained_variances(values, returns, R)
    for s in range(R):
        nets = slice(s * P, (s + 1) * P)
        want = explained_variance(values[:, nets].reshape(-1), returns[:, nets].reshape(-1))
        np.testing.assert_allclose(got[s], want, rtol=1e-5)
    assert np.isnan(got[0])
