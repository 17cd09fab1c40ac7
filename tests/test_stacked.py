"""Stacked actor-critics and their PPO/A2C updates (crop_marl.rl.stacked) against SB3's own.

Each test fills an SB3 rollout buffer with SB3's ``collect_rollouts`` on a real env, gives the
same data and the same initial parameters to the stacked update, and compares the parameters
after one ``PPO.train()`` / ``A2C.train()`` (same minibatch permutations: numpy's global
generator seeded alike on both sides).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.utils import obs_as_tensor

from crop_marl.rl.algorithms import fast_torch_kwargs
from crop_marl.rl.stacked import (
    A2CSettings,
    PPOSettings,
    Rollout,
    StackedActorCritic,
    StackedAdam,
    StackedRMSprop,
    a2c_update,
    flatten_steps,
    gae,
    ppo_update,
    with_ones,
)
from crop_marl.rl.vec import make_vec_env

PERM_SEED = 123


def sb3_rollout(algo: type, seed: int = 0, n_envs: int = 2, env: str = "HoleyGrid", **hyper: Any):
    """An SB3 model and one rollout it collected (buffer filled, advantages computed)."""
    venv = make_vec_env({"env": env, "observation": "radius"}, n_envs, seed, backend="native")
    model = algo("MlpPolicy", venv, seed=seed, device="cpu", **hyper)
    _, callback = model._setup_learn(10**6, None)
    callback.on_training_start(locals(), globals())
    # a few rollouts first, so the episodes in the buffer have ended and restarted mid-rollout
    for _ in range(3):
        assert model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return model


def stacked_from(models: list[Any], native_kernels: bool = False) -> StackedActorCritic:
    obs_dim = int(np.prod(models[0].observation_space.shape))
    n_actions = int(models[0].action_space.n)
    stack = StackedActorCritic(
        len(models), obs_dim, n_actions, "cpu", native_kernels=native_kernels
    )
    for s, model in enumerate(models):
        stack.load_sb3(s, model.policy)
    return stack


def rollout_of(models: list[Any], stack: StackedActorCritic) -> tuple[Rollout, dict[str, Any]]:
    """Our Rollout from the SB3 buffers' raw arrays, advantages recomputed by our gae()."""
    bufs = [m.rollout_buffer for m in models]
    raw = {
        key: np.stack([getattr(b, key) for b in bufs], axis=1)
        for key in ("observations", "actions", "rewards", "episode_starts", "values", "log_probs")
    }
    with torch.no_grad():
        last_values = np.stack(
            [
                m.policy.predict_values(obs_as_tensor(m._last_obs, "cpu")).numpy().reshape(-1)
                for m in models
            ]
        )
    dones = np.stack([m._last_episode_starts for m in models]).astype(np.float32)
    gammas = np.array([[m.gamma] for m in models])
    lambdas = np.array([[m.gae_lambda] for m in models])
    adv, ret = gae(
        raw["rewards"], raw["values"], raw["episode_starts"], last_values, dones, gammas, lambdas
    )
    n_steps, S, slots = raw["rewards"].shape
    obs = torch.as_tensor(raw["observations"]).float().view(n_steps, S, slots, -1)
    data = Rollout(
        obs=flatten_steps(with_ones(obs)).contiguous(),
        actions=flatten_steps(torch.as_tensor(raw["actions"][..., 0]).long()).contiguous(),
        log_probs=flatten_steps(torch.as_tensor(raw["log_probs"])).contiguous(),
        values=flatten_steps(torch.as_tensor(raw["values"])).contiguous(),
        advantages=flatten_steps(torch.as_tensor(adv)).contiguous(),
        returns=flatten_steps(torch.as_tensor(ret)).contiguous(),
    )
    return data, {"advantages": adv, "returns": ret}


def sb3_permutations(n: int, epochs: int) -> np.ndarray:
    """The permutations SB3's RolloutBuffer.get draws after ``np.random.seed(PERM_SEED)``."""
    # SB3 shuffles with numpy's global generator: only its legacy API reproduces those draws
    np.random.seed(PERM_SEED)  # noqa: NPY002
    return np.stack([np.random.permutation(n) for _ in range(epochs)])  # noqa: NPY002


