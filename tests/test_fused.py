"""The compiled loops of crop_marl.rl.fused against the torch ops they stand in for.

tests/test_stacked.py checks both paths against SB3 for one run; here several runs that differ
(their own learning rates, clip ranges, coefficients and gradient norms), with and without a
critic input of its own, go through the fused and the portable updates from the same start.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crop_marl.rl.stacked import (
    A2CSettings,
    PPOSettings,
    Rollout,
    StackedActorCritic,
    StackedAdam,
    StackedRMSprop,
    a2c_update,
    ppo_update,
    with_ones,
)

S, D, C, A = 3, 9, 5, 4


def twin_stacks(critic_dim: int | None) -> tuple[StackedActorCritic, StackedActorCritic]:
    """A portable stack and a fused one with the same random parameters."""
    portable = StackedActorCritic(S, D, A, "cpu", critic_dim=critic_dim)
    fused = StackedActorCritic(S, D, A, "cpu", critic_dim=critic_dim, native_kernels=True)
    assert fused.fused and not portable.fused
    torch.manual_seed(3)
    portable.theta.normal_(0, 0.3)
    portable.w3[S:, :, 1:] = 0  # the value heads' unused columns, as load_sb3 leaves them
    fused.theta.copy_(portable.theta)
    return portable, fused


def rollout(n: int, critic_dim: int | None, seed: int = 0) -> Rollout:
    g = torch.Generator().manual_seed(seed)
    critic = None if critic_dim is None else with_ones(torch.randn(S, n, critic_dim, generator=g))
    values = torch.randn(S, n, generator=g)
    advantages = torch.randn(S, n, generator=g)
    return Rollout(
        obs=with_ones(torch.randn(S, n, D, generator=g)),
        actions=torch.randint(0, A, (S, n), generator=g),
        log_probs=-torch.rand(S, n, generator=g) * 2,
        values=values,
        advantages=advantages,
        returns=advantages + values,
        critic_obs=critic,
    )


@pytest.mark.parametrize("critic_dim", [None, C], ids=["shared-input", "critic-input"])
@pytest.mark.parametrize("normalize", [True, False])
def test_fused_ppo_update_follows_the_portable_one(critic_dim: int | None, normalize: bool):
    portable, fused = twin_stacks(critic_dim)
    N, epochs = 100, 3  # minibatches of 32: the last is 4 samples
    data = rollout(N, critic_dim)
    settings = PPOSettings(
        lr=np.array([3e-3, 1e-3, 3e-4]),
        clip_range=np.array([0.2, 0.1, 0.3]),
        ent_coef=np.array([0.0, 0.01, 0.05]),
        vf_coef=np.array([0.5, 1.0, 0.25]),
        max_grad_norm=np.array([0.5, 100.0, 0.05]),  # the middle run is never clipped
        n_epochs=epochs,
        batch_size=32,
        normalize_advantage=normalize,
    )
    rng = np.random.default_rng(1)
    perms = np.stack([np.stack([rng.permutation(N) for _ in range(S)]) for _ in range(epochs)])
    start = portable.theta.clone()
    results = []
    for stack in (portable, fused):
        results.append(
            ppo_update(stack, StackedAdam(stack, 1e-5, (0.9, 0.999)), data, settings, perms)
        )
    assert not torch.equal(portable.theta, start)
    torch.testing.assert_close(fused.theta, portable.theta, rtol=0, atol=2e-6)
    for key, value in results[0].values.items():
        np.testing.assert_allclose(results[1].values[key], value, rtol=1e-4, atol=1e-7, err_msg=key)
    assert (fused.w3[S:, :, 1:] == 0).all()  # the value heads' unused columns stay 0


@pytest.mark.parametrize("critic_dim", [None, C], ids=["shared-input", "critic-input"])
def test_fused_a2c_update_follows_the_portable_one(critic_dim: int | None):
    portable, fused = twin_stacks(critic_dim)
    data = rollout(20, critic_dim, seed=2)
    settings = A2CSettings(
        lr=np.array([7e-4, 1e-2, 5e-4]),
        ent_coef=np.array([0.0, 0.1, 0.01]),
        vf_coef=np.array([0.5, 0.25, 1.0]),
        max_grad_norm=np.array([0.5, 40.0, 0.1]),
        normalize_advantage=True,
    )
    optimizers = [StackedRMSprop(stack, alpha=0.99, eps=0.1) for stack in (portable, fused)]
    for _ in range(4):  # RMSprop's average matters from the second step on
        stats = [
            a2c_update(s, o, data, settings)
            for s, o in zip((portable, fused), optimizers, strict=True)
        ]
        for key, value in stats[0].values.items():
            np.testing.assert_allclose(stats[1].values[key], value, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(fused.theta, portable.theta, rtol=0, atol=2e-6)
    torch.testing.assert_close(optimizers[1].square_avg, optimizers[0].square_avg)


@pytest.mark.parametrize("critic_dim", [None, C], ids=["shared-input", "critic-input"])
def test_fused_clipping_scales_each_run_by_its_own_norm(critic_dim: int | None):
    portable, fused = twin_stacks(critic_dim)
    torch.manual_seed(4)
    portable.grad.normal_(0, 0.1)
    for block in portable.run_blocks(portable.grad):
        block[:, 1] *= 1e-3  # run 1 stays below its bound: left exactly as it is
    fused.grad.copy_(portable.grad)
    original = portable.grad.clone()
    max_norm = torch.tensor([0.5, 0.5, 2.0])
    norms = [stack.clip_grad_norm(max_norm) for stack in (portable, fused)]
    torch.testing.assert_close(norms[1], norms[0])
    torch.testing.assert_close(fused.grad, portable.grad, rtol=1e-5, atol=1e-9)
    after = torch.stack([
        sum((block[:, s] ** 2).sum() for block in fused.run_blocks(fused.grad)) ** 0.5
        for s in range(S)
    ])  # fmt: skip
    torch.testing.assert_close(after, torch.minimum(norms[0], max_norm), rtol=1e-5, atol=0)
    for block, before in zip(fused.run_blocks(fused.grad), fused.run_blocks(original), strict=True):
        assert torch.equal(block[:, 1], before[:, 1])


def test_load_compiles_every_signature_the_updates_use():
    """fused.load (what a sweep's forkserver runs once) covers the argument types of real
    updates: a batch forked after it compiles and loads nothing more."""
    from crop_marl.rl import fused as loops

    loops.load()
    kernels = [loops.ppo_minibatch_grads, loops.a2c_grads, loops.clip_grad_norms]
    kernels.append(loops.rmsprop_step)
    before = [len(k.signatures) for k in kernels]
    for critic_dim in (None, C):
        _, stack = twin_stacks(critic_dim)
        data = rollout(100, critic_dim)  # minibatches of 32 and a last one of 4
        settings = PPOSettings(
            lr=np.full(S, 3e-4), clip_range=np.full(S, 0.2), ent_coef=np.full(S, 0.01),
            vf_coef=np.full(S, 0.5), max_grad_norm=np.full(S, 0.5), n_epochs=1, batch_size=32,
        )  # fmt: skip
        perms = np.stack([np.arange(100)] * S)[None]
        ppo_update(stack, StackedAdam(stack, 1e-5, (0.9, 0.999)), data, settings, perms)
        a2c = A2CSettings(
            lr=np.full(S, 7e-4), ent_coef=np.zeros(S), vf_coef=np.full(S, 0.5),
            max_grad_norm=np.full(S, 0.5),
        )  # fmt: skip
        a2c_update(stack, StackedRMSprop(stack, 0.99, 1e-5), rollout(20, critic_dim), a2c)
    assert [len(k.signatures) for k in kernels] == before


def test_tanh_rows_is_tanh_to_a_few_float32_ulps():
    """The rational tanh: within 3.4e-7 of float64 tanh everywhere (6 float32 ulps of 1), never
    beyond ±1, odd, within an ulp of ±1 beyond the clamp, nan kept nan (a diverged run must not
    look saturated), and the bias column of the rows out left as it was."""
    from crop_marl.rl import fused as loops

    grid = np.geomspace(1e-30, 40, 100_000)
    x = np.concatenate([np.linspace(-12, 12, 400_000), grid, -grid, [0.0, 9.0, 1e6]])
    width = 64
    x = np.concatenate([x, np.zeros(-len(x) % (2 * width))]).astype(np.float32)
    src = x.reshape(-1, 2 * width)  # K = 2 blocks of 64 columns
    dst = np.full((2, len(src), width + 1), 7.0, dtype=np.float32)
    loops.tanh_rows(src, dst)
    got = np.concatenate([dst[0, :, :width], dst[1, :, :width]], 1).reshape(-1)
    assert (dst[:, :, width] == 7.0).all()
    exact = np.tanh(x.astype(np.float64))
    assert np.abs(got - exact).max() <= 3.4e-7
    assert np.abs(got).max() == 1.0
    tiny = (np.abs(x) < 1e-3) & (x != 0)
    assert (np.abs(got[tiny] - exact[tiny]) <= 3e-7 * np.abs(exact[tiny])).all()  # relative
    beyond = np.abs(x) >= 9.0  # tanh(9) is 1 − 3e-8: 1 or the float32 just below it
    assert (np.abs(got[beyond] - np.sign(x[beyond])) <= 6e-8).all()
    assert (got[x == 0] == 0).all()
    flipped = np.full_like(dst, 7.0)
    loops.tanh_rows(-src, flipped)
    np.testing.assert_array_equal(flipped[:, :, :width], -dst[:, :, :width])
    special = np.array([[np.nan, np.inf, -np.inf, -0.0]], dtype=np.float32)
    out = np.zeros((1, 1, 5), dtype=np.float32)
    loops.tanh_rows(special, out)
    assert np.isnan(out[0, 0, 0]) and out[0, 0, 3] == 0.0
    np.testing.assert_allclose(out[0, 0, 1:3], [1.0, -1.0], rtol=0, atol=6e-8)


def test_the_tanh_coefficients_are_tools_fit_tanhs():
    """The rational tanh's coefficients are what tools/fit_tanh.py derives (rounded to float32),
    and its float32 evaluation there is the kernel's: the same values bit for bit."""
    import importlib.util
    from pathlib import Path

    from crop_marl.rl import fused as loops

    path = Path(__file__).resolve().parents[1] / "tools" / "fit_tanh.py"
    spec = importlib.util.spec_from_file_location("fit_tanh", path)
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    p, q, error = tool.fit()
    assert error < 3e-8
    kernel_p = [1.0, loops._P1, loops._P2, loops._P3, loops._P4]
    kernel_q = [1.0, loops._Q1, loops._Q2, loops._Q3, loops._Q4]
    np.testing.assert_array_equal(np.float32(p), np.float32(kernel_p))
    np.testing.assert_array_equal(np.float32(q), np.float32(kernel_q))
    x = np.linspace(-10, 10, 64 * 1000, dtype=np.float32)
    out = np.ones((1, 1000, 65), dtype=np.float32)
    loops.tanh_rows(x.reshape(1000, 64), out)
    np.testing.assert_array_equal(out[0, :, :64].reshape(-1), tool.evaluate_float32(p, q, x))


def test_tanh_rows_of_refuses_arrays_it_would_copy():
    """tanh_rows_of gives views, both nets' halves of a row to consecutive blocks of rows; a
    strided array would reshape into a copy that tanh_rows would write in vain, so it is refused."""
    from crop_marl.rl import fused as loops

    pre = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)  # (S, n, K·H), K = H = 2
    out = np.ones((4, 3, 3), dtype=np.float32)  # (K·S, n, H + 1)
    src, dst = loops.tanh_rows_of(pre, out)
    assert src.shape == (6, 4) and dst.shape == (2, 6, 3)
    loops.tanh_rows(src, dst)
    np.testing.assert_allclose(out[:2, :, :2], np.tanh(pre[..., :2]), atol=3.4e-7)
    np.testing.assert_allclose(out[2:, :, :2], np.tanh(pre[..., 2:]), atol=3.4e-7)
    assert (out[..., 2] == 1).all()
    with pytest.raises(ValueError, match="C-contiguous"):
        loops.tanh_rows_of(pre[:, ::2], out[:, :2])
