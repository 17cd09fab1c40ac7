"""The rollout's compiled loops (crop_marl/rl/fused_rollout.py) against the numpy they replace."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from crop_marl.gridworld.augment import FILL, Rad, augment_drawn  # noqa: E402
from crop_marl.rl import fused_rollout  # noqa: E402


@pytest.mark.parametrize("shape", [(7, 7), (9, 11), (11, 11), (3, 5)])
def test_augment_into_gives_augment_drawns_bits(shape):
    """Every grid the same bits as the numpy reference, for draws anywhere in [0, 1) and at its
    edges (a draw of 0, and the largest float below 1: the last crop place, the largest cutout)."""
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    n = 500
    grids = rng.integers(0, 7, size=(n, *shape), dtype=np.int8)
    u = rng.random((n, 8))
    u[:50] = 0.0
    u[50:100] = np.nextafter(1.0, 0.0)
    u[100:150, ::2] = 0.0
    plan = Rad().plan(shape)
    ch, cw, h0, hn, w0, wn, _ = plan
    out = np.zeros_like(grids)
    fused_rollout.augment_into(grids, u, out, (ch, cw), (h0, w0), (hn, wn), FILL)
    expected = augment_drawn(grids, u, plan)
    np.testing.assert_array_equal(out, expected)
    assert (out == FILL).any(axis=(1, 2)).all()  # every grid was cropped into its FILL border


def _numpy_heads(h2, w3, uniforms):
    """The numpy tail the loop replaced: heads' product, log-softmax, inverse-CDF draw."""
    S = uniforms.shape[0]
    out = np.matmul(h2, w3)
    logits, values = out[:S], out[S:, :, 0]
    shifted = logits - logits.max(-1, keepdims=True)
    log_softmax = shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))
    cdf = np.exp(log_softmax).cumsum(-1)
    actions = np.minimum((cdf <= uniforms[..., None]).sum(-1), w3.shape[2] - 1)
    log_probs = np.take_along_axis(log_softmax, actions[..., None], -1)[..., 0]
    return actions, log_probs, values, cdf


@pytest.mark.parametrize("S,n,A", [(1, 1, 2), (8, 4, 4), (3, 16, 5)])
def test_sample_heads_matches_the_numpy_draw(S, n, A):
    """Actions equal the numpy draw's wherever the uniform is not within rounding of a
    cumulative probability; log-probabilities and values agree to float32 rounding."""
    rng = np.random.default_rng(S * n * A)
    H = 64
    h2 = np.ones((2 * S, n, H + 1), np.float32)
    h2[..., :H] = np.tanh(rng.normal(size=(2 * S, n, H))).astype(np.float32)
    w3 = rng.normal(0, 0.5, size=(2 * S, H + 1, A)).astype(np.float32)
    uniforms = rng.random((S, n), dtype=np.float32)
    uniforms.flat[0] = 0.0
    actions = np.full((S, n), -1, np.int64)
    log_probs, values = np.zeros((S, n), np.float32), np.zeros((S, n), np.float32)
    fused_rollout.sample_heads(h2, w3, uniforms, actions, log_probs, values)
    want_actions, want_log_probs, want_values, cdf = _numpy_heads(h2, w3, uniforms)
    clear = (np.abs(cdf - uniforms[..., None]) > 1e-5).all(-1)
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(actions[clear], want_actions[clear])
    np.testing.assert_allclose(log_probs[clear], want_log_probs[clear], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(values, want_values, rtol=1e-5, atol=1e-5)
    assert ((actions >= 0) & (actions < A)).all()


def test_sample_heads_takes_the_last_action_when_rounding_leaves_the_cdf_below_the_uniform():
    """A uniform above every cumulative probability (the CDF's last value rounds below 1) draws
    the last action, as the numpy draw's clamp does."""
    h2 = np.ones((2, 1, 3), np.float32)
    w3 = np.zeros((2, 3, 3), np.float32)  # three equal logits: cdf ends at 3 · fl(1/3)
    uniforms = np.array([[np.nextafter(np.float32(1), np.float32(0))]], np.float32)
    actions = np.zeros((1, 1), np.int64)
    log_probs, values = np.zeros((1, 1), np.float32), np.zeros((1, 1), np.float32)
    fused_rollout.sample_heads(h2, w3, uniforms, actions, log_probs, values)
    assert actions[0, 0] == 2
    assert log_probs[0, 0] == pytest.approx(np.log(1 / 3), abs=1e-6)


def test_load_compiles_every_signature_a_batch_uses(tmp_path):
    """fused_rollout.load (run once in a sweep's forkserver) covers the argument types of a real
    batch: a native RAD batch's rollouts (the numpy pass) and evaluations compile nothing more."""
    pytest.importorskip("torch")
    from crop_marl.rl.batched import train_batch
    from crop_marl.rl.config import RunConfig

    fused_rollout.load()
    kernels = [fused_rollout.sample_heads, fused_rollout.augment_into]
    before = [len(k.signatures) for k in kernels]
    calls = {"sample_heads": 0}
    real = fused_rollout.sample_heads

    def counted(*args):
        calls["sample_heads"] += 1
        return real(*args)

    configs = [
        RunConfig(
            env="Mazes7",
            observation="rad",
            seed=seed,
            steps=256,
            n_envs=2,
            hyperparams={"n_steps": 64, "batch_size": 64, "n_epochs": 1},
            trainer="batched",
            vec="native",
            eval_envs=["Maze7"],
            eval_every=128,
            eval_episodes=2,
        )
        for seed in range(2)
    ]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(fused_rollout, "sample_heads", counted)
        train_batch(configs, [str(tmp_path / f"s{seed}") for seed in range(2)], device="cpu")
    assert calls["sample_heads"] == 256 // 2  # every rollout step took the compiled draw
    assert [len(k.signatures) for k in kernels] == before
