"""crop_marl.rl.rundir: names, what a run folder may hold, clearing, reads that name the file."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pytest

from crop_marl.rl.checks import MAX_NAME, check_name, check_path
from crop_marl.rl.rundir import (
    RunDir,
    RunDirError,
    fills_the_disk,
    fs_error_line,
    write_atomic,
)


@pytest.mark.parametrize(
    "name",
    ["Maze11__radius-ppo__s0", "HoleyGrid@4a", "x" * MAX_NAME, "maze 7 (wilson)", "é" * 50],
)
def test_good_names(name: str) -> None:
    assert check_name(name, "run name") == name


@pytest.mark.parametrize(
    "name, why",
    [
        ("", "non-empty string"),
        (None, "non-empty string"),
        (".", "'.' and '..'"),
        ("..", "'.' and '..'"),
        (".x", "starts with '.'"),
        ("a/b", "path separator"),
        ("a\\b", "path separator"),
        ("a\nb", "control character '\\n'"),
        ("a\x00b", "control character '\\x00'"),
        ("x" * (MAX_NAME + 1), f"{MAX_NAME + 1} characters long"),
        ("😀" * 60, "240 bytes"),
    ],
)
def test_bad_names_say_why(name: object, why: str) -> None:
    with pytest.raises(ValueError, match="experiment") as err:
        check_name(name, "experiment")
    assert why in str(err.value)


def test_paths_with_a_nul_byte_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"--out 'a\\x00b' holds a NUL byte"):
        check_path("a\0b", "--out")
    with pytest.raises(ValueError, match="run directory"):
        RunDir("runs/a\0b")


def test_what_a_run_folder_may_hold(tmp_path: Path) -> None:
    run = RunDir(tmp_path / "run")
    (run.path / "tb").mkdir(parents=True)
    for name in RunDir.FILES + (".model.tmp.zip", ".config.json.tmp123", ".done.tmp9"):
        (run.path / name).write_text("x")
    (run.path / "tb" / "events.out.tfevents.1.host.2.0").write_text("")
    assert run.foreign_entries() == []
    (run.path / "notes.md").write_text("mine")
    (run.path / "data").mkdir()
    (run.path / "tb" / "plot.png").write_text("")
    (run.path / ".config.json.tmpX").write_text("")  # not a pid: not ours
    assert run.foreign_entries() == [".config.json.tmpX", "data/", "notes.md", "tb/plot.png"]


def test_clear_removes_only_run_files_and_prepare_refuses_when_others_are_there(
    tmp_path: Path,
) -> None:
    run = RunDir(tmp_path / "run")
    (run.path / "tb").mkdir(parents=True)
    (run.path / "done").write_text("")
    (run.path / "model.zip").write_text("")
    (run.path / "tb" / "events.out.tfevents.1.h.1.0").write_text("")
    (run.path / "tb" / "keep.txt").write_text("")
    with pytest.raises(RunDirError, match=r"refusing to replace .*: it holds tb/keep\.txt"):
        run.prepare()
    assert (run.path / "done").exists()  # nothing was deleted
    run.clear()  # the run's own files go, the foreign one stays
    assert sorted(p.relative_to(run.path).as_posix() for p in run.path.rglob("*")) == [
        "tb",
        "tb/keep.txt",
    ]
    (run.path / "tb" / "keep.txt").unlink()
    run.prepare()
    assert run.path.is_dir() and not any(run.path.iterdir())


def test_prepare_a_path_that_is_a_file_or_a_link(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(RunDirError, match=r"f is a file, not a folder"):
        RunDir(tmp_path / "f").prepare()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "model.zip").write_text("someone's")
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(RunDirError, match=r"link is a link"):
        RunDir(tmp_path / "link").prepare()
    assert (tmp_path / "elsewhere" / "model.zip").read_text() == "someone's"


def test_reads_name_the_file_and_what_is_wrong(tmp_path: Path) -> None:
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        run.read_config()
    run.config_file.write_bytes(b"\xff\xfe")
    with pytest.raises(RunDirError, match=r"config\.json: not valid JSON"):
        run.read_config()
    run.config_file.write_text("[1, 2]")
    with pytest.raises(RunDirError, match="no 'config' table"):
        run.read_config()
    run.config_file.write_text(json.dumps({"config": {"env": "HoleyGrid", "seed": "0"}}))
    with pytest.raises(RunDirError, match="config key 'seed' must be an integer, got '0'"):
        run.read_config()
    run.config_file.write_text(json.dumps({"config": {"env": "HoleyGrid", "stepz": 1}}))
    with pytest.raises(RunDirError, match=r"config\.json: unknown run config keys \['stepz'\]"):
        run.load_config()
    run.config_file.write_text(json.dumps({"config": {"env": "HoleyGrid", "n_envs": 10**6}}))
    with pytest.raises(RunDirError, match="n_envs must be at most 1024"):
        run.load_config()
    assert run.error_line() is None
    run.error_file.write_text("Traceback ...\n  File x\nValueError: bad\n\n")
    assert run.error_line() == "ValueError: bad"


def test_write_atomic_replaces_whole_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    write_atomic(path, "one")
    write_atomic(path, "two")
    assert path.read_text() == "two" and [p.name for p in tmp_path.iterdir()] == ["summary.json"]


def test_fs_error_line_and_full_disks(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    exists = OSError(errno.EEXIST, os.strerror(errno.EEXIST), str(tmp_path / "f"))
    assert fs_error_line(exists).endswith("[EEXIST: a file is where a folder should be]")
    renamed = OSError(errno.EXDEV, os.strerror(errno.EXDEV), "/a", None, "/b")
    assert fs_error_line(renamed).startswith("/a -> /b: ")
    assert fs_error_line(OSError(errno.ENOSPC, "No space left on device")).startswith(
        "(path unknown): No space left on device"
    )
    assert fills_the_disk(OSError(errno.ENOSPC, "x")) and fills_the_disk(OSError(errno.EROFS, "x"))
    assert not fills_the_disk(OSError(errno.ENOTDIR, "x")) and not fills_the_disk(ValueError())