def ppo_settings(models: list[Any]) -> PPOSettings:
    m = models[0]
    return PPOSettings(
        lr=np.array([x.learning_rate for x in models], dtype=np.float64),
        clip_range=np.array([x.clip_range(1.0) for x in models]),
        ent_coef=np.array([x.ent_coef for x in models]),
        vf_coef=np.array([x.vf_coef for x in models]),
        max_grad_norm=np.array([x.max_grad_norm for x in models]),
        n_epochs=m.n_epochs,
        batch_size=m.batch_size,
        normalize_advantage=m.normalize_advantage,
    )


def assert_same_parameters(stack: StackedActorCritic, s: int, model: Any, atol: float) -> None:
    ours = stack.sb3_order(s, model.policy, stack.theta)
    for mine, theirs in zip(ours, model.policy.parameters(), strict=True):
        torch.testing.assert_close(mine, theirs.detach(), rtol=0, atol=atol)


def assert_moved(before: list[torch.Tensor], model: Any, by: float) -> None:
    """The update changed every weight matrix by more than ``by`` somewhere (so matching SB3's
    parameters is not matching the initial ones)."""
    for old, new in zip(before, model.policy.parameters(), strict=True):
        if old.dim() == 2:
            assert (new.detach() - old).abs().max() > by


def test_load_and_forward_match_sb3() -> None:
    model = sb3_rollout(PPO, n_steps=64)
    stack = stacked_from([model])
    buf = model.rollout_buffer
    obs = torch.as_tensor(buf.observations).float()
    obs = obs.view(1, -1, int(np.prod(model.observation_space.shape)))
    logits, values = stack.forward(with_ones(obs))
    with torch.no_grad():
        flat = obs[0]
        dist = model.policy.get_distribution(flat)
        torch.testing.assert_close(
            torch.log_softmax(logits[0], -1), dist.distribution.logits, atol=1e-6, rtol=0
        )
        torch.testing.assert_close(
            values[0], model.policy.predict_values(flat)[:, 0], atol=1e-6, rtol=0
        )
        runs = torch.zeros(flat.shape[0], dtype=torch.long)
        torch.testing.assert_close(
            stack.values_of(runs, with_ones(flat)), values[0], atol=1e-6, rtol=0
        )
    # and back: storing into a fresh policy gives the same parameters
    other = PPO("MlpPolicy", model.env, seed=99, device="cpu", n_steps=64)
    stack.store_sb3(0, other.policy)
    for a, b in zip(other.policy.parameters(), model.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_gae_matches_sb3_buffer() -> None:
    model = sb3_rollout(PPO, n_steps=128)
    stack = stacked_from([model])
    _, ours = rollout_of([model], stack)
    buf = model.rollout_buffer
    np.testing.assert_array_equal(ours["advantages"][:, 0], buf.advantages)
    np.testing.assert_array_equal(ours["returns"][:, 0], buf.returns)
    assert buf.episode_starts[1:].any()  # the rollout crosses episode ends


@pytest.mark.parametrize(
    "hyper",
    [
        {"n_envs": 4},  # SB3's defaults: 2048 x 4 samples, 10 epochs of 64 (1,280 steps)
        {"n_steps": 256, "batch_size": 64, "n_epochs": 3},
        # a last minibatch of 32 (512 = 3·160 + 32), an entropy bonus, no advantage normalisation
        {
            "n_steps": 256,
            "batch_size": 160,
            "n_epochs": 2,
            "ent_coef": 0.01,
            "normalize_advantage": False,
            "clip_range": 0.1,
            "vf_coef": 0.7,
            "max_grad_norm": 0.3,
            "learning_rate": 1e-3,
        },
    ],
    ids=["sb3-defaults", "defaults-shortened", "partial-minibatch-entropy"],
)
@pytest.mark.parametrize("fused", [False, True], ids=["sb3-adam", "fused-adam"])
@pytest.mark.parametrize("native_kernels", [False, True], ids=["portable", "native"])
def test_ppo_update_matches_sb3_train(
    hyper: dict[str, Any], fused: bool, native_kernels: bool
) -> None:
    n_envs = hyper.get("n_envs", 2)
    kwargs = {k: v for k, v in hyper.items() if k != "n_envs"}
    # fast_torch's optimizer, as train() builds it (SB3's Adam through torch's fused kernel)
    model = sb3_rollout(PPO, n_envs=n_envs, **fast_torch_kwargs("ppo", fused, kwargs))
    assert model.policy.optimizer.defaults.get("fused") is (True if fused else None)
    stack = stacked_from([model], native_kernels)
    before = [p.detach().clone() for p in model.policy.parameters()]
    data, _ = rollout_of([model], stack)
    optimizer = StackedAdam(stack, eps=model.policy.optimizer.defaults["eps"], betas=(0.9, 0.999))
    perms = sb3_permutations(data.actions.shape[1], model.n_epochs)[:, None]
    stats = ppo_update(stack, optimizer, data, ppo_settings([model]), perms)

    np.random.seed(PERM_SEED)  # noqa: NPY002 - SB3's shuffle draws from the global generator
    model.train()
    assert_moved(before, model, by=100 * 2e-6)
    # after SB3's 1,280 default minibatch steps the parameters drift from SB3's by 1.2e-6
    # (portable, and native before its rational tanh) and 2.7e-6 (native: fused.tanh_rows is
    # within 3.4e-7 of tanh, torch's within 3e-8)
    assert_same_parameters(stack, 0, model, atol=4e-6 if native_kernels else 2e-6)
    # the optimizer state too (what model.zip saves)
    ours = optimizer.sb3_state(0, model.policy, model.learning_rate)
    theirs = model.policy.optimizer.state_dict()
    for i, param_state in theirs["state"].items():
        assert float(param_state["step"]) == float(ours["state"][i]["step"])
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(
                ours["state"][i][key], param_state[key], rtol=1e-4, atol=1e-8
            )
    logged = model.logger.name_to_value
    for key in (
        "train/policy_gradient_loss",
        "train/value_loss",
        "train/entropy_loss",
        "train/approx_kl",
        "train/clip_fraction",
    ):
        assert stats.values[key][0] == pytest.approx(logged[key], rel=1e-4, abs=1e-7), key


def test_ppo_update_eight_runs_equal_eight_single_runs() -> None:
    models = [sb3_rollout(PPO, seed=s, n_steps=64, batch_size=32, n_epochs=2) for s in range(8)]
    stack = stacked_from(models)
    data, _ = rollout_of(models, stack)
    rng = np.random.default_rng(7)
    perms = np.stack([np.stack([rng.permutation(128) for _ in range(8)]) for _ in range(2)])
    settings = ppo_settings(models)
    optimizer = StackedAdam(stack, eps=1e-5, betas=(0.9, 0.999))
    ppo_update(stack, optimizer, data, settings, perms)
    for s, model in enumerate(models):
        single = stacked_from([model])
        one, _ = rollout_of([model], single)
        ppo_update(
            single,
            StackedAdam(single, eps=1e-5, betas=(0.9, 0.999)),
            one,
            PPOSettings(
                **{
                    **settings.__dict__,
                    **{
                        k: getattr(settings, k)[s : s + 1]
                        for k in ("lr", "clip_range", "ent_coef", "vf_coef", "max_grad_norm")
                    },
                }
            ),
            perms[:, s : s + 1],
        )
        for a, b in zip(
            stack.sb3_order(s, model.policy, stack.theta),
            single.sb3_order(0, model.policy, single.theta),
            strict=True,
        ):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_per_run_learning_rates() -> None:
    """Runs with different learning rates in one stack step as they would alone."""
    models = [sb3_rollout(PPO, seed=s, n_steps=64, batch_size=64, n_epochs=1) for s in range(2)]
    stack = stacked_from(models)
    data, _ = rollout_of(models, stack)
    perms = np.stack([np.arange(128)] * 2)[None]
    settings = ppo_settings(models)
    settings.lr = np.array([3e-4, 1e-3])
    ppo_update(stack, StackedAdam(stack, 1e-5, (0.9, 0.999)), data, settings, perms)
    for s in range(2):
        single = stacked_from([models[s]])
        one, _ = rollout_of([models[s]], single)
        alone = PPOSettings(**{**settings.__dict__, "lr": settings.lr[s : s + 1]})
        for key in ("clip_range", "ent_coef", "vf_coef", "max_grad_norm"):
            setattr(alone, key, getattr(settings, key)[s : s + 1])
        ppo_update(single, StackedAdam(single, 1e-5, (0.9, 0.999)), one, alone, perms[:, :1])
        for a, b in zip(
            stack.sb3_order(s, models[s].policy, stack.theta),
            single.sb3_order(0, models[s].policy, single.theta),
            strict=True,
        ):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "hyper",
    [
        {},
        {"ent_coef": 0.01, "normalize_advantage": True, "n_steps": 8, "vf_coef": 0.25},
        # the paper's FO-A2C: a large RMSprop eps (outside the square root, as torch's) and a
        # loose gradient clip; a larger rate, so that the steps eps shrinks stay measurable
        {
            "ent_coef": 0.1,
            "vf_coef": 0.25,
            "max_grad_norm": 40,
            "rms_prop_eps": 0.1,
            "learning_rate": 1e-2,
        },
    ],
    ids=["defaults", "entropy-normalized", "paper"],
)
@pytest.mark.parametrize("native_kernels", [False, True], ids=["portable", "native"])
def test_a2c_update_matches_sb3_train(hyper: dict[str, Any], native_kernels: bool) -> None:
    model = sb3_rollout(A2C, n_envs=4, **hyper)
    stack = stacked_from([model], native_kernels)
    data, ours = rollout_of([model], stack)
    np.testing.assert_array_equal(ours["advantages"][:, 0], model.rollout_buffer.advantages)
    optimizer = StackedRMSprop(stack, alpha=0.99, eps=model.policy.optimizer.defaults["eps"])
    settings = A2CSettings(
        lr=np.array([model.learning_rate]),
        ent_coef=np.array([model.ent_coef]),
        vf_coef=np.array([model.vf_coef]),
        max_grad_norm=np.array([model.max_grad_norm]),
        normalize_advantage=model.normalize_advantage,
    )
    # several updates on the same data: RMSprop's state then matters too
    before = [p.detach().clone() for p in model.policy.parameters()]
    for _ in range(3):
        stats = a2c_update(stack, optimizer, data, settings)
        model.train()
    assert_moved(before, model, by=100 * 2e-6)
    assert_same_parameters(stack, 0, model, atol=2e-6)
    ours_state = optimizer.sb3_state(0, model.policy, model.learning_rate)
    for i, param_state in model.policy.optimizer.state_dict()["state"].items():
        torch.testing.assert_close(
            ours_state["state"][i]["square_avg"], param_state["square_avg"], rtol=1e-4, atol=1e-10
        )
    logged = model.logger.name_to_value
    for key in ("train/policy_loss", "train/value_loss", "train/entropy_loss"):
        assert stats.values[key][0] == pytest.approx(logged[key], rel=1e-4, abs=1e-7), key


