"""The stacked update's elementwise work as compiled loops (numba), for runs with native kernels.

Between its matrix products a minibatch step of :func:`~crop_marl.rl.stacked.ppo_update` does
about forty torch calls on arrays of a few thousand values: the log-softmax of the logits, the
clipped surrogate's and the value loss's gradients, the entropy's, the figures SB3 logs, then the
per-run gradient norms and their clipping. At these sizes each call costs its dispatch, not its
arithmetic (4-8 µs each, about 0.3 ms of a 1.6 ms step at 8 runs), so runs that need not keep
torch's bits (``native_kernels``) do each of the two in one pass here:

- :func:`ppo_minibatch_grads` and :func:`a2c_grads`: from the heads' product (the last forward
  pass's logits and values) to the loss's gradient w.r.t. them, in the buffer that
  :meth:`~crop_marl.rl.stacked.StackedActorCritic.backward_from_output_grad` reads, and the
  logged figures;
- :func:`clip_grad_norms`: every run's gradient norm over its blocks of the flat ``grad``, and
  the scaling of those over ``max_norm``;
- :func:`rmsprop_step`: A2C's optimizer step in one pass, with a learning rate per run (torch's
  takes four passes, and its square root is several times slower than a vectorised one; Adam
  stays torch's fused kernel, which a loop here does not beat).
- :func:`tanh_rows`: the hidden layers' tanh as a rational function that vectorises, in the
  forward passes of the update, the rollout and the evaluations (about 0.65 of the time of the
  portable path's 2σ(2x) − 1 in torch, a quarter of numpy's tanh).

They compute what the torch ops compute, in float32, in another order: a run's numbers agree with
the torch path's to float32 rounding (tests/test_stacked.py checks both against SB3). The loops
are compiled on first use and cached on disk (numba's ``cache=True``: a few seconds once, then
about 0.1 s a process).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

# error_model="numpy": a division by zero gives inf or nan, as in torch, instead of raising
# (numba's default checks every division, which keeps its loops from vectorising)
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


# tanh(x) ≈ x·P(u)/Q(u), u = x²/81, P(0) = Q(0) = 1, for |x| ≤ 9 (beyond, tanh is within 2.4e-8 of
# ±1): a rational fit minimising the largest absolute error (tools/fit_tanh.py derives it; 2.0e-8 in
# float64). Evaluated in float32 it is within 3.4e-7 of tanh (6 ulps of 1; 2σ(2x) − 1,
# stacked.tanh_into, is within 2.4e-7), its mean error over N(0, 1) inputs 2.7e-8 (2σ(2x) − 1:
# 3.4e-8) with no bias to either side, and it is only multiplications, additions and one division,
# which LLVM vectorises: 65k values in about 48 µs against 75 µs for torch's 2σ(2x) − 1 and 200 µs
# for numpy's tanh; numba's math.tanh calls the C library's tanhf one value at a time.
_TANH_CLAMP, _TANH_SCALE = np.float32(9.0), np.float32(1 / 81)
_P1, _P2, _P3, _P4 = (np.float32(v) for v in (
    10.838074221126451, 22.92927159819159, 10.945814277354529, 0.574182585893355,
))  # fmt: skip
_Q1, _Q2, _Q3, _Q4 = (np.float32(v) for v in (
    37.83806134145302, 169.75856928949392, 174.54353367527244, 33.44592403001722,
))  # fmt: skip


@numba.njit(inline="always", error_model="numpy")
def _tanh(x: np.float32) -> np.float32:
    a = min(abs(x), _TANH_CLAMP)  # nan stays nan (numba's min keeps its first argument's)
    u = a * a * _TANH_SCALE
    num = (((_P4 * u + _P3) * u + _P2) * u + _P1) * u + np.float32(1.0)
    den = (((_Q4 * u + _Q3) * u + _Q2) * u + _Q1) * u + np.float32(1.0)
    # near the clamp the float32 evaluation rounds up to 1 + 1 ulp: tanh never leaves [-1, 1]
    return np.float32(math.copysign(min(a * num / den, np.float32(1.0)), x))


@_jit
def tanh_rows(src: NDArray[np.float32], dst: NDArray[np.float32]) -> None:
    """tanh of K blocks of columns into K arrays of rows: ``dst[k, r, :H] = tanh(src[r, kH :
    (k + 1)H])`` with H = src's width / K (dst's last column, the next layer's bias input, is
    left as it is).

    Args:
        src: (R, K·H) pre-activations, C-contiguous (a stack's first-layer product holds both
            nets' halves side by side: K = 2).
        dst: (K, R, W ≥ H) written, C-contiguous.
    """
    R, width = src.shape
    K = dst.shape[0]
    H = width // K
    for r in range(R):
        for k in range(K):
            row, out = src[r, k * H : (k + 1) * H], dst[k, r, :H]
            for j in range(H):
                out[j] = _tanh(row[j])


def tanh_rows_of(
    pre: NDArray[np.float32], out: NDArray[np.float32]
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """:func:`tanh_rows`'s (src, dst) views of a layer's product and its output.

    Args:
        pre: (..., K·H) the product, C-contiguous: each row K blocks of H columns (a stack's
            first layer: both nets' halves, K = 2; or one net's, K = 1).
        out: (..., H + 1) the output with its bias column, C-contiguous, K times pre's rows:
            block k of pre's row r goes to out's row k·R + r.

    Raises:
        ValueError: either is not contiguous (the views would be copies, and tanh_rows would
            write into a copy).
    """
    H = out.shape[-1] - 1
    src = pre.reshape(-1, pre.shape[-1])
    dst = out.reshape(pre.shape[-1] // H, src.shape[0], H + 1)
    if not (np.may_share_memory(src, pre) and np.may_share_memory(dst, out)):
        raise ValueError("tanh_rows_of needs C-contiguous arrays (a reshape here would copy)")
    return src, dst


@_jit
def _log_softmax_stats(
    h: NDArray[np.float32], lse: NDArray[np.float32], neg_entropy: NDArray[np.float32]
) -> None:
    """Per sample i of one run's (A, n) logits ``h``: ``lse[i]`` = logsumexp over the actions and
    ``neg_entropy[i]`` = Σ p log p."""
    A, n = h.shape
    for i in range(n):
        m = h[0, i]
        for a in range(1, A):
            m = max(m, h[a, i])
        z = np.float32(0.0)
        for a in range(A):
            z += np.float32(math.exp(h[a, i] - m))
        lse[i] = m + np.float32(math.log(z))
    neg_entropy[:] = 0.0
    for a in range(A):
        for i in range(n):
            log_p = h[a, i] - lse[i]
            neg_entropy[i] += np.float32(math.exp(log_p)) * log_p


@_jit
def _policy_grads(
    h: NDArray[np.float32],
    actions: NDArray[np.int64],
    lse: NDArray[np.float32],
    neg_entropy: NDArray[np.float32],
    grad_log_prob: NDArray[np.float32],
    ent_factor: np.float32,
    with_entropy: bool,
    out: NDArray[np.float32],
) -> None:
    """One run's (n, A) gradient w.r.t. its logits ``h`` (A, n): the policy term
    ``grad_log_prob[i]·(onehot − p)`` plus, ``with_entropy``, ``ent_factor·p·(log p + H)``."""
    A, n = h.shape
    for a in range(A):
        for i in range(n):
            log_p = h[a, i] - lse[i]
            p = np.float32(math.exp(log_p))
            d = ((np.float32(1.0) if a == actions[i] else np.float32(0.0)) - p) * grad_log_prob[i]
            if with_entropy:
                d += p * (log_p - neg_entropy[i]) * ent_factor
            out[i, a] = d


@_jit
def ppo_minibatch_grads(
    heads: NDArray[np.float32],
    actions: NDArray[np.int64],
    old_log_prob: NDArray[np.float32],
    returns: NDArray[np.float32],
    advantages: NDArray[np.float32],
    start: int,
    clip_low: NDArray[np.float32],
    clip_high: NDArray[np.float32],
    vf_factor: NDArray[np.float32],
    pg_factor: np.float32,
    ent_factor: NDArray[np.float32],
    with_entropy: bool,
    dout: NDArray[np.float32],
    logs: NDArray[np.float32],
) -> None:
    """One PPO minibatch of every run: the loss's gradient w.r.t. the heads' outputs, and the
    per-sample figures SB3 logs.

    Args:
        heads: (2S, A, n) the forward pass's heads product: runs' logits in ``[:S]``, values in
            row 0 of ``[S:]``.
        actions, old_log_prob, returns, advantages: (S, N) the epoch's samples in its order; the
            minibatch is columns ``start : start + n``.
        clip_low, clip_high, vf_factor, ent_factor: (S,) ``1 ∓ clip_range``, ``2·vf_coef / n``
            and ``ent_coef / n``; ``pg_factor`` = −1 / n.
        dout: (2S, n, A) written: the gradients w.r.t. the logits in ``[:S]``, w.r.t. the values
            in column 0 of ``[S:]`` (its other columns are left as they are, zero).
        logs: (5, S, n) written: min(surrogate, clipped surrogate), squared value error,
            Σ p log p, 1 where the ratio was clipped, the approximate KL ``(r − 1) − log r``.
    """
    S = heads.shape[0] // 2
    n = heads.shape[2]
    lse = np.empty(n, np.float32)
    neg_entropy = np.empty(n, np.float32)
    grad_log_prob = np.empty(n, np.float32)
    for s in range(S):
        h = heads[s]
        _log_softmax_stats(h, lse, neg_entropy)
        for i in range(n):
            j = start + i
            log_ratio = h[actions[s, j], i] - lse[i] - old_log_prob[s, j]
            ratio = np.float32(math.exp(log_ratio))
            clipped = min(max(ratio, clip_low[s]), clip_high[s])
            surrogate = ratio * advantages[s, j]
            surrogate_clipped = clipped * advantages[s, j]
            # the gradient flows through the unclipped term where it is the minimum
            flows = surrogate <= surrogate_clipped
            grad_log_prob[i] = (surrogate if flows else np.float32(0.0)) * pg_factor
            value_error = heads[S + s, 0, i] - returns[s, j]
            dout[S + s, i, 0] = value_error * vf_factor[s]
            logs[0, s, i] = min(surrogate, surrogate_clipped)
            logs[1, s, i] = value_error * value_error
            logs[2, s, i] = neg_entropy[i]
            logs[3, s, i] = np.float32(1.0) if ratio != clipped else np.float32(0.0)
            logs[4, s, i] = (ratio - np.float32(1.0)) - log_ratio
        _policy_grads(
            h, actions[s, start:], lse, neg_entropy, grad_log_prob, ent_factor[s], with_entropy,
            dout[s],
        )  # fmt: skip


@_jit
def a2c_grads(
    heads: NDArray[np.float32],
    actions: NDArray[np.int64],
    returns: NDArray[np.float32],
    advantages: NDArray[np.float32],
    vf_factor: NDArray[np.float32],
    ent_factor: NDArray[np.float32],
    with_entropy: bool,
    dout: NDArray[np.float32],
    logs: NDArray[np.float32],
) -> None:
    """A2C's loss over each run's whole rollout: its gradient w.r.t. the heads' outputs.

    Args:
        heads: (2S, A, N) the forward pass's heads product (as :func:`ppo_minibatch_grads`).
        actions, returns, advantages: (S, N).
        vf_factor, ent_factor: (S,) ``2·vf_coef / N`` and ``ent_coef / N``.
        dout: (2S, N, A) written as in :func:`ppo_minibatch_grads`.
        logs: (3, S) written: the policy loss −mean(A·log π), the value loss mean((v − R)²), and
            the mean of Σ p log p.
    """
    S = heads.shape[0] // 2
    N = heads.shape[2]
    lse = np.empty(N, np.float32)
    neg_entropy = np.empty(N, np.float32)
    grad_log_prob = np.empty(N, np.float32)
    for s in range(S):
        h = heads[s]
        _log_softmax_stats(h, lse, neg_entropy)
        policy_loss = value_loss = entropy = np.float32(0.0)
        for i in range(N):
            grad_log_prob[i] = advantages[s, i] * np.float32(-1.0 / N)
            policy_loss -= advantages[s, i] * (h[actions[s, i], i] - lse[i])
            value_error = heads[S + s, 0, i] - returns[s, i]
            dout[S + s, i, 0] = value_error * vf_factor[s]
            value_loss += value_error * value_error
            entropy += neg_entropy[i]
        _policy_grads(
            h, actions[s], lse, neg_entropy, grad_log_prob, ent_factor[s], with_entropy, dout[s]
        )
        logs[0, s] = policy_loss / N
        logs[1, s] = value_loss / N
        logs[2, s] = entropy / N


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=True)
def _add_block_squares(
    grad: NDArray[np.float32], blocks: NDArray[np.int64], squares: NDArray[np.float32]
) -> None:
    """Add each run's sum of squared gradients over ``blocks`` into ``squares`` (S,) (fastmath:
    the sums may be reordered, so they vectorize)."""
    S = squares.shape[0]
    for b in range(blocks.shape[0]):
        offset, k, m = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        for kk in range(k):
            for s in range(S):
                base = offset + (kk * S + s) * m
                part = grad[base : base + m]  # (indexing the slice from 0 lets the loop vectorize)
                acc = np.float32(0.0)
                for j in range(m):
                    acc += part[j] * part[j]
                squares[s] += acc


@_jit
def clip_grad_norms(
    grad: NDArray[np.float32],
    blocks: NDArray[np.int64],
    max_norm: NDArray[np.float32],
    norms: NDArray[np.float32],
) -> None:
    """Scale each run's gradient to norm at most ``max_norm[s]``, as ``clip_grad_norm_`` does
    (factor ``max_norm / (norm + 1e-6)`` where below 1).

    Args:
        grad: the flat gradient, laid out as :class:`~crop_marl.rl.stacked.StackedActorCritic`'s
            ``theta``.
        blocks: (B, 3) rows ``(offset, k, m)``: a block of ``k·S·m`` values at ``offset``, viewed
            (k, S, m) with the run on dim 1 (``run_blocks``).
        max_norm: (S,); norms: (S,) written: the norms before scaling.
    """
    S = norms.shape[0]
    squares = np.zeros(S, np.float32)
    _add_block_squares(grad, blocks, squares)
    factor = np.empty(S, np.float32)
    for s in range(S):
        norms[s] = math.sqrt(squares[s])
        factor[s] = min(max_norm[s] / (norms[s] + np.float32(1e-6)), np.float32(1.0))
    for b in range(blocks.shape[0]):
        offset, k, m = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        for kk in range(k):
            for s in range(S):
                if factor[s] < 1.0:  # a factor of 1 changes nothing
                    base = offset + (kk * S + s) * m
                    part = grad[base : base + m]
                    c = factor[s]
                    for j in range(m):
                        part[j] *= c


@_jit
def rmsprop_step(
    theta: NDArray[np.float32],
    grad: NDArray[np.float32],
    square_avg: NDArray[np.float32],
    blocks: NDArray[np.int64],
    lr: NDArray[np.float32],
    alpha: np.float32,
    eps: np.float32,
) -> None:
    """One step of ``torch.optim.RMSprop`` (no momentum, not centred) in one pass: the running
    average of squared gradients, then ``theta −= lr[s]·grad / (√avg + eps)``, learning rate
    ``lr[s]`` for run s (``theta``, ``grad``, ``square_avg`` flat, ``blocks`` as in
    :func:`clip_grad_norms`)."""
    S = lr.shape[0]
    keep = np.float32(1.0) - alpha
    for b in range(blocks.shape[0]):
        offset, k, m = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        for kk in range(k):
            for s in range(S):
                base = offset + (kk * S + s) * m
                p, g, avg = (
                    theta[base : base + m],
                    grad[base : base + m],
                    square_avg[base : base + m],
                )
                step = lr[s]
                for j in range(m):
                    avg[j] = alpha * avg[j] + keep * g[j] * g[j]
                    p[j] -= step * g[j] / (np.float32(math.sqrt(avg[j])) + eps)


def load() -> None:
    """Compile (or load from numba's cache) every loop for the argument types the updates pass.

    The first loop a process loads also sets up numba's compiler (about 1.3 s); a sweep's
    forkserver calls this once (:mod:`crop_marl.rl.fused_preload`), so that each batch forked
    from it starts with both done."""
    S, A, n, N = 1, 2, 2, 4
    f32, i64 = np.float32, np.int64
    heads, dout = np.zeros((2 * S, A, n), f32), np.zeros((2 * S, n, A), f32)
    samples = np.zeros((S, N), f32)
    actions, per_run = np.zeros((S, N), i64), np.ones(S, f32)
    args = (heads, actions, samples, samples, samples, 0, per_run, per_run, per_run, f32(-0.5))
    logged = np.zeros((5, 2, S, n), f32)
    for logs in (logged[:, 0], logged[:, 0].copy()):  # a minibatch's row of the epoch's, or its own
        ppo_minibatch_grads(*args, per_run, True, dout, logs)
    heads_all, dout_all = np.zeros((2 * S, A, N), f32), np.zeros((2 * S, N, A), f32)
    a2c_grads(
        heads_all,
        actions,
        samples,
        samples,
        per_run,
        per_run,
        True,
        dout_all,
        np.zeros((3, S), f32),
    )
    theta, blocks = np.zeros(4, f32), np.array([[0, 1, 4]], dtype=i64)
    clip_grad_norms(theta.copy(), blocks, per_run, np.zeros(S, f32))
    rmsprop_step(theta, theta.copy(), theta.copy(), blocks, per_run, f32(0.99), f32(1e-5))
    tanh_rows(np.zeros((1, 2), f32), np.ones((2, 1, 2), f32))


__all__ = [
    "a2c_grads",
    "clip_grad_norms",
    "load",
    "ppo_minibatch_grads",
    "rmsprop_step",
    "tanh_rows",
    "tanh_rows_of",
]
