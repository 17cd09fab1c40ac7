"""Keyboard play: ``crop-marl play ENV`` (the ``human`` extra, pygame).

Arrow keys or W A S D choose a move. With several agents they choose in turn, agent_0 first — the
one whose turn it is has a yellow frame — and the env steps once every agent still on the grid
has chosen, as its moves are simultaneous. ``r`` starts a new episode, ``q`` or Escape ends.

The rules of play are :class:`KeyboardGame`, which knows nothing of pygame (tested by pressing
keys on it); :func:`play` only turns pygame's key events into its key names and shows its frames.
"""

from __future__ import annotations

import sys
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from .parallel_env import HUMAN_TILE, GridParallelEnv
from .render import rgb_array

KEYS = {"up": 0, "w": 0, "right": 1, "d": 1, "down": 2, "s": 2, "left": 3, "a": 3}
"""Key names (pygame's) → actions: 0 Up, 1 Right, 2 Down, 3 Left."""
QUIT_KEYS = ("q", "escape")
RESET_KEYS = ("r",)
TURN_COLOUR = (250, 200, 30)


class KeyboardGame:
    """One env played from the keyboard: whose turn it is, the moves chosen, the returns.

    Args:
        env: the Parallel env (any render mode; the game draws its own frames).
        seed: the first episode resets with ``seed``, the next with ``seed + 1``, ….
        out: where each step's rewards and each episode's returns are printed (stdout).
    """

    def __init__(self, env: GridParallelEnv, seed: int = 0, out: TextIO | None = None):
        self.env = env
        self.seed = seed
        self.out = out or sys.stdout
        self.episode_returns: list[dict[str, float]] = []
        self.running = True
        self.reset()

    def reset(self) -> None:
        self.env.reset(seed=self.seed + len(self.episode_returns))
        self.returns = dict.fromkeys(self.env.possible_agents, 0.0)
        self.chosen: dict[str, int] = {}
        self.over = False

    @property
    def turn(self) -> str | None:
        """The agent whose move is asked for (None once the episode is over)."""
        waiting = [a for a in self.env.agents if a not in self.chosen]
        return waiting[0] if waiting and not self.over else None

    def press(self, key: str) -> None:
        """Handle one key by its pygame name (``"up"``, ``"a"``, ``"r"``, ``"escape"``, …)."""
        if key in QUIT_KEYS:
            self.running = False
        elif key in RESET_KEYS:
            if not self.over:  # an episode given up still counts as played
                self._finish()
            self.reset()
        elif key in KEYS and self.turn is not None:
            self.chosen[self.turn] = KEYS[key]
            if self.turn is None:  # every agent on the grid has chosen
                self._step()

    def _step(self) -> None:
        actions, self.chosen = self.chosen, {}
        _, rewards, term, trunc, _ = self.env.step(actions)
        for agent, r in rewards.items():
            self.returns[agent] += r
        t = self.env.core.world.t
        moves = ", ".join(f"{a} {r:+g}" for a, r in rewards.items())
        print(f"step {t}: {moves}", file=self.out)
        if not self.env.agents:
            self._finish()

    def _finish(self) -> None:
        self.over = True
        self.episode_returns.append(dict(self.returns))
        returns = ", ".join(f"{a} {r:g}" for a, r in self.returns.items())
        print(
            f"episode {len(self.episode_returns)} over: {returns} (r: again, q: quit)",
            file=self.out,
        )

    def frame(self, tile: int = HUMAN_TILE) -> NDArray[np.uint8]:
        """The grid, the agent whose turn it is framed in yellow."""
        img = rgb_array(self.env.core.world, tile)
        if self.turn is not None:
            r, c = self.env.core.world.positions[self.env.agent_index[self.turn]]
            k = max(2, tile // 12)
            cell = img[r * tile : (r + 1) * tile, c * tile : (c + 1) * tile]
            cell[:k], cell[-k:], cell[:, :k], cell[:, -k:] = (TURN_COLOUR,) * 4
        return img

    def caption(self) -> str:
        name = self.env.core.spec.name
        if self.turn is None:
            return f"{name}: episode over (r: again, q: quit)"
        return f"{name}: {self.turn}'s move (arrows / WASD; r: restart, q: quit)"


def play(env: GridParallelEnv, seed: int = 0, out: TextIO | None = None) -> list[dict[str, float]]:
    """Play ``env`` in a pygame window until ``q``, Escape or the window is closed.

    Returns:
        Each finished episode's return per agent.

    Raises:
        ModuleNotFoundError: pygame is missing (the message names the extra).
    """
    from .window import Window

    window = Window(env.core.spec.name)
    pygame = window.pygame
    game = KeyboardGame(env, seed, out)
    try:
        window.show(game.frame(), game.caption())
        while game.running:
            event = pygame.event.wait()
            if event.type == pygame.QUIT:
                break
            if event.type == pygame.KEYDOWN:
                game.press(pygame.key.name(event.key))
                window.show(game.frame(), game.caption())
    finally:
        window.close()
    return game.episode_returns
