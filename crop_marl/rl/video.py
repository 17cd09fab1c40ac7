"""Videos of evaluation episodes: ``crop-marl evaluate RUN --env NAME --video out.gif``.

An :class:`EpisodeRecorder` is handed to the evaluation (``run_episodes(..., record=...)``) and
keeps, for the first few episodes, the state after each reset and step: the layout and where each
agent stands (a few bytes a step, not pictures). :func:`write_video` then draws the frames one by
one with :func:`crop_marl.gridworld.render.frame` — every agent in its colour, its index drawn
when there are several — and writes a GIF (Pillow, which the ``train`` extra brings with matplotlib)
or an MP4 (imageio with its ffmpeg binary: the ``video`` extra).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..gridworld.engine import GridWorld
from ..gridworld.render import TILE, frame

VIDEO_FORMATS = (".gif", ".mp4")
VIDEO_EXTRA = "pip install 'crop-marl[video]'"
HOLD_FRAMES = 2
"""Frames the last state of an episode stays on screen before the next episode starts."""


class EpisodeRecorder:
    """Keeps the states of evaluation episodes ``0 … episodes − 1`` for a video.

    Args:
        episodes: how many episodes to keep (the first ones by index).
    """

    def __init__(self, episodes: int):
        if episodes < 1:
            raise ValueError(f"episodes to record must be >= 1, got {episodes!r}")
        self.episodes = episodes
        self.states: dict[int, list[tuple[NDArray[np.int8], tuple, tuple]]] = {}

    def __call__(self, episode: int, world: GridWorld) -> None:
        if episode < self.episodes:
            # copies: the world updates its lists in place; the layout's grid is read-only
            state = (world.base, tuple(world.positions), tuple(world.alive))
            self.states.setdefault(episode, []).append(state)

    @property
    def n_frames(self) -> int:
        """Frames of the video: every kept state, plus the held last one of each episode."""
        return sum(len(s) + HOLD_FRAMES for s in self.states.values())

    def frames(self, tile: int = TILE) -> Iterator[NDArray[np.uint8]]:
        """(rows·tile, cols·tile, 3) uint8 frames, episode after episode."""
        for e in sorted(self.states):
            states = self.states[e]
            for base, positions, alive in states:
                yield frame(base, positions, alive, tile)
            last = frame(*states[-1], tile)
            for _ in range(HOLD_FRAMES):
                yield last


def check_video_path(path: str | Path) -> Path:
    """``path`` when it ends in .gif or .mp4.

    Raises:
        ValueError: another suffix.
    """
    path = Path(path)
    if path.suffix.lower() not in VIDEO_FORMATS:
        raise ValueError(
            f"video {str(path)!r}: the file name must end in {' or '.join(VIDEO_FORMATS)}"
        )
    return path


def write_video(frames: Iterable[NDArray[np.uint8]], path: str | Path, fps: float = 4) -> Path:
    """Write RGB frames as a GIF or an MP4 (by the suffix), creating the folder.

    Raises:
        ValueError: another suffix, or no frames.
        ModuleNotFoundError: Pillow (GIF) or imageio-ffmpeg (MP4) is missing; the message names
            the extra that brings it.
    """
    path = check_video_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        return _write_gif(frames, path, fps)
    return _write_mp4(frames, path, fps)


def _write_gif(frames: Iterable[NDArray[np.uint8]], path: Path, fps: float) -> Path:
    try:
        from PIL import Image
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"GIF videos need Pillow: pip install 'crop-marl[train]' (or {VIDEO_EXTRA})",
            name="PIL",
        ) from err
    # A palette image a frame: the pictures hold a few dozen colours, so nothing is lost.
    images = [Image.fromarray(f).quantize(colors=64, dither=Image.Dither.NONE) for f in frames]
    if not images:
        raise ValueError(f"no frames to write to {path}")
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0
    )
    return path


def _write_mp4(frames: Iterable[NDArray[np.uint8]], path: Path, fps: float) -> Path:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the encoder imageio's ffmpeg plugin runs)
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"MP4 videos need imageio-ffmpeg: {VIDEO_EXTRA}", name=err.name
        ) from err
    count = 0
    # frames are 24·cells pixels a side, so a macro block of 8 never resizes them
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=8) as writer:
        for f in frames:
            writer.append_data(f)
            count += 1
    if count == 0:
        path.unlink(missing_ok=True)
        raise ValueError(f"no frames to write to {path}")
    return path
