"""The seeding rule of both vector envs (:mod:`crop_marl.rl.vec` and :mod:`crop_marl.rl.fastvec`).

``seed(s)`` is remembered and applied at the next reset, copy ``k`` getting ``s + k``. Without a
seed the first reset still gives each copy its own seed, drawn from OS entropy, because copies
cloned from one env would otherwise share its random state. Later resets without a seed let each
copy go on with its own generator.
"""

from __future__ import annotations

import numpy as np


class ResetSeeds:
    """The seed a vector env's next reset applies.

    Args:
        slots: how many seeds :meth:`seed` reports (SB3's ``VecEnv.seed`` returns a list).
    """

    def __init__(self, slots: int):
        self.slots = slots
        self._next: int | None = None
        self._seeded_once = False

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Remember ``seed`` (None: one from OS entropy) for the next reset; the slots' seeds."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        self._next = int(seed)
        return [self._next + i for i in range(self.slots)]

    def take(self, seed: int | None = None) -> int | None:
        """The base seed of the reset being made (copy k: base + k), or None to go on unseeded.

        Args:
            seed: the reset's own ``seed`` argument, which overrides a remembered one.
        """
        if seed is not None:
            self.seed(seed)
        elif not self._seeded_once and self._next is None:
            self.seed(None)
        base, self._next, self._seeded_once = self._next, None, True
        return base
