"""The base of every observation type (:class:`ObservationType`) and what all of them share: the
observation dtype and finding the observing agent. Below :mod:`.crop` and :mod:`.augment`, which
define the types, and :mod:`.observations`, which names and builds them."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium.spaces import Box
from numpy.typing import NDArray

from .grid import AGENT

OBS_DTYPE = np.int8
Pos = tuple[int, int]


def locate_agent(full_obs: NDArray[Any]) -> Pos:
    """(row, col) of the observing agent (code 2).

    Raises:
        ValueError: no cell holds the agent code.
    """
    flat = int(np.argmax(full_obs == AGENT))
    if full_obs.flat[flat] != AGENT:
        raise ValueError(f"no agent (code {AGENT}) in the observation of shape {full_obs.shape}")
    return divmod(flat, full_obs.shape[1])


class ObservationType:
    """An observation function with its space; see the module docstring for the three faces."""

    name: ClassVar[str]
    params: ClassVar[dict[str, str]]
    """Parameter name → what it takes, for error messages and ``--help``."""
    size_independent: ClassVar[bool] = True
    stochastic: ClassVar[bool] = False

    def space(self, full: Box, agent: Any = None) -> Box:
        raise NotImplementedError

    def observe(self, full_obs: NDArray[Any], pos: Pos, rng: np.random.Generator | None) -> NDArray:
        raise NotImplementedError

    def for_env(self, features: frozenset[int]) -> ObservationType:
        """This type with its env-dependent defaults (from the codes the env can hold) filled in."""
        return self

    def __call__(self, full_obs: NDArray[Any], space: Box | None = None, agent: Any = None):
        return self.observe(full_obs, locate_agent(full_obs), None)

    def describe(self) -> str:
        return self.name
