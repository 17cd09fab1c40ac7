"""The batched trainer's rollouts: all runs' env copies stepped as one batch
(crop_marl.rl.multivec) train exactly as each run's own vec env did, and the numpy forward pass
(crop_marl.rl.rollout_policy) gives torch's logits, values and actions up to rounding."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

import crop_marl.rl.multivec as multivec
from crop_marl.rl.batched import BatchTrainer, _sample, make_run
from crop_marl.rl.config import RunConfig
from crop_marl.rl.rollout_policy import RolloutPolicy
from crop_marl.rl.stacked import StackedActorCritic

TINY = {"n_steps": 64, "batch_size": 64, "n_epochs": 2}


def _runs(env: str, obs: str, seeds: range, steps: int = 640, **options: Any) -> list[Any]:
    return [
        make_run(
            RunConfig(
                env=env,
                observation=obs,
                seed=seed,
                steps=steps,
                n_envs=3,
                hyperparams=dict(TINY),
                trainer="batched",
                **options,
            )
        )
        for seed in seeds
    ]


def _train(runs: list[Any], rollout_forward: str) -> BatchTrainer:
    trainer = BatchTrainer(runs, torch.device("cpu"), rollout_forward=rollout_forward)
    trainer.train()
    return trainer


def _fingerprint(runs: list[Any]) -> list[Any]:
    """What a run's trajectories leave behind: its episodes (return, length) and steps."""
    return [
        ([(e["r"], e["l"]) for e in r.model.ep_info_buffer], r.model.num_timesteps) for r in runs
    ]


@pytest.mark.parametrize(
    ("env", "obs", "options"),
    [
        ("HoleyGrid", "radius", {}),
        ("Mazes7", "action", {}),
        ("Maze11", "object", {"max_steps": 30}),
        ("Mazes7", "full", {"step_limit": "terminate", "max_steps": 20}),
    ],
)
def test_array_path_trains_as_each_runs_own_vec_env(
    env: str, obs: str, options: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Same seeds: the same episodes, steps and trained parameters, bit for bit (torch forward
    pass, the arithmetic of the trainer before the batch env)."""
    fast = _runs(env, obs, range(3), **options)
    _train(fast, "torch")
    monkeypatch.setattr(multivec, "array_path", lambda natives: False)
    each = _runs(env, obs, range(3), **options)
    trainer = _train(each, "torch")
    assert not trainer.envs.arrays
    assert _fingerprint(fast) == _fingerprint(each)
    assert sum(len(e) for e, _ in _fingerprint(fast)) > 20  # episodes ended, resets happened
    for a, b in zip(fast, each, strict=True):
        for p, q in zip(a.model.policy.parameters(), b.model.policy.parameters(), strict=True):
            assert torch.equal(p, q)


def test_runs_that_stop_early_leave_the_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs of different budgets in one batch: the shorter ones leave it mid-way, the rest go on
    stepping as before."""
    budgets = [192, 768, 384]  # whole rollouts of 64 steps × 3 copies

    def build() -> list[Any]:
        return [
            _runs("Mazes7", "radius", range(s, s + 1), steps=b)[0] for s, b in enumerate(budgets)
        ]

    fast = build()
    _train(fast, "torch")
    monkeypatch.setattr(multivec, "array_path", lambda natives: False)
    each = build()
    _train(each, "torch")
    assert _fingerprint(fast) == _fingerprint(each)
    assert [r.model.num_timesteps for r in fast] == budgets


@pytest.mark.parametrize(
    ("env", "options"),
    [
        ("HoleyGrid", {}),
        ("HoleyGrid", {"critic": "full"}),  # an asymmetric critic: its own input
        ("HoleyGrid_2a", {"algo": "mappo"}),  # state() and the agent's index
        ("HoleyGrid_2a", {"algo": "mappo", "shared_parameters": False}),
    ],
)
def test_numpy_forward_trains_as_torch_up_to_rounding(env: str, options: dict[str, Any]) -> None:
    """The numpy rollout pass: the same episodes (no draw lands within rounding of a boundary in
    these runs) and parameters equal to float32 rounding, with a critic input of its own too."""
    a, b = _runs(env, "radius", range(4), **options), _runs(env, "radius", range(4), **options)
    _train(a, "numpy")
    _train(b, "torch")
    assert _fingerprint(a) == _fingerprint(b)
    for x, y in zip(a, b, strict=True):
        for p, q in zip(x.model.policy.parameters(), y.model.policy.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=1e-5)


@pytest.mark.parametrize("critic_dim", [None, 65])
def test_rollout_policy_matches_the_stack(critic_dim: int | None) -> None:
    S, n, D, A = 5, 4, 25, 4
    stack = StackedActorCritic(S, D, A, "cpu", critic_dim=critic_dim)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        stack.theta.copy_(torch.randn(stack.theta.shape, generator=gen) * 0.3)
    policy = RolloutPolicy(stack, n)
    rng = np.random.default_rng(0)
    mismatched = 0
    xc = None
    for _ in range(200):
        x = np.ones((S, n, D + 1), dtype=np.float32)
        x[..., :D] = rng.integers(-1, 6, size=(S, n, D))
        if critic_dim:
            xc = np.ones((S, n, critic_dim + 1), dtype=np.float32)
            xc[..., :critic_dim] = rng.integers(-1, 6, size=(S, n, critic_dim))
        u = rng.random((S, n), dtype=np.float32)
        actions, log_probs, values = policy.act(x, u, xc)
        with torch.no_grad():
            logits, ref_values = stack.forward(
                torch.from_numpy(x), None if xc is None else torch.from_numpy(xc)
            )
            ref_actions, ref_log_probs = _sample(logits, torch.from_numpy(u))
        np.testing.assert_allclose(values, ref_values.numpy(), rtol=1e-5, atol=1e-5)
        mismatched += int((actions != ref_actions.numpy()).sum())
        same = actions == ref_actions.numpy()
        np.testing.assert_allclose(
            log_probs[same], ref_log_probs.numpy()[same], rtol=1e-5, atol=1e-5
        )
    assert mismatched == 0
    # the parameters are read in place: an update shows in the next step
    with torch.no_grad():
        stack.theta.mul_(0.5)
        _, ref_values = stack.forward(
            torch.from_numpy(x), None if xc is None else torch.from_numpy(xc)
        )
    np.testing.assert_allclose(policy.act(x, u, xc)[2], ref_values.numpy(), rtol=1e-5, atol=1e-5)
    if critic_dim:
        with pytest.raises(ValueError, match="pass critic_x"):
            policy.act(x, u)


def test_bad_rollout_forward() -> None:
    with pytest.raises(ValueError, match="rollout_forward must be one of"):
        BatchTrainer(_runs("HoleyGrid", "radius", range(1)), torch.device("cpu"), "jax")


@pytest.mark.parametrize("deterministic", ["off", "portable"])
def test_portable_batches_keep_the_portable_arithmetic(deterministic: str) -> None:
    """A portable batch's update and rollouts keep the arithmetic its pinned digests were made
    with (torch's rollout pass, no native kernels); a batch at "off" takes the faster ones."""
    runs = _runs("HoleyGrid", "radius", range(2), deterministic=deterministic)
    trainer = BatchTrainer(runs, torch.device("cpu"))
    native = deterministic == "off"
    assert trainer.stack.native_kernels is native
    assert (trainer._rollout_policy() is not None) is native
