"""CROP: the agent-centric observation functions of the paper, and Full Observation.

Each type is a pure function of one agent's *full observation* — the (rows, cols) grid of cell
codes in which the observing agent is AGENT (2) and any other agent OTHER (5):

======== =========================================================== ===================
type     output                                                      shape
======== =========================================================== ===================
full     the grid unchanged                                          (rows, cols)
radius   the (2ρ+1)-window centred on the agent, padded with Wall     (2ρr+1, 2ρc+1)
action   the codes of the cells the moves μ lead to                  (len(μ),)
object   offsets to the η nearest cells of each type in O, per type  (len(O)·η, 2)
======== =========================================================== ===================

Every type is a small frozen object with three faces:

- ``obs_type(full_obs)`` — the pure function, which finds the agent by its code. It also takes
  ``(obs, space)`` and ``(obs, space, agent)``, so an instance is a ready transform for supersuit's
  ``observation_lambda_v0`` on anyone's PettingZoo or Gymnasium env::

      crop = Radius(2)
      env = supersuit.observation_lambda_v0(env, crop, crop.space)

- ``obs_type.space(full_space)`` — the matching ``Box`` (exact low, high, dtype and shape).
- ``obs_type.observe(full_obs, pos, rng)`` — the same function given the agent's cell, which the
  project's envs know; this skips the search.

The module-level functions (:func:`radius`, :func:`action`, :func:`object_offsets`) are the plain
functional forms. The base class is :mod:`crop_marl.gridworld.observation_type`'s, RAD lives in
:mod:`crop_marl.gridworld.augment`, and :mod:`crop_marl.gridworld.observations` builds any type
(compositions too) from a name, a dict of parameters or a list.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np
from gymnasium.spaces import Box
from numpy.typing import NDArray

from .grid import (
    AGENT,
    CODE_NAMES,
    CODES_BY_NAME,
    FIELD,
    GOAL,
    HOLE,
    MAX_CODE,
    MAX_SIDE,
    MOVES,
    WALL,
)
from .legacy_argsort import legacy_argsort
from .observation_type import OBS_DTYPE, ObservationType, Pos, locate_agent

HOLEY_OBJECTS: tuple[int, ...] = (WALL, FIELD, GOAL, HOLE)
OFFSET_BOUND = MAX_SIDE - 1
MAX_RHO = MAX_SIDE - 1
"""Largest Radius ρ: a (2ρ+1)-window then covers the largest layout from any of its cells."""
MAX_ETA = MAX_SIDE * MAX_SIDE
"""Largest Object η: the cells of the largest layout (more only repeats the farthest)."""
MAX_MOVES = (2 * MAX_SIDE - 1) ** 2
"""Most Action moves: every offset that can land inside the largest layout."""


def full_space(shape: tuple[int, int]) -> Box:
    """The Box of a full observation of a (rows, cols) grid: every cell code, agents included.

    The bounds hold all codes whether or not the env has other agents, so a Full policy trained
    with one agent still loads on a multi-agent env of the same size.
    """
    return Box(0, MAX_CODE, shape=shape, dtype=OBS_DTYPE)


def radius(full_obs: NDArray[Any], rho: Pos = (2, 2), pos: Pos | None = None) -> NDArray[np.int8]:
    """The (2ρr+1, 2ρc+1) window centred on the agent; cells beyond the grid are Wall."""
    r, c = locate_agent(full_obs) if pos is None else pos
    pr, pc = rho
    rows, cols = full_obs.shape
    out = np.zeros((2 * pr + 1, 2 * pc + 1), dtype=OBS_DTYPE)  # zeros are Wall
    r0, r1, c0, c1 = max(r - pr, 0), min(r + pr + 1, rows), max(c - pc, 0), min(c + pc + 1, cols)
    out[r0 - r + pr : r1 - r + pr, c0 - c + pc : c1 - c + pc] = full_obs[r0:r1, c0:c1]
    return out


def action(
    full_obs: NDArray[Any], moves: Sequence[Pos] = MOVES, pos: Pos | None = None
) -> NDArray[np.int8]:
    """(len(moves),) the codes of the cells each move leads to; beyond the grid is Wall."""
    r, c = locate_agent(full_obs) if pos is None else pos
    rows, cols = full_obs.shape
    return np.array(
        [
            full_obs[r + dr, c + dc] if 0 <= r + dr < rows and 0 <= c + dc < cols else WALL
            for dr, dc in moves
        ],
        dtype=OBS_DTYPE,
    )


TIE_RULES = ("reading", "reverse", "authors", "numpy")
"""How Object orders cells at equal distance:

