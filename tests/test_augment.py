"""crop_marl.gridworld.augment: RAD (random crop, translate and cutout of the full observation).

To see what an augmentation did, the tests feed it a grid whose every cell holds its own flat
index (0 … rows·cols−1, all >= 0): each visible output cell then says where it came from, and −1
marks what was cropped away or cut out.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.spaces import Box

import crop_marl
from crop_marl.gridworld.augment import FILL, Rad, rad, rad_sizes
from crop_marl.gridworld.crop import full_space
from crop_marl.gridworld.observations import make_observation


def _index_grid(n):
    return np.arange(n * n, dtype=np.int8).reshape(n, n)


def _analyse(out, n):
    """(translation, visible cells, fill cells) of one augmentation of _index_grid(n)."""
    visible = np.argwhere(out != FILL)
    shifts = {(int(out[r, c]) // n - r, int(out[r, c]) % n - c) for r, c in visible}
    return shifts, visible, np.argwhere(out == FILL)


@pytest.mark.parametrize(
    ("n", "crop", "cut"), [(7, 6, (0, 1)), (9, 8, (0, 2)), (11, 9, (0, 2)), (15, 13, (0, 3))]
)
def test_rad_sizes(n, crop, cut):
    assert rad_sizes((n, n)) == ((crop, crop), (cut, cut))


def test_rad_sizes_of_a_rectangle():
    assert rad_sizes((7, 11)) == ((6, 9), ((0, 1), (0, 2)))


@pytest.mark.parametrize("n", [7, 9, 11])
def test_crop_and_translate_without_cutout(n):
    (ch, cw), _ = rad_sizes((n, n))
    rng = np.random.default_rng(n)
    sources, places = set(), set()
    for _ in range(400):
        out = rad(_index_grid(n), rng, cutout=(0.0, 0.0))
        assert out.shape == (n, n) and out.dtype == np.int8
        shifts, visible, _ = _analyse(out, n)
        assert len(shifts) == 1  # a pure translation of one window
        assert len(visible) == ch * cw
        (y0, x0), (y1, x1) = visible.min(axis=0), visible.max(axis=0)
        assert (y1 - y0 + 1, x1 - x0 + 1) == (ch, cw)
        (dr, dc) = shifts.pop()
        sources.add((y0 + dr, x0 + dc))
        places.add((int(y0), int(x0)))
    # every crop origin and every placement happens
    assert sources == {(i, j) for i in range(n - ch + 1) for j in range(n - cw + 1)}
    assert places == sources


@pytest.mark.parametrize(("n", "max_side"), [(7, 1), (9, 2), (11, 2)])
def test_cutout_sizes_stay_in_range(n, max_side):
    rng = np.random.default_rng(0)
    areas, sides = set(), set()
    for _ in range(1500):
        out = rad(_index_grid(n), rng, crop=1.0)
        shifts, visible, holes = _analyse(out, n)
        assert shifts == {(0, 0)}  # crop=1: nothing moves
        if len(holes):
            (y0, x0), (y1, x1) = holes.min(axis=0), holes.max(axis=0)
            h, w = y1 - y0 + 1, x1 - x0 + 1
            assert h * w == len(holes)  # one solid rectangle
            assert 1 <= h <= max_side and 1 <= w <= max_side
            sides.update((int(h), int(w)))
        areas.add(len(holes))
    assert sides == set(range(1, max_side + 1))
    assert areas == {a * b for a in range(max_side + 1) for b in range(max_side + 1)}


@pytest.mark.parametrize("n", [7, 11])
def test_full_augmentation_counts(n):
    (ch, cw), ((_, hmax), (_, wmax)) = rad_sizes((n, n))
    rng = np.random.default_rng(1)
    counts = set()
    for _ in range(500):
        out = rad(_index_grid(n), rng)
        shifts, visible, holes = _analyse(out, n)
        assert len(shifts) == 1
        lost = len(holes) - (n * n - ch * cw)
        assert 0 <= lost <= hmax * wmax  # the cutout removes at most one patch of visible cells
        counts.add(len(holes))
        assert set(np.unique(out)) <= set(range(-1, n * n))
    assert min(counts) == n * n - ch * cw


def test_same_seed_same_augmentation_different_seeds_differ():
    grid = _index_grid(9)

    def draws(seed):
        rng = np.random.default_rng(seed)
        return [rad(grid, rng) for _ in range(20)]

    a, b, c = draws(0), draws(0), draws(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    assert len({x.tobytes() for x in a}) > 5


def test_rad_keeps_the_input_untouched_and_ignores_global_random_state():
    grid = _index_grid(7)
    before = grid.copy()
    # the legacy global state is touched on purpose: RAD must not read it
    np.random.seed(0)  # noqa: NPY002
    x = rad(grid, np.random.default_rng(5))
    np.random.seed(1)  # noqa: NPY002
    y = rad(grid, np.random.default_rng(5))
    np.testing.assert_array_equal(grid, before)
    np.testing.assert_array_equal(x, y)


def test_rad_space_and_unaugmented_mode():
    full = full_space((7, 7))
    assert Rad().space(full) == Box(-1, 5, (7, 7), np.int8)
    env = crop_marl.parallel_env("Maze7", observation={"type": "rad", "augment": False})
    plain = crop_marl.parallel_env("Maze7")
    obs, _ = env.reset(seed=0)
    ref, _ = plain.reset(seed=0)
    np.testing.assert_array_equal(obs["agent_0"], ref["agent_0"])
    space = env.observation_space("agent_0")
    assert space.low.min() == -1 and space == Box(-1, 5, (7, 7), np.int8)
    for action in (1, 1, 0, 0):
        obs, *_ = env.step({"agent_0": action})
        ref, *_ = plain.step({"agent_0": action})
        np.testing.assert_array_equal(obs["agent_0"], ref["agent_0"])
        assert space.contains(obs["agent_0"])
    assert "[unaugmented]" in make_observation({"type": "rad", "augment": False}).describe()


def test_rad_in_the_env_is_seeded_by_reset():
    def run(seed):
        env = crop_marl.parallel_env("Maze9", observation="rad")
        out = [env.reset(seed=seed)[0]["agent_0"]]
        for a in (1, 1, 0, 0, 3, 2):
            out.append(env.step({"agent_0": a})[0]["agent_0"])
        return out

    a, b, c = run(0), run(0), run(1)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    space = crop_marl.parallel_env("Maze9", observation="rad").observation_space("agent_0")
    assert all(space.contains(x) for x in a)
    assert any((x == FILL).any() for x in a)


def test_rad_outside_the_envs_uses_its_own_seed():
    full = crop_marl.parallel_env("Maze7").reset(seed=0)[0]["agent_0"]
    np.testing.assert_array_equal(Rad(seed=3)(full), Rad(seed=3)(full))
    transform = Rad(seed=3)
    seq = [transform(full) for _ in range(10)]
    assert len({x.tobytes() for x in seq}) > 1  # its generator advances
    fresh = Rad(seed=3)
    assert all(np.array_equal(x, fresh(full)) for x in seq)


def test_no_crop_no_cutout_is_the_identity():
    grid = _index_grid(11)
    out = rad(grid, np.random.default_rng(0), crop=1.0, cutout=(0.0, 0.0))
    np.testing.assert_array_equal(out, grid)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"crop": 1.5}, r"crop must be a share in \(0, 1\] of each side, got 1\.5"),
        ({"crop": 0}, r"crop .* got 0"),
        ({"crop": "big"}, r"crop .* got 'big'"),
        ({"cutout": (0.3, 0.1)}, r"cutout must be \(low, high\) .* got \(0\.3, 0\.1\)"),
        ({"cutout": (-0.1, 0.1)}, r"cutout .* got \(-0\.1, 0\.1\)"),
        ({"cutout": (0.1, 1.0)}, r"cutout .* got \(0\.1, 1\.0\)"),
        ({"cutout": (0.1,)}, r"cutout .* got \(0\.1,\)"),
        ({"augment": "yes"}, r"augment must be True or False, got 'yes'"),
    ],
)
def test_bad_rad_parameters(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        Rad(**kwargs)


@pytest.mark.parametrize("shape", [(7, 7), (11, 11), (7, 11), (3, 3)])
@pytest.mark.parametrize(
    ("crop", "cutout"), [(0.84, (0.04, 0.24)), (0.5, (0.0, 0.6)), (1.0, (0, 0))]
)
def test_augment_batch_is_each_grids_augmentation(shape, crop, cutout):
    """augment_batch gives, bit for bit, what one _augment per grid gives from the same
    generators, and leaves each generator where those calls leave it."""
    from crop_marl.gridworld.augment import _augment, augment_batch

    plan = Rad(crop=crop, cutout=cutout).plan(shape)
    grids = np.stack(
        [np.random.default_rng(k).integers(0, 5, size=shape, dtype=np.int8) for k in range(40)]
    )
    mine = [np.random.default_rng(100 + k) for k in range(40)]
    theirs = [np.random.default_rng(100 + k) for k in range(40)]
    for _ in range(5):
        out = augment_batch(grids, mine, plan)
        expected = np.stack([_augment(g, rng, plan) for g, rng in zip(grids, theirs, strict=True)])
        assert out.dtype == expected.dtype and np.array_equal(out, expected)
    assert [r.random() for r in mine] == [r.random() for r in theirs]
