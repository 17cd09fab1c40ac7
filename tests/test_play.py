"""Seeing and playing the envs: render_mode="human" and ``crop-marl play`` (pygame, the ``human``
extra), run on SDL's dummy video driver, with key events fed into pygame's queue."""

from __future__ import annotations

import io

import gymnasium
import numpy as np
import pytest

import crop_marl
from crop_marl.cli import main
from crop_marl.gridworld import render
from crop_marl.gridworld.play import KeyboardGame, play

pygame = pytest.importorskip("pygame", reason="the human extra (pygame) is not installed")


@pytest.fixture(autouse=True)
def _dummy_display(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    yield
    pygame.display.quit()


def _keys(*names: str) -> None:
    """Queue key presses (pygame's key names) for the next event reads."""
    pygame.display.init()
    for name in names:
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.key.key_code(name)))


def test_human_render_mode_draws_every_step_in_a_window():
    env = crop_marl.parallel_env("HoleyGrid_2a", render_mode="human")
    env.metadata = {**env.metadata, "render_fps": 0}  # no waiting between frames in a test
    env.reset(seed=0)
    screen = pygame.display.get_surface()
    assert screen.get_size() == (9 * 48, 7 * 48)
    before = pygame.surfarray.array3d(screen).copy()
    assert env.step({"agent_0": 2, "agent_1": 1})[0] and env.render() is None
    after = pygame.surfarray.array3d(pygame.display.get_surface())
    assert not np.array_equal(before, after)  # the agents moved on screen
    # what the window shows is the rgb_array picture (surfarray is (width, height, 3))
    expected = render.rgb_array(env.core.world, 48)
    np.testing.assert_array_equal(after.swapaxes(0, 1), expected)
    env.close()
    assert pygame.display.get_surface() is None


def test_gymnasium_human_render_mode():
    env = gymnasium.make("crop_marl/Maze7-v0", render_mode="human")
    env.unwrapped.metadata = {**env.unwrapped.metadata, "render_fps": 0}
    env.reset(seed=0)
    env.step(1)
    assert pygame.display.get_surface().get_size() == (7 * 48, 7 * 48)
    env.close()


def test_keyboard_game_one_agent_walks_into_the_hole():
    out = io.StringIO()
    game = KeyboardGame(crop_marl.parallel_env("HoleyGrid"), out=out)
    assert game.turn == "agent_0"
    game.press("right")
    game.press("d")  # WASD too: right again, into the hole at (1, 3)
    assert game.over and game.turn is None
    assert game.episode_returns == [{"agent_0": -52.0}]
    game.press("left")  # ignored once over
    assert game.env.core.world.t == 2
    game.press("r")
    assert not game.over and game.env.core.world.t == 0
    assert "episode 1 over: agent_0 -52" in out.getvalue()


def test_keyboard_game_several_agents_choose_in_turn():
    game = KeyboardGame(crop_marl.parallel_env("HoleyGrid_2a"), out=io.StringIO())
    world = game.env.core.world
    assert game.turn == "agent_0"
    game.press("down")
    assert game.turn == "agent_1" and world.t == 0  # nothing moves until both have chosen
    game.press("right")
    assert world.t == 1 and game.turn == "agent_0"
    assert world.positions == [(2, 1), (2, 2)]
    game.press("q")
    assert not game.running


def test_keyboard_game_frames_the_agent_whose_turn_it_is():
    game = KeyboardGame(crop_marl.parallel_env("HoleyGrid_2a"), out=io.StringIO())
    first = game.frame(tile=48)
    assert tuple(first[1 * 48 + 1, 1 * 48 + 1]) == (250, 200, 30)  # agent_0 at (1, 1)
    game.press("up")
    second = game.frame(tile=48)
    assert tuple(second[2 * 48 + 1, 1 * 48 + 1]) == (250, 200, 30)  # agent_1 at (2, 1)
    assert tuple(second[1 * 48 + 1, 1 * 48 + 1]) != (250, 200, 30)


def test_play_reads_key_events_from_pygame():
    out = io.StringIO()
    _keys("right", "right", "r", "down", "escape")
    returns = play(crop_marl.parallel_env("HoleyGrid"), seed=0, out=out)
    # into the hole; r starts the next episode, which escape leaves unfinished after one step
    assert returns == [{"agent_0": -52.0}]
    assert "step 1: agent_0 -1" in out.getvalue()


def test_play_ends_when_the_window_is_closed():
    pygame.display.init()
    pygame.event.post(pygame.event.Event(pygame.QUIT))
    assert play(crop_marl.parallel_env("HoleyGrid_2a"), out=io.StringIO()) == []


def test_play_command(capsys: pytest.CaptureFixture[str]):
    _keys("left", "down", "q")
    assert main(["play", "HoleyGrid_2a", "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert "step 1: agent_0 -1, agent_1 -1" in printed and "played 0 episodes" in printed