- ``reading``: row by row (the default); ``reverse``: the other way round;
- ``authors``: the paper code's order — each type's cells listed in reading order and sorted by
  squared distance with numpy ≤ 1.24's unstable argsort (:mod:`.legacy_argsort`), the same on
  every machine;
- ``numpy``: the *installed* numpy's default argsort over all cells in reading order, which since
  numpy 1.25 depends on the CPU; kept for the runs made with it.
"""


@lru_cache(maxsize=1024)  # one entry per (shape, cell, rule): ~100 KB each at 101x101
def _nearest_first(
    shape: tuple[int, int], pos: Pos, ties: str = "reading"
) -> tuple[NDArray[np.intp], NDArray[np.int8]]:
    """Every cell ordered nearest first from ``pos`` (Euclidean, ties by ``ties``).

    Returns:
        order: (rows·cols,) flat cell indices; offsets: (rows·cols, 2) their (row, col) − pos.
    """
    rows, cols = np.divmod(np.arange(shape[0] * shape[1]), shape[1])
    distance = (rows - pos[0]) ** 2 + (cols - pos[1]) ** 2
    if ties == "reverse":
        order = len(distance) - 1 - np.argsort(distance[::-1], kind="stable")
    elif ties == "numpy":
        order = np.argsort(distance)
    else:
        order = np.argsort(distance, kind="stable")
    offsets = np.stack([rows[order] - pos[0], cols[order] - pos[1]], axis=1).astype(OBS_DTYPE)
    order.setflags(write=False)
    offsets.setflags(write=False)
    return order, offsets


# one entry per state seen (Mazes11: ~100 layouts x 48 cells), about 0.5 KB each at 11x11 and
# 10 KB at the largest 101x101 layout: at most 4 MB and 80 MB
@lru_cache(maxsize=1 << 13)
def _authors_offsets(
    canvas: bytes, shape: tuple[int, int], pos: Pos, objects: tuple[int, ...], eta: int
) -> NDArray[np.int8]:
    """Object's offsets as the paper's code computes them (``ties="authors"``), for one state: a
    type with fewer than η cells has its list repeated η times before the sort, as there."""
    grid = np.frombuffer(canvas, dtype=OBS_DTYPE).reshape(shape)
    out = np.zeros((len(objects) * eta, 2), dtype=OBS_DTYPE)
    for k, code in enumerate(objects):
        cells = np.argwhere(grid == code)  # reading order, as the paper code's np.where
        if len(cells):
            if len(cells) < eta:
                cells = np.concatenate([cells] * eta)
            offsets = cells - np.asarray(pos)
            nearest = legacy_argsort((offsets**2).sum(axis=1).tolist())[:eta]
            out[k * eta : (k + 1) * eta] = offsets[nearest]
    out.setflags(write=False)
    return out


@lru_cache(maxsize=256)
def _needles(objects: tuple[Any, ...]) -> tuple[bytes, ...] | None:
    """Each type as the byte it is in a one-byte-per-cell array, when all are in 0..127."""
    if all(isinstance(t, (int, np.integer)) and 0 <= t < 128 for t in objects):
        return tuple(bytes([int(t)]) for t in objects)
    return None


def object_offsets(
    full_obs: NDArray[Any],
    objects: Sequence[int] = HOLEY_OBJECTS,
    eta: int = 1,
    pos: Pos | None = None,
    ties: str = "reading",
) -> NDArray[np.int8]:
    """(len(objects)·η, 2) offsets ``cell − agent`` to the η nearest cells of each type.

    Types come in the order given, each with its η cells nearest first (Euclidean distance, ties
    by ``ties``, one of :data:`TIE_RULES`). With fewer than η cells of a type its nearest ones
    repeat (``authors``: as the paper's code, which sorts the list repeated η times); with none at
    all its rows are (0, 0).
    """
    pos = locate_agent(full_obs) if pos is None else pos
    if ties == "authors":
        key = (full_obs.astype(OBS_DTYPE, copy=False).tobytes(), full_obs.shape, pos)
        return _authors_offsets(*key, tuple(objects), eta).copy()
    order, offsets = _nearest_first(full_obs.shape, pos, ties)
    codes = full_obs.ravel()[order]
    needles = _needles(tuple(objects)) if eta == 1 and codes.dtype.itemsize == 1 else None
    if needles is not None:
        # bytes.find over the codes in nearest-first order: faster than a (types, cells) mask
        # (bench key obs_us.object)
        text = codes.tobytes()
        first = [text.find(needle) for needle in needles]
        out = offsets[first]  # a -1 (type absent) picks the last row: zeroed below
        for k, at in enumerate(first):
            if at < 0:
                out[k] = 0
        return out
    types = np.asarray(objects)
    hits = codes[None, :] == types[:, None]  # (types, cells), cells nearest first
    if eta == 1:
        first = hits.argmax(axis=1)
        found = hits[np.arange(len(types)), first]
        return offsets[first] * found[:, None].astype(OBS_DTYPE)
    out = np.zeros((len(types) * eta, 2), dtype=OBS_DTYPE)
    for k in range(len(types)):
        idx = np.flatnonzero(hits[k])[:eta]
        if len(idx):
            out[k * eta : (k + 1) * eta] = offsets[np.resize(idx, eta)]
    return out


@dataclass(frozen=True)
class Full(ObservationType):
    """Full Observation (FO): the grid itself, (rows, cols)."""

    name: ClassVar[str] = "full"
    params: ClassVar[dict[str, str]] = {}
    size_independent: ClassVar[bool] = False

    def space(self, full: Box, agent: Any = None) -> Box:
        return full

    def observe(self, full_obs, pos, rng):
        return full_obs.copy()

    def __call__(self, full_obs, space=None, agent=None):
        return np.array(full_obs, dtype=OBS_DTYPE)


def _pair(name: str, value: Any, high: int) -> Pos:
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = (value, value)
    if (
        not isinstance(value, (tuple, list))
        or len(value) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
        or min(value) < 0
    ):
        raise ValueError(f"{name} must be an integer >= 0 or a pair of them, got {value!r}")
    if max(value) > high:
        raise ValueError(
            f"{name} must be at most {high} (that already covers the largest layout, "
            f"{MAX_SIDE}x{MAX_SIDE}), got {value!r}"
        )
    return int(value[0]), int(value[1])


@dataclass(frozen=True)
class Radius(ObservationType):
    """Radius CROP: the (2ρ+1)-window around the agent, padded with Wall (paper: ρ=(2,2))."""

    rho: Pos = (2, 2)
    name: ClassVar[str] = "radius"
    params: ClassVar[dict[str, str]] = {"rho": f"int in [0, {MAX_RHO}] or (rows, cols), default 2"}

    def __post_init__(self) -> None:
        object.__setattr__(self, "rho", _pair("rho", self.rho, MAX_RHO))

    def space(self, full: Box, agent: Any = None) -> Box:
        return Box(0, MAX_CODE, shape=(2 * self.rho[0] + 1, 2 * self.rho[1] + 1), dtype=OBS_DTYPE)

    def observe(self, full_obs, pos, rng):
        return radius(full_obs, self.rho, pos)

    def describe(self) -> str:
        return f"radius(rho={self.rho[0]},{self.rho[1]})"


@dataclass(frozen=True)
class Action(ObservationType):
    """Action CROP: the codes of the cells the moves μ lead to (paper: the four moves)."""

    moves: tuple[Pos, ...] = MOVES
    name: ClassVar[str] = "action"
    params: ClassVar[dict[str, str]] = {"moves": "list of (drow, dcol) pairs, default the 4 moves"}

    def __post_init__(self) -> None:
        moves = self.moves
        ok = isinstance(moves, (list, tuple)) and len(moves) > 0
        if ok:
            try:
                moves = tuple(_pair_signed(m) for m in moves)
            except ValueError:
                ok = False
        if not ok:
            raise ValueError(f"moves must be a non-empty list of (drow, dcol) pairs, got {moves!r}")
        if len(moves) > MAX_MOVES or max(max(abs(d) for d in m) for m in moves) > OFFSET_BOUND:
            raise ValueError(
                f"moves must be at most {MAX_MOVES:,} pairs with |drow|, |dcol| <= {OFFSET_BOUND}"
                f" (what can land inside the largest layout), got {len(moves):,} pairs"
            )
        object.__setattr__(self, "moves", moves)

    def space(self, full: Box, agent: Any = None) -> Box:
        return Box(0, MAX_CODE, shape=(len(self.moves),), dtype=OBS_DTYPE)

    def observe(self, full_obs, pos, rng):
        return action(full_obs, self.moves, pos)


def _pair_signed(value: Any) -> Pos:
    if (
        isinstance(value, (tuple, list))
        and len(value) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    ):
        return int(value[0]), int(value[1])
    raise ValueError(f"not a (drow, dcol) pair: {value!r}")


def _object_code(value: Any) -> int:
    code = CODES_BY_NAME.get(value) if isinstance(value, str) else value
    allowed = [n for c, n in CODE_NAMES.items() if c != AGENT]
    if not isinstance(code, (int, np.integer)) or code not in CODE_NAMES or code == AGENT:
        raise ValueError(f"object type {value!r} is not one of {allowed} (or their codes)")
    return int(code)


@dataclass(frozen=True)
class Object(ObservationType):
    """Object CROP: offsets to the η nearest cells of each object type in O.

    ``objects=None`` means every feature the env can hold except the observing agent, filled in
    by :meth:`for_env` (holey grids: Wall, Field, Goal, Hole; mazes: Wall, Field, Goal; several
    agents add Other). Used on its own, unbound, it takes the holey default.
    """

    eta: int = 1
    objects: tuple[int, ...] | None = None
    ties: str = "reading"
    name: ClassVar[str] = "object"
    params: ClassVar[dict[str, str]] = {
        "eta": f"int in [1, {MAX_ETA}], default 1",
        "objects": "list of wall/field/goal/hole/other, default: all the env holds",
        "ties": f"order of equally near cells, one of {'/'.join(TIE_RULES)}, default reading",
    }

    def __post_init__(self) -> None:
        if (
            not isinstance(self.eta, (int, np.integer))
            or isinstance(self.eta, bool)
            or self.eta < 1
        ):
            raise ValueError(f"eta must be an integer >= 1, got {self.eta!r}")
        if self.eta > MAX_ETA:
            raise ValueError(
                f"eta must be at most {MAX_ETA} (the cells of the largest layout, "
                f"{MAX_SIDE}x{MAX_SIDE}), got {self.eta!r}"
            )
        if self.ties not in TIE_RULES:
            raise ValueError(f"ties must be one of {TIE_RULES}, got {self.ties!r}")
        if self.objects is not None:
            if isinstance(self.objects, str) or not self.objects:
                raise ValueError(f"objects must be a non-empty list of types, got {self.objects!r}")
            codes = tuple(_object_code(o) for o in self.objects)
            if len(set(codes)) != len(codes):
                raise ValueError(f"objects lists a type twice: {self.objects!r}")
            object.__setattr__(self, "objects", codes)

    @property
    def types(self) -> tuple[int, ...]:
        return HOLEY_OBJECTS if self.objects is None else self.objects

    def for_env(self, features: frozenset[int]) -> Object:
        if self.objects is not None:
            return self
        return Object(self.eta, tuple(sorted(features - {AGENT})), self.ties)

    def space(self, full: Box, agent: Any = None) -> Box:
        shape = (len(self.types) * self.eta, 2)
        return Box(-OFFSET_BOUND, OFFSET_BOUND, shape=shape, dtype=OBS_DTYPE)

    def observe(self, full_obs, pos, rng):
        return object_offsets(full_obs, self.types, self.eta, pos, self.ties)

    def describe(self) -> str:
        names = "/".join(CODE_NAMES[c] for c in self.types)
        ties = "" if self.ties == "reading" else f",ties={self.ties}"
        return f"object(eta={self.eta},objects={names}{ties})"
