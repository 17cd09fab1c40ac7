"""Many runs' evaluations played together (crop_marl.rl.joint_eval) against each played alone."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from crop_marl.rl.batched import BatchTrainer, make_run
from crop_marl.rl.config import RunConfig
from crop_marl.rl.evaluate import EvalResult, run_episodes, sb3_policy
from crop_marl.rl.joint_eval import EvalJob, StackedActors, jobs_fit, play_jobs
from crop_marl.rl.rundir import RunDir
from crop_marl.rl.stacked import StackedActorCritic


def _models(obs: str, env: str, seeds: range) -> list[Any]:
    """Fresh SB3 models of batched runs (their policies' random initial weights)."""
    configs = [
        RunConfig(env=env, observation=obs, seed=s, steps=64, trainer="batched") for s in seeds
    ]
    return [make_run(c).model for c in configs]


def _peaked_stack(models: list[Any], scale: float) -> StackedActorCritic:
    """The models' actors stacked, their weights scaled by ``scale`` (peaked action
    distributions: a random initial policy is near uniform) and written back into the models."""
    space = models[0].observation_space
    stack = StackedActorCritic(len(models), int(np.prod(space.shape)), 4, "cpu")
    for s, model in enumerate(models):
        stack.load_sb3(s, model.policy, seed=s)
    with torch.no_grad():
        stack.theta.mul_(scale)
    for s, model in enumerate(models):
        stack.store_sb3(s, model.policy)
    return stack


def _same(a: EvalResult, b: EvalResult) -> None:
    for name in ("returns", "success", "holes", "collisions", "lengths"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize(
    ("obs", "envs", "episodes", "deterministic"),
    [
        ("radius", ["Mazes7", "Maze7"], 100, False),  # a pool and its single maze, sampled
        ("full", ["HoleyGrid", "HoleyGridShift", "HoleyGridTarget"], 1, True),  # greedy
        ("rad", ["Mazes7"], 40, False),  # RAD: augmentations drawn from each episode's generator
        ("action", ["HoleyGrid"], 150, False),  # more episodes than MAX_PARALLEL copies
    ],
)
def test_jobs_play_what_each_run_plays_alone(
    obs: str, envs: list[str], episodes: int, deterministic: bool
) -> None:
    models = _models(obs, envs[0], range(3))
    stack = _peaked_stack(models, 3.0)
    seeds = [7, 1000, 7]  # two runs may share an evaluation seed: their generators stay apart
    jobs = [
        EvalJob(s, {"env": env, "observation": obs}, episodes, deterministic, seeds[s])
        for s in range(3)
        for env in envs
    ]
    assert jobs_fit(jobs)
    played = play_jobs(StackedActors.of(stack), jobs)
    for job, result in zip(jobs, played, strict=True):
        alone = run_episodes(
            sb3_policy(models[job.net]), job.env_options, episodes, deterministic, job.seed
        )
        _same(result, alone)
    assert len({tuple(r.lengths.tolist()) for r in played}) > 1  # the runs do differ


def test_jobs_of_two_observation_types_play_in_one_call() -> None:
    """Full and RAD runs share an observation size (and so a batch): each type its own copies,
    one forward pass for both."""
    full, rad = _models("full", "Mazes7", range(1)), _models("rad", "Mazes7", range(1, 2))
    models = full + rad
    stack = _peaked_stack(models, 2.0)
    jobs = [
        EvalJob(0, {"env": "Mazes7", "observation": "full"}, 30, False, 5),
        EvalJob(1, {"env": "Mazes7", "observation": "rad"}, 30, False, 5),
    ]
    for job, result in zip(jobs, play_jobs(StackedActors.of(stack), jobs), strict=True):
        alone = run_episodes(sb3_policy(models[job.net]), job.env_options, 30, False, 5)
        _same(result, alone)


def test_jobs_that_do_not_fit() -> None:
    stack = StackedActorCritic(1, 25, 4, "cpu")
    two_agents = EvalJob(
        0, {"env": "HoleyGrid", "observation": "radius", "n_agents": 2}, 1, True, 0
    )
    assert not jobs_fit([two_agents])
    with pytest.raises(ValueError, match="does not fit Canvases"):
        play_jobs(StackedActors.of(stack), [two_agents])
    job = EvalJob(3, {"env": "HoleyGrid", "observation": "radius"}, 1, True, 0)
    with pytest.raises(ValueError, match="network 3 is not one of the 1 actors"):
        play_jobs(StackedActors.of(stack), [job])
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        play_jobs(StackedActors.of(stack), [EvalJob(0, job.env_options, 0, True, 0)])


def _metrics(runs: list[Any]) -> list[list[dict[str, float]]]:
    return [
        [
            {k: v for k, v in row.items() if k not in ("wall_time", "eval_seconds")}
            for row in r.evaluator.rows
        ]
        for r in runs
    ]


@pytest.mark.parametrize(
    ("eval_timing", "critic"),
    [
        ("after_update", "observation"),
        ("before_update", "observation"),
        ("after_update", "full"),  # a critic input of its own: w1 holds the actors alone
    ],
)
def test_a_batch_evaluates_as_its_runs_alone(
    eval_timing: str, critic: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A native CPU batch plays its runs' evaluations together: the same metrics rows as when
    each evaluation plays alone, at the same steps (start, every eval_every, the end)."""
    import crop_marl.rl.batched as batched

    def runs(tag: str) -> list[Any]:
        return [
            make_run(
                RunConfig(
                    env="Mazes7",
                    observation="radius",
                    seed=seed,
                    steps=640 * (1 + seed % 2),
                    n_envs=2,
                    eval_every=320,
                    eval_timing=eval_timing,
                    hyperparams={"n_steps": 160, "batch_size": 64, "n_epochs": 2},
                    trainer="batched",
                ),
                RunDir(tmp_path / f"{tag}{seed}"),
            )
            for seed in range(3)
        ]

    together = runs("together")
    calls: list[int] = []
    real = batched.play_jobs
    monkeypatch.setattr(batched, "play_jobs", lambda a, j: calls.append(len(j)) or real(a, j))
    BatchTrainer(together, torch.device("cpu")).train()
    assert calls and max(calls) == 6  # three runs × two envs in one call
    monkeypatch.setattr(batched, "jobs_fit", lambda jobs: False)
    alone = runs("alone")
    BatchTrainer(alone, torch.device("cpu")).train()
    assert _metrics(together) == _metrics(alone)
    steps = [[row["steps"] for row in r.evaluator.rows] for r in together]
    assert steps[1][-1] == 1280 and len(steps[1]) > len(steps[0]) > 2


def test_draws_tables_observe_as_the_generators_they_come_from() -> None:
    """Canvases reading RAD draws from per-copy tables (an evaluation's memoised episodes) give
    the observations of the same copies drawing from generators in the same state; a table
    holds the observations after steps, so a reset's is refused."""
    from crop_marl.rl.canvas import Canvases
    from crop_marl.rl.evaluate import eval_cores, start_episode

    options = {"env": "Mazes7", "observation": "rad"}
    cores = eval_cores(options, 3)
    episodes = [start_episode(core, e, 11, None) for e, core in enumerate(cores)]
    states = [ep.rng.bit_generator.state for ep in episodes]
    tables = [ep.rng.random((c.world.max_steps, 8)) for ep, c in zip(episodes, cores, strict=True)]
    rngs = []
    for state in states:
        bits = np.random.PCG64()
        bits.state = state
        rngs.append(np.random.Generator(bits))
    with_rngs, with_tables = Canvases(cores, rngs=rngs), Canvases(cores, draws=tables)
    with pytest.raises(ValueError, match="after steps, not a reset"):
        with_tables.observe()
    for step in range(5):
        actions = np.full(3, step % 4)
        for grid in (with_rngs, with_tables):
            grid.move(actions)
        np.testing.assert_array_equal(with_tables.observe(), with_rngs.observe())
