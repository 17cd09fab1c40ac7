"""A pygame window for ``render_mode="human"`` and ``crop-marl play`` (the ``human`` extra).

pygame is imported when the first window opens, never with the package. With
``SDL_VIDEODRIVER=dummy`` it draws off-screen, which is how the tests run it.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

HUMAN_EXTRA = "pip install 'crop-marl[human]'"


def import_pygame() -> Any:
    """pygame, or ModuleNotFoundError naming the extra that brings it."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # no greeting on stdout
    try:
        import pygame
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"render_mode='human' and crop-marl play need pygame: {HUMAN_EXTRA}", name="pygame"
        ) from err
    return pygame


class Window:
    """Shows RGB frames in one window, at most ``fps`` frames a second (0: as fast as asked).

    Args:
        title: the window's caption.
        fps: frame rate of :meth:`show`; ``crop-marl play`` waits for keys instead (0).
    """

    def __init__(self, title: str, fps: float = 0):
        self.pygame = pygame = import_pygame()
        pygame.display.init()
        self.title = title
        self.fps = fps
        self.clock = pygame.time.Clock()
        self.screen: Any = None

    def show(self, frame: NDArray[np.uint8], caption: str | None = None) -> None:
        """Draw one (height, width, 3) uint8 frame, resizing the window to it."""
        pygame = self.pygame
        height, width, _ = frame.shape
        if self.screen is None or self.screen.get_size() != (width, height):
            self.screen = pygame.display.set_mode((width, height))
        pygame.display.set_caption(caption or self.title)
        # pygame's surfaces are (width, height): the frame's axes swapped
        pygame.surfarray.blit_array(self.screen, np.ascontiguousarray(frame.swapaxes(0, 1)))
        pygame.event.pump()  # keeps the window responsive between frames
        pygame.display.flip()
        if self.fps:
            self.clock.tick(self.fps)

    def close(self) -> None:
        self.pygame.display.quit()
        self.screen = None
