"""A rollout step's per-slot work as compiled loops (numba), for the batched trainer on the CPU.

Each step of a batched rollout does, for every slot (run × env copy), work of a few dozen values
in numpy calls that cost their dispatch, not their arithmetic (1-5 µs a call, a dozen calls):

- :func:`sample_heads`: the heads' product, log-softmax, inverse-CDF draw and log-probability of
  :class:`~crop_marl.rl.rollout_policy.RolloutPolicy` (about 35 µs of numpy calls at 8 runs × 4
  copies, here about 2 µs). Its exponentials round as the C library's, not numpy's, so its
  log-probabilities agree with the numpy ones to float32 rounding; it runs only where the numpy
  rollout does (runs that are not ``deterministic = "portable"``).
- :func:`augment_into`: RAD's crop, translation and cutout of every grid of a step
  (:func:`crop_marl.gridworld.augment.augment_drawn`, about 110 µs at 32 grids of 11×11, here
  about 3 µs). Every value is an integer computed as numpy computes it, so the grids are the same
  bits (tests/test_fused_rollout.py), and every run uses it, portable ones included.

Compiled on first use and cached on disk, as :mod:`crop_marl.rl.fused`; :func:`load` compiles both
for the types the trainer passes.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

# error_model="numpy": no zero-division checks, which would keep the loops from vectorising
_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def sample_heads(
    h2: NDArray[np.float32],
    w3: NDArray[np.float32],
    uniforms: NDArray[np.float32],
    actions: NDArray[np.int64],
    log_probs: NDArray[np.float32],
    values: NDArray[np.float32],
) -> None:
    """The heads of one rollout step and one categorical draw per slot.

    Args:
        h2: (2S, n, H + 1) the second hidden layers' outputs (policy nets in ``[:S]``, value nets
            in ``[S:]``) with a last column of ones.
        w3: (2S, H + 1, A) the heads' weights (the value heads' in column 0).
        uniforms: (S, n) in [0, 1): slot (s, i) takes the first action whose cumulative
            probability exceeds ``uniforms[s, i]`` (the last action if none does).
        actions: (S, n) written: the actions drawn.
        log_probs: (S, n) written: their log-probabilities.
        values: (S, n) written: the value heads' outputs.
    """
    S, n = uniforms.shape
    K, A = w3.shape[1], w3.shape[2]
    logits = np.empty(A, np.float32)
    for s in range(S):
        for i in range(n):
            x = h2[s, i]
            for a in range(A):
                acc = np.float32(0.0)
                for k in range(K):
                    acc += x[k] * w3[s, k, a]
                logits[a] = acc
            top = logits[0]
            for a in range(1, A):
                top = max(top, logits[a])
            z = np.float32(0.0)
            for a in range(A):
                z += np.float32(math.exp(logits[a] - top))
            log_z = np.float32(math.log(z))
            u, cdf, chosen = uniforms[s, i], np.float32(0.0), A - 1
            for a in range(A):
                cdf += np.float32(math.exp((logits[a] - top) - log_z))
                if cdf > u:
                    chosen = a
                    break
            actions[s, i] = chosen
            log_probs[s, i] = (logits[chosen] - top) - log_z
            v, acc = h2[S + s, i], np.float32(0.0)
            for k in range(K):
                acc += v[k] * w3[S + s, k, 0]
            values[s, i] = acc


@_jit
def augment_into(
    grids: NDArray[np.int8],
    u: NDArray[np.float64],
    out: NDArray[np.int8],
    crop: tuple[int, int],
    cut_min: tuple[int, int],
    cut_choices: tuple[int, int],
    fill: int,
) -> None:
    """RAD's augmentation of every grid (:func:`crop_marl.gridworld.augment.augment_drawn`, the
    same bits).

    Args:
        grids: (n, rows, cols) the full observations.
        u: (n, 8) grid k's eight uniform draws, in the order RAD draws them.
        out: (n, rows, cols) written: the augmented grids.
        crop: (crop_rows, crop_cols); cut_min, cut_choices: the smallest cutout side and the
            number of sides, per axis (:func:`crop_marl.gridworld.augment.rad_sizes`).
        fill: the code of a cell not seen.
    """
    n, rows, cols = grids.shape
    ch, cw = crop
    free_rows, free_cols = rows - ch + 1, cols - cw + 1
    for k in range(n):
        # int() of a non-negative float64 product: its floor, as numpy's astype(int64)
        i, j = np.int64(u[k, 0] * free_rows), np.int64(u[k, 1] * free_cols)
        y0, x0 = np.int64(u[k, 2] * free_rows), np.int64(u[k, 3] * free_cols)
        h = cut_min[0] + np.int64(u[k, 4] * cut_choices[0])
        w = cut_min[1] + np.int64(u[k, 5] * cut_choices[1])
        grid, target = grids[k], out[k]
        target[:, :] = fill
        for r in range(ch):
            for c in range(cw):
                target[y0 + r, x0 + c] = grid[i + r, j + c]
        y, x = np.int64(u[k, 6] * (rows - h + 1)), np.int64(u[k, 7] * (cols - w + 1))
        for r in range(y, y + h):  # a side of 0 cuts nothing
            for c in range(x, x + w):
                target[r, c] = fill


def load() -> None:
    """Compile (or load from numba's cache) both loops for the types the trainer passes."""
    f32 = np.float32
    h2, w3 = np.ones((2, 1, 3), f32), np.zeros((2, 3, 2), f32)
    out = np.zeros((1, 1), f32)
    sample_heads(h2, w3, np.zeros((1, 1), f32), np.zeros((1, 1), np.int64), out, out.copy())
    grids = np.zeros((1, 3, 3), np.int8)
    augment_into(grids, np.zeros((1, 8)), grids.copy(), (2, 2), (0, 0), (1, 1), -1)


__all__ = ["augment_into", "load", "sample_heads"]
