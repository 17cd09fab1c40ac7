"""RAD: the augmentation baseline on Full Observation (Laskin et al. 2020, as the paper adapts it).

One augmentation of a (rows, cols) grid is, in order:

1. a random crop to ``round(crop · side)`` of each side (84%: 7→6, 9→8, 11→9);
2. a random translation of that crop back into a grid of the full shape, the rest filled with −1;
3. a random cutout: a patch of ``int(0.04·side) … int(0.24·side)`` cells a side (0–1 at 7, 0–2 at
   11) at a random place, filled with −1.

Every draw comes from the ``numpy.random.Generator`` passed in — the env's seeded ``np_random``
inside this project — so a seed reproduces the same augmentations.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np
from gymnasium.spaces import Box
from numpy.typing import NDArray

from .grid import MAX_CODE
from .observation_type import OBS_DTYPE, ObservationType

FILL = -1


def rad_sizes(
    shape: tuple[int, int], crop: float = 0.84, cutout: tuple[float, float] = (0.04, 0.24)
) -> tuple[tuple[int, int], tuple[tuple[int, int], tuple[int, int]]]:
    """The crop size and the inclusive cutout side ranges for a grid of ``shape``.

    Returns:
        ((crop_rows, crop_cols), ((cut_rows_min, cut_rows_max), (cut_cols_min, cut_cols_max)))
    """
    crop_size = (max(1, round(crop * shape[0])), max(1, round(crop * shape[1])))
    cut = tuple((int(cutout[0] * s), int(cutout[1] * s)) for s in shape)
    return crop_size, cut  # type: ignore[return-value]


@lru_cache(maxsize=256)
def _plan(
    shape: tuple[int, int], crop: float, cutout: tuple[float, float]
) -> tuple[int, int, int, int, int, int, NDArray[np.int8]]:
    """(crop_rows, crop_cols, cut_rows_min, cut_rows_choices, cut_cols_min, cut_cols_choices,
    an all-FILL grid to copy)."""
    (ch, cw), ((h0, h1), (w0, w1)) = rad_sizes(shape, crop, cutout)
    blank = np.full(shape, FILL, dtype=OBS_DTYPE)
    blank.setflags(write=False)
    return ch, cw, h0, h1 - h0 + 1, w0, w1 - w0 + 1, blank


def rad(
    full_obs: NDArray[Any],
    rng: np.random.Generator,
    crop: float = 0.84,
    cutout: tuple[float, float] = (0.04, 0.24),
) -> NDArray[np.int8]:
    """A random crop + translate + cutout of ``full_obs``: same shape, −1 where nothing is seen."""
    return _augment(full_obs, rng, _plan(full_obs.shape, crop, tuple(cutout)))


def _augment(full_obs: NDArray[Any], rng: np.random.Generator, plan: tuple) -> NDArray[np.int8]:
    """:func:`rad` with its sizes already worked out (``plan``, from :func:`_plan`)."""
    rows, cols = full_obs.shape
    ch, cw, h0, hn, w0, wn, blank = plan
    # All eight uniform draws in one call (the same numbers as separate calls, in order): the
    # call, not the numbers, is what costs here (bench key obs_us.rad); rng.integers with array
    # bounds costs several times more.
    u0, u1, u2, u3, u4, u5, v0, v1 = rng.random(8).tolist()
    i, j = int(u0 * (rows - ch + 1)), int(u1 * (cols - cw + 1))
    y0, x0 = int(u2 * (rows - ch + 1)), int(u3 * (cols - cw + 1))
    h, w = h0 + int(u4 * hn), w0 + int(u5 * wn)
    out = blank.copy()
    out[y0 : y0 + ch, x0 : x0 + cw] = full_obs[i : i + ch, j : j + cw]
    if h and w:  # the cutout's place comes after its size, uniformly over the cells it fits
        y, x = int(v0 * (rows - h + 1)), int(v1 * (cols - w + 1))
        out[y : y + h, x : x + w] = FILL
    return out


def draws(rngs: Sequence[np.random.Generator]) -> NDArray[np.float64]:
    """(n, 8) the eight uniform draws of one augmentation from each of ``rngs``, in order (what
    :func:`_augment` draws from each)."""
    if not rngs:
        return np.empty((0, 8))
    return np.concatenate([rng.random(8) for rng in rngs]).reshape(len(rngs), 8)


def augment_batch(
    full_obs: NDArray[Any], rngs: Sequence[np.random.Generator], plan: tuple
) -> NDArray[np.int8]:
    """:func:`_augment` of every grid of ``full_obs`` (n, rows, cols), grid k drawing from
    ``rngs[k]``: the same eight draws per grid, in order, as n calls of it, so the same bits
    (tests/test_augment.py). The batched trainer's rollouts augment every env copy of a step at
    once."""
    return augment_drawn(full_obs, draws(rngs), plan)


def augment_drawn(full_obs: NDArray[Any], u: NDArray[np.float64], plan: tuple) -> NDArray[np.int8]:
    """:func:`augment_batch` with the draws given: ``u`` (n, 8), grid k's eight uniforms in the
    order :func:`_augment` draws them (an evaluation knows an episode's draws in advance). The
    crops are one flat gather and scatter for all grids, the cutouts one mask."""
    n, rows, cols = full_obs.shape
    ch, cw, h0, hn, w0, wn, blank = plan
    window, scales, r, c = _flat_plan(rows, cols, ch, cw, hn, wn)
    # int() of a non-negative float64 is its floor, as astype(int64) is; the products are
    # _augment's, column by column
    at = (u[:, :6] * scales).astype(np.int64)  # crop row, col; paste row, col; cut h, w offsets
    cells = np.arange(n)[:, None] * (rows * cols) + window  # (n, ch·cw) each grid's crop window
    out = np.broadcast_to(blank, (n, rows, cols)).copy()
    flat = out.reshape(-1)
    flat[cells + (at[:, 2] * cols + at[:, 3])[:, None]] = full_obs.reshape(-1)[
        cells + (at[:, 0] * cols + at[:, 1])[:, None]
    ]
    h, w = h0 + at[:, 4], w0 + at[:, 5]
    y = (u[:, 6] * (rows - h + 1)).astype(np.int64)
    x = (u[:, 7] * (cols - w + 1)).astype(np.int64)
    in_rows = (r >= y[:, None]) & (r < (y + h)[:, None])  # (n, rows)
    in_cols = (c >= x[:, None]) & (c < (x + w)[:, None])  # (n, cols)
    np.putmask(out, in_rows[:, :, None] & in_cols[:, None, :], FILL)  # a side of 0 cuts nothing
    return out


@lru_cache(maxsize=256)
def _flat_plan(
    rows: int, cols: int, ch: int, cw: int, hn: int, wn: int
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    """A (ch, cw) crop's flat cells in a (rows, cols) grid, the factors of the first six
    draws (crop row and col, paste row and col, cutout height and width, with hn and wn the
    numbers of cutout sizes), and the grid's row and column indices."""
    window = (np.arange(ch)[:, None] * cols + np.arange(cw)).reshape(-1)
    free_rows, free_cols = rows - ch + 1, cols - cw + 1
    scales = np.array([free_rows, free_cols, free_rows, free_cols, hn, wn], dtype=np.float64)
    return window, scales, np.arange(rows), np.arange(cols)


@dataclass(frozen=True)
class Rad(ObservationType):
    """RAD on Full Observation, seeded from the env's generator.

    Attributes:
        crop: share of each side kept by the random crop, in (0, 1].
        cutout: [low, high) share of each side for the cutout patch, 0 <= low <= high < 1.
        augment: False gives the un-augmented grid in RAD's space (for evaluating without it).
        seed: seeds this object's own generator when used outside the project's envs
            (as a supersuit transform); the envs pass their ``np_random`` instead.
    """

    crop: float = 0.84
    cutout: tuple[float, float] = (0.04, 0.24)
    augment: bool = True
    seed: int | None = None
    # shape -> _plan(...): a dict lookup costs less than the lru_cache call, and RAD runs once
    # per agent and step (bench key obs_us.rad)
    _plans: dict[tuple[int, ...], tuple] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    name: ClassVar[str] = "rad"
    params: ClassVar[dict[str, str]] = {
        "crop": "share of each side kept, in (0, 1], default 0.84",
        "cutout": "(low, high) share of each side, 0 <= low <= high < 1, default (0.04, 0.24)",
        "augment": "bool, default true (false: plain grid in RAD's space)",
        "seed": "int, only for use outside the project's envs",
    }
    size_independent: ClassVar[bool] = False
    stochastic: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if not isinstance(self.crop, (int, float)) or not 0 < self.crop <= 1:
            raise ValueError(f"RAD crop must be a share in (0, 1] of each side, got {self.crop!r}")
        cut = tuple(self.cutout) if isinstance(self.cutout, (list, tuple)) else None
        numeric = cut is not None and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in cut
        )
        if not numeric or len(cut) != 2 or not 0 <= cut[0] <= cut[1] < 1:
            raise ValueError(
                f"RAD cutout must be (low, high) with 0 <= low <= high < 1, got {self.cutout!r}"
            )
        object.__setattr__(self, "cutout", (float(cut[0]), float(cut[1])))
        if not isinstance(self.augment, (bool, np.bool_)):
            raise ValueError(f"RAD augment must be True or False, got {self.augment!r}")
        object.__setattr__(self, "_rng", np.random.default_rng(self.seed))

    def space(self, full: Box, agent: Any = None) -> Box:
        return Box(FILL, MAX_CODE, shape=full.shape, dtype=OBS_DTYPE)

    def observe(self, full_obs, pos, rng):
        if not self.augment:
            return full_obs.astype(OBS_DTYPE, copy=True)
        return _augment(full_obs, self._rng if rng is None else rng, self.plan(full_obs.shape))

    def plan(self, shape: tuple[int, ...]) -> tuple:
        """The sizes of an augmentation of a grid of ``shape`` (:func:`augment_batch`'s plan)."""
        plan = self._plans.get(shape)
        if plan is None:
            plan = self._plans[shape] = _plan(shape, self.crop, self.cutout)
        return plan

    def describe(self) -> str:
        return f"rad(crop={self.crop},cutout={self.cutout[0]}-{self.cutout[1]})" + (
            "" if self.augment else "[unaugmented]"
        )
