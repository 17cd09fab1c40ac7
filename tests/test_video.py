"""Videos of evaluation episodes: the recorder, GIF and MP4 files, `crop-marl evaluate --video`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from crop_marl.cli import main
from crop_marl.gridworld.engine import GridWorld
from crop_marl.gridworld.registry import get_spec
from crop_marl.gridworld.render import AGENT_COLOURS, ID_COLOUR, TILE, frame
from crop_marl.rl.evaluate import run_episodes
from crop_marl.rl.video import HOLD_FRAMES, EpisodeRecorder, check_video_path, write_video


def random_policy(seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda obs, deterministic: rng.integers(4, size=len(obs))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny finished Radius run (any size and agent count can be evaluated with it)."""
    out = tmp_path_factory.mktemp("run") / "radius"
    argv = ["train", "--observation", "radius", "--steps", "64", "--eval-every", "64"]
    argv += ["--n-envs", "1", "--hyperparams", '{"n_steps": 64}', "--eval-env", "HoleyGrid"]
    assert main([*argv, "--out", str(out), "--exact-out", "--no-progress"]) == 0
    return out


def test_recorder_keeps_every_state_of_the_first_episodes():
    recorder = EpisodeRecorder(2)
    result = run_episodes(
        random_policy(), {"env": "HoleyGrid_2a"}, 5, False, seed=3, record=recorder
    )
    assert sorted(recorder.states) == [0, 1]
    for e in (0, 1):
        # one state after the reset and one after each step
        assert len(recorder.states[e]) == result.lengths[e] + 1
        base, positions, alive = recorder.states[e][0]
        assert positions == ((1, 1), (2, 1)) and alive == (True, True)
    assert recorder.n_frames == sum(result.lengths[:2] + 1) + 2 * HOLD_FRAMES
    frames = list(recorder.frames())
    assert len(frames) == recorder.n_frames and frames[0].shape == (7 * TILE, 9 * TILE, 3)


def test_recording_changes_no_episode():
    options = {"env": "Mazes7", "observation": "radius"}
    plain = run_episodes(random_policy(), options, 6, False, seed=0)
    recorded = run_episodes(random_policy(), options, 6, False, seed=0, record=EpisodeRecorder(6))
    np.testing.assert_array_equal(plain.returns, recorded.returns)
    np.testing.assert_array_equal(plain.lengths, recorded.lengths)


def test_frames_draw_each_agents_index():
    world = GridWorld(2, 100)
    layout = get_spec("HoleyGrid_2a").layouts[0]
    world.reset(layout, layout.starts)
    img = frame(world.base, world.positions, world.alive)
    for i, (r, c) in enumerate(world.positions):
        cell = img[r * TILE : (r + 1) * TILE, c * TILE : (c + 1) * TILE].reshape(-1, 3)
        colours = {tuple(p) for p in cell}
        assert tuple(AGENT_COLOURS[i]) in colours and ID_COLOUR in colours
    # the digits differ: agent_0's square is not agent_1's recoloured
    (r0, c0), (r1, c1) = world.positions
    lit0 = (img[r0 * TILE : (r0 + 1) * TILE, c0 * TILE : (c0 + 1) * TILE] == ID_COLOUR).all(-1)
    lit1 = (img[r1 * TILE : (r1 + 1) * TILE, c1 * TILE : (c1 + 1) * TILE] == ID_COLOUR).all(-1)
    assert not np.array_equal(lit0, lit1)
    alone = frame(world.base, world.positions[:1], world.alive[:1])
    assert ID_COLOUR not in {tuple(p) for p in alone.reshape(-1, 3)}  # one agent: no index


def test_gif_holds_the_frames(tmp_path: Path):
    frames = [np.full((24, 48, 3), v, dtype=np.uint8) for v in (0, 120, 255)]
    path = write_video(frames, tmp_path / "a" / "x.gif", fps=4)
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.size == (48, 24)
        assert gif.info["duration"] == 250
        gif.seek(2)
        assert gif.convert("RGB").getpixel((0, 0)) == (255, 255, 255)


def test_mp4_is_written_when_the_encoder_is_there(tmp_path: Path):
    pytest.importorskip("imageio_ffmpeg", reason="the video extra is not installed")
    frames = [np.full((72, 96, 3), 40 * k, dtype=np.uint8) for k in range(6)]
    path = write_video(frames, tmp_path / "x.mp4", fps=4)
    data = path.read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 500


def test_bad_video_names_and_empty_videos(tmp_path: Path):
    with pytest.raises(ValueError, match=r"'x.avi': the file name must end in .gif or .mp4"):
        check_video_path("x.avi")
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "x.gif")
    with pytest.raises(ValueError, match=">= 1"):
        EpisodeRecorder(0)


def test_evaluate_writes_a_gif_of_the_episodes(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    video = tmp_path / "two.gif"
    argv = ["evaluate", str(run_dir), "--env", "HoleyGrid:n_agents=2", "--video", str(video)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert f"wrote {video} (1 episode," in out
    with Image.open(video) as gif:
        n = gif.n_frames
        assert gif.size == (9 * TILE, 7 * TILE) and n >= 1 + HOLD_FRAMES
        gif.seek(0)
        first = np.asarray(gif.convert("RGB"))
    # both agents on the first frame, in their colours, with their indices
    for i, (r, c) in enumerate([(1, 1), (2, 1)]):
        cell = first[r * TILE : (r + 1) * TILE, c * TILE : (c + 1) * TILE].reshape(-1, 3)
        assert tuple(AGENT_COLOURS[i]) in {tuple(p) for p in cell}


def test_evaluate_several_envs_writes_one_video_each(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    video = tmp_path / "v.gif"
    argv = ["evaluate", str(run_dir), "--env", "Maze7", "--env", "HoleyGrid:n_agents=2"]
    argv += ["--episodes", "4", "--video", str(video), "--video-episodes", "2"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "v-Maze7.gif").is_file() and (
        tmp_path / "v-HoleyGrid_n_agents_2.gif"
    ).is_file()
    assert "(2 episodes," in out  # Maze7: the first 2 of the 4 episodes


def test_evaluate_writes_an_mp4(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    pytest.importorskip("imageio_ffmpeg", reason="the video extra is not installed")
    video = tmp_path / "x.mp4"
    assert main(["evaluate", str(run_dir), "--env", "HoleyGrid", "--video", str(video)]) == 0
    assert video.read_bytes()[4:8] == b"ftyp"


def test_evaluate_refuses_another_video_format(run_dir: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["evaluate", str(run_dir), "--env", "HoleyGrid", "--video", "x.webm"]) == 2
    assert "must end in .gif or .mp4" in capsys.readouterr().err