def test_select_keeps_the_chosen_runs() -> None:
    models = [sb3_rollout(PPO, seed=s, n_steps=32) for s in range(3)]
    stack = stacked_from(models, native_kernels=True)
    optimizer = StackedAdam(stack, 1e-5, (0.9, 0.999))
    optimizer.exp_avg.normal_()
    kept = stack.select([2, 0])
    assert kept.native_kernels  # the kept runs go on with the same arithmetic
    kept_opt = optimizer.select(kept, [2, 0])
    for new, old in ((0, 2), (1, 0)):
        for a, b in zip(
            kept.sb3_order(new, models[old].policy, kept.theta),
            stack.sb3_order(old, models[old].policy, stack.theta),
            strict=True,
        ):
            assert torch.equal(a, b)
        for a, b in zip(
            kept.sb3_order(new, models[old].policy, kept_opt.exp_avg),
            stack.sb3_order(old, models[old].policy, optimizer.exp_avg),
            strict=True,
        ):
            assert torch.equal(a, b)
    # the unused value-head columns stay zero
    assert not kept.w3[kept.S :, :, 1:].any()


def test_a_policy_of_another_architecture_is_refused() -> None:
    venv = make_vec_env({"env": "HoleyGrid", "observation": "radius"}, 1, 0, backend="native")
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", policy_kwargs={"net_arch": [32]})
    stack = StackedActorCritic(1, 25, 4, "cpu")
    with pytest.raises(ValueError, match="64x64"):
        stack.load_sb3(0, model.policy)


def test_a_forward_pass_returns_views_the_next_one_of_its_size_overwrites() -> None:
    """forward's outputs live in work buffers kept per minibatch size (no allocation a step):
    equal to a fresh stack's, and overwritten by the next pass of that size only."""
    models = [sb3_rollout(PPO, seed=s, n_steps=32) for s in range(2)]
    stack = stacked_from(models)
    obs = with_ones(torch.randint(0, 5, (2, 64, stack.D)).float())
    logits, values = stack.forward(obs)
    first = logits.clone(), values.clone()
    fresh = stacked_from(models).forward(obs)
    assert torch.equal(first[0], fresh[0]) and torch.equal(first[1], fresh[1])
    stack.forward(obs[:, :16])  # another size: its own buffers
    assert torch.equal(logits, first[0])
    stack.forward(obs.flip(1))
    assert not torch.equal(logits, first[0])
