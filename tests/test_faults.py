"""Faults an adversarial user meets (issue 13), each as a test: no user data deleted, no code run
from a run folder, filesystem faults as one line naming the path, inputs checked before work
starts, durable run directories, reports and evaluation that go on past an unreadable run.

Disk faults come from a small tmpfs where this machine lets the tests mount one (root), and from
mocked ``OSError``s everywhere. The tests use the public commands and functions, so each can be
run against older code too; the new modules are imported inside the tests that need them.
"""

from __future__ import annotations

import base64
import errno
import json
import os
import pickle
import shutil
import subprocess
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from crop_marl.cli import main
from crop_marl.experiments.report import build_report
from crop_marl.rl.config import RunConfig
from crop_marl.rl.train import load_run, train

ROOT = Path(__file__).resolve().parents[1]
TINY_ARGS = [
    "--steps",
    "512",
    "--eval-every",
    "512",
    "--n-envs",
    "2",
    "--hyperparams",
    '{"n_steps": 256}',
    "--no-progress",
]
TINY = {"steps": 512, "eval_every": 512, "n_envs": 2, "hyperparams": {"n_steps": 256}}
SPEC = """
seeds = 1
[defaults]
n_envs = 2
eval_every = 512
hyperparams = { n_steps = 256 }
[[experiment]]
env = "HoleyGrid"
steps = 512
[[method]]
observation = "full"
[[method]]
observation = "radius"
"""


@pytest.fixture(autouse=True)
def _wide_console(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # rich: whole lines in captured output


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``crop-marl argv``."""
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    """The error output, which must be exactly one line (no traceback)."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three finished tiny runs as a sweep lays them out: ROOT/HoleyGrid/<run_name>."""
    root = tmp_path_factory.mktemp("runs")
    for observation, seed in (("full", 0), ("full", 1), ("radius", 0)):
        config = RunConfig(observation=observation, seed=seed, **TINY)
        train(config, root / "HoleyGrid" / config.run_name)
    return root


def copy_run(runs: Path, tmp_path: Path, name: str = "HoleyGrid__full-ppo__s0") -> Path:
    dest = tmp_path / "copy" / name
    shutil.copytree(runs / "HoleyGrid" / name, dest)
    return dest


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[[str], Path]]:
    """``tmpfs("64k")``: a fresh tmpfs of that size (skips where mounting is not allowed)."""
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        point = tmp_path / f"fs{len(mounted)}"
        point.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)],
            capture_output=True,
        )
        if done.returncode != 0:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], capture_output=True)


def remount_read_only(point: Path) -> None:
    subprocess.run(["mount", "-o", "remount,ro", str(point)], check=True)


# -- 1. data loss ---------------------------------------------------------------------------------


def test_exact_out_never_replaces_a_folder_with_files_it_did_not_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    thesis = tmp_path / "thesis"
    (thesis / "chapters").mkdir(parents=True)
    (thesis / "thesis.tex").write_text("years of work")
    (thesis / "chapters" / "one.tex").write_text("more")
    (thesis / "metrics.csv").write_text("steps\n0\n")  # a run file beside them changes nothing
    code, _, err = run(["train", "--exact-out", "--out", str(thesis), *TINY_ARGS], capsys)
    assert code == 2
    line = one_line(err)
    assert f"refusing to replace {thesis}" in line and "thesis.tex" in line and "chapters/" in line
    assert (thesis / "thesis.tex").read_text() == "years of work"
    assert (thesis / "chapters" / "one.tex").read_text() == "more"
    assert sorted(p.name for p in thesis.iterdir()) == ["chapters", "metrics.csv", "thesis.tex"]


def test_a_run_file_that_is_a_link_or_a_user_file_in_tb_is_not_ours(tmp_path: Path) -> None:
    target = tmp_path / "precious"
    target.mkdir()
    (target / "data.bin").write_text("keep")
    run_dir = tmp_path / "run"
    (run_dir / "tb").mkdir(parents=True)
    (run_dir / "tb" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"refusing to replace .*tb/notes\.txt"):
        train(RunConfig(**TINY), run_dir)
    (run_dir / "tb" / "notes.txt").unlink()
    (run_dir / "model.zip").symlink_to(target / "data.bin")
    with pytest.raises(ValueError, match=r"refusing to replace .*model\.zip"):
        train(RunConfig(**TINY), run_dir)
    assert (target / "data.bin").read_text() == "keep"


def test_exact_out_on_an_empty_folder_or_a_previous_run_trains(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    train(RunConfig(**TINY), empty)
    assert (empty / "done").is_file()
    (empty / "done").unlink()  # an unfinished run of ours: redone in place
    train(RunConfig(**TINY), empty)
    assert (empty / "done").is_file()


def test_train_honours_the_lock_a_sweep_worker_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from crop_marl.rl.rundir import RunLock

    run_dir = tmp_path / "HoleyGrid" / "HoleyGrid__full-ppo__s0"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text("{}")  # a worker's run in progress
    lock = RunLock(tmp_path / "HoleyGrid" / ".HoleyGrid__full-ppo__s0.lock")  # the sweep's path
    assert lock.acquire()
    try:
        code, _, err = run(["train", "--exact-out", "--out", str(run_dir), *TINY_ARGS], capsys)
    finally:
        lock.release()
    assert code == 2
    assert "being written by another process" in one_line(err)
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.json"]
    assert run(["train", "--exact-out", "--out", str(run_dir), *TINY_ARGS], capsys)[0] == 0


def test_a_sweep_never_replaces_a_folder_with_files_it_did_not_write(tmp_path: Path) -> None:
    from crop_marl.experiments.sweep_ray import _pack, install

    src = tmp_path / "src"
    src.mkdir()
    (src / "done").write_text("x\n")
    dest = tmp_path / "out" / "exp" / "run"
    dest.mkdir(parents=True)
    (dest / "thesis.tex").write_text("years of work")
    with pytest.raises(ValueError, match="thesis.tex"):
        install(_pack(src), dest)
    assert (dest / "thesis.tex").read_text() == "years of work"
    assert [p.name for p in dest.parent.iterdir()] == ["run"]  # no .incoming left behind


# -- 2. code execution ----------------------------------------------------------------------------


def plant_pickle(model_zip: Path, marker: Path) -> None:
    """Rewrite model.zip so that SB3's loader, unpickling its ``data``, creates ``marker``."""

    class Payload:
        def __reduce__(self):  # what unpickling calls: os.mkdir(marker)
            return (os.mkdir, (str(marker),))

    entries = {}
    with zipfile.ZipFile(model_zip) as z:
        for name in z.namelist():
            entries[name] = z.read(name)
    data = json.loads(entries["data"])
    data["observation_space"] = {
        ":type:": "<class 'gymnasium.spaces.box.Box'>",
        ":serialized:": base64.b64encode(pickle.dumps(Payload())).decode(),
    }
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(model_zip, "w") as z:
        for name, blob in entries.items():
            z.writestr(name, blob)


@pytest.fixture
def crafted(runs: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the finished runs whose first model.zip runs code when unpickled."""
    root = tmp_path / "crafted"
    shutil.copytree(runs, root)
    marker = tmp_path / "code-ran"
    plant_pickle(root / "HoleyGrid" / "HoleyGrid__full-ppo__s0" / "model.zip", marker)
    return root, marker


def test_evaluate_does_not_unpickle_a_crafted_model(
    crafted: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    root, marker = crafted
    run_dir = root / "HoleyGrid" / "HoleyGrid__full-ppo__s0"
    code, out, err = run(["evaluate", str(run_dir), "--env", "HoleyGrid"], capsys)
    assert code == 0, err
    assert "HoleyGrid" in out and not marker.exists()
    # the payload is real: the unpickling loader, asked for explicitly, runs it
    code, _, _ = run(["evaluate", str(run_dir), "--env", "HoleyGrid", "--trust-pickle"], capsys)
    assert marker.exists()


def test_reports_and_heatmaps_do_not_unpickle_a_crafted_model(
    crafted: tuple[Path, Path], tmp_path: Path
) -> None:
    root, marker = crafted
    build_report(root, tmp_path / "report")  # heatmaps are on by default
    assert (tmp_path / "report" / "heatmaps_HoleyGrid.png").is_file()
    build_report(
        root, tmp_path / "chosen", heatmap_runs=[root / "HoleyGrid" / "HoleyGrid__full-ppo__s0"]
    )
    assert (tmp_path / "chosen" / "heatmap_HoleyGrid__full-ppo__s0.png").is_file()
    assert not marker.exists()


def test_a_run_saved_by_the_current_train_loads_without_unpickling_and_acts_the_same(
    runs: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from stable_baselines3 import PPO

    run_dir = runs / "HoleyGrid" / "HoleyGrid__radius-ppo__s0"
    reference = PPO.load(run_dir / "model.zip", device="cpu")  # SB3 users still load it
    obs = np.stack([reference.observation_space.sample() for _ in range(300)])

    def refuse(*args, **kwargs):
        raise AssertionError("unpickled")

    import stable_baselines3.common.save_util as save_util

    monkeypatch.setattr(save_util, "json_to_data", refuse)  # how SB3 reads the data entry
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    config, model = load_run(run_dir)
    assert config.observation == "radius"
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True)[0], reference.predict(obs, deterministic=True)[0]
    )
    import torch

    for (k, a), (k2, b) in zip(
        model.policy.state_dict().items(), reference.policy.state_dict().items(), strict=True
    ):
        assert k == k2 and torch.equal(a, b)
    ours, theirs = model.policy.optimizer.state_dict(), reference.policy.optimizer.state_dict()
    assert ours["param_groups"] == theirs["param_groups"]
    for i, state in theirs["state"].items():
        assert all(torch.equal(v, ours["state"][i][k]) for k, v in state.items())
    assert (model.num_timesteps, model._n_updates) == (
        reference.num_timesteps,
        reference._n_updates,
    )


def test_trust_pickle_names_the_risk_in_help_and_readme(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for command in ("evaluate", "report"):
        _, out, _ = run([command, "--help"], capsys)
        assert "--trust-pickle" in out and "RUNS ANY CODE" in " ".join(out.split())
    readme = (ROOT / "README.md").read_text()
    assert "--trust-pickle" in readme and "runs any code" in readme.lower()


def test_a_policy_file_that_is_no_state_dict_is_refused_by_name(runs: Path, tmp_path: Path) -> None:
    run_dir = copy_run(runs, tmp_path)
    entries = {}
    with zipfile.ZipFile(run_dir / "model.zip") as z:
        for name in z.namelist():
            entries[name] = z.read(name)
    entries["policy.pth"] = pickle.dumps(["not", "tensors"])
    with zipfile.ZipFile(run_dir / "model.zip", "w") as z:
        for name, blob in entries.items():
            z.writestr(name, blob)
    with pytest.raises(ValueError, match=r"model\.zip: its policy\.pth is not a plain tensor"):
        load_run(run_dir)


# -- 3. filesystem faults -------------------------------------------------------------------------


def test_out_that_is_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a_file = tmp_path / "file"
    a_file.write_text("x")
    code, _, err = run(["train", "--exact-out", "--out", str(a_file), *TINY_ARGS], capsys)
    assert code == 2 and f"{a_file} is a file, not a folder" in one_line(err)
    code, _, err = run(["train", "--out", str(a_file), *TINY_ARGS], capsys)
    line = one_line(err)
    expected = f"{a_file}: File exists [EEXIST: a file is where a folder should be]"
    assert code == 2 and line.endswith(expected)
    code, _, err = run(["train", "--out", str(a_file / "sub"), *TINY_ARGS], capsys)
    line = one_line(err)
    assert code == 2 and f"{a_file / 'sub'}: Not a directory [ENOTDIR: a part of" in line
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code, _, err = run(["sweep", str(spec), "--out", str(a_file)], capsys)
    assert code == 2 and str(a_file) in one_line(err)
    assert a_file.read_text() == "x"


def test_read_only_out(
    tmpfs: Callable[[str], Path], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    point = tmpfs("1m")
    remount_read_only(point)
    code, _, err = run(["train", "--out", str(point / "runs"), *TINY_ARGS], capsys)
    assert code == 2
    line = one_line(err)
    assert str(point / "runs") in line and "EROFS" in line
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code, _, err = run(["sweep", str(spec), "--out", str(point / "sweep")], capsys)
    assert code == 2 and "Read-only file system" in one_line(err)


def test_disk_full_during_training_is_one_line_and_leaves_no_temporary_model(
    tmpfs: Callable[[str], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    point = tmpfs("96k")  # room for config, metrics and events, not for the ~170 KB model
    run_dir = point / "run"
    code, _, err = run(["train", "--exact-out", "--out", str(run_dir), *TINY_ARGS], capsys)
    assert code == 2
    line = one_line(err)
    assert "No space left on device" in line and str(run_dir) in line
    assert not (run_dir / ".model.tmp.zip").exists() and not (run_dir / "done").exists()


def test_disk_full_mocked_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from stable_baselines3 import PPO

    def full(self, path, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")  # a write names no file

    monkeypatch.setattr(PPO, "save", full)
    run_dir = tmp_path / "run"
    code, _, err = run(["train", "--exact-out", "--out", str(run_dir), *TINY_ARGS], capsys)
    assert code == 2
    line = one_line(err)
    assert f"{run_dir / '.model.tmp.zip'}: No space left on device [ENOSPC" in line


def test_a_sweep_on_a_full_disk_records_the_failure_and_stops_with_its_summary(
    tmpfs: Callable[[str], Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    point = tmpfs("96k")
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace("seeds = 1", "seeds = 3"))
    code, _, err = run(["sweep", str(spec), "--out", str(point / "out"), "--workers", "1"], capsys)
    assert code == 1
    assert "Traceback" not in err
    assert "No space left on device" in err and "sweep stopped" in err
    assert "not started" in err  # the runs after the full disk


def test_a_sweep_worker_that_cannot_write_error_txt_still_reports(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import signal

    import crop_marl.experiments.sweep_jobs as jobs
    import crop_marl.experiments.sweep_local as sweep_local
    import crop_marl.rl.train as train_module

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "r" / "x"))

    sent = []

    class Pipe:
        def send(self, value):
            sent.append(value)

    monkeypatch.setattr(train_module, "train", full)
    monkeypatch.setattr(os, "replace", full)  # error.txt cannot be written either
    previous = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(SystemExit) as exit_:
            sweep_local._local_worker(RunConfig(**TINY), str(tmp_path / "r"), Pipe())
    finally:
        signal.signal(signal.SIGINT, previous)
    assert exit_.value.code == jobs.EXIT_FAILED
    assert sent and "No space left on device" in sent[0]["line"] and sent[0]["stops_sweep"]
    assert "error.txt not written" in sent[0]["note"]


def test_a_sweep_worker_writes_nothing_into_a_folder_that_is_not_a_runs(tmp_path: Path) -> None:
    import signal

    import crop_marl.experiments.sweep_jobs as jobs
    import crop_marl.experiments.sweep_local as sweep_local

    run_dir = tmp_path / "HoleyGrid" / "HoleyGrid__full-ppo__s0"
    run_dir.mkdir(parents=True)
    (run_dir / "thesis.tex").write_text("years of work")
    sent = []

    class Pipe:
        def send(self, value):
            sent.append(value)

    previous = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(SystemExit) as exit_:
            sweep_local._local_worker(RunConfig(**TINY), str(run_dir), Pipe())
    finally:
        signal.signal(signal.SIGINT, previous)
    assert exit_.value.code == jobs.EXIT_FAILED
    assert "refusing to replace" in sent[0]["line"] and not sent[0]["stops_sweep"]
    assert [p.name for p in run_dir.iterdir()] == ["thesis.tex"]


def test_a_run_whose_folder_is_a_file_fails_alone_and_the_sweep_goes_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    out = tmp_path / "out"
    (out / "HoleyGrid").mkdir(parents=True)
    (out / "HoleyGrid" / "HoleyGrid__full-ppo__s0").write_text("a file in the way")
    code, _, err = run(["sweep", str(spec), "--out", str(out), "--workers", "1"], capsys)
    assert code == 1 and "Traceback" not in err
    assert "HoleyGrid__full-ppo__s0 is a file, not a folder" in err
    assert (out / "HoleyGrid" / "HoleyGrid__radius-ppo__s0" / "done").is_file()


@pytest.mark.parametrize(
    "name, why",
    [
        ("x" * 300, "300 characters long"),
        ("a\u0000b", "control character"),
        ("..", "'.' and '..' are not folder names"),
        ("a/b", "path separator"),
        (".hidden", "starts with '.'"),
    ],
)
def test_names_that_become_folders_are_checked_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, why: str
) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(
        SPEC.replace('env = "HoleyGrid"', f'env = "HoleyGrid"\nname = {json.dumps(name)}')
    )
    code, _, err = run(["sweep", str(spec), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and why in one_line(err)
    assert not (tmp_path / "out").exists()


def test_a_layout_named_dots_does_not_put_runs_outside_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    layout = tmp_path / "layouts" / "...txt"
    layout.parent.mkdir()
    layout.write_text("#####\n#A G#\n#####\n")
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace('env = "HoleyGrid"', f"env = {json.dumps(str(layout))}"))
    out = tmp_path / "sweeps" / "out"
    code, _, err = run(["sweep", str(spec), "--out", str(out)], capsys)
    assert code == 2 and "'..'" in one_line(err)
    assert not (tmp_path / "sweeps").exists()
    code, _, err = run(["train", "--env", str(layout), "--out", str(out), *TINY_ARGS], capsys)
    assert code == 2 and "starts with '.'" in one_line(err)


def test_out_with_a_nul_byte_or_a_too_long_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run(["train", "--out", f"{tmp_path}/a\0b", *TINY_ARGS], capsys)
    assert code == 2 and "NUL byte" in one_line(err)
    long = tmp_path / ("x" * 300)
    code, _, err = run(["train", "--out", str(long), *TINY_ARGS], capsys)
    assert code == 2 and "File name too long" in one_line(err) and "x" * 300 in err
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code, _, err = run(["sweep", str(spec), "--out", f"{tmp_path}/a\0b"], capsys)
    assert code == 2 and "NUL byte" in one_line(err)


def test_a_sweep_whose_out_cannot_be_written_exits_2_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import crop_marl.experiments.sweep as sweep

    out = tmp_path / "out"

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(out / "spec.json"))

    monkeypatch.setattr(sweep, "write_resolved_spec", read_only)
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code, _, err = run(["sweep", str(spec), "--out", str(out)], capsys)
    assert code == 2
    assert one_line(err).endswith(
        f"{out / 'spec.json'}: Read-only file system [EROFS: the file system is read-only]"
    )


# -- 4. every input checked before work starts ----------------------------------------------------


def test_eval_env_given_as_a_layout_file_works_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    layout = tmp_path / "maps" / "corridor.txt"
    layout.parent.mkdir()
    layout.write_text("#########\n#A     G#\n#########\n")
    out = tmp_path / "run"
    argv = ["train", "--observation", "radius", "--eval-env", str(layout), "--exact-out"]
    code, stdout, err = run([*argv, "--out", str(out), *TINY_ARGS], capsys)
    assert code == 0, err
    assert "corridor" in stdout
    assert "corridor/return" in (out / "metrics.csv").read_text().splitlines()[0]
    code, stdout, err = run(["evaluate", str(out), "--env", str(layout)], capsys)
    assert code == 0, err


@pytest.mark.parametrize(
    "toml, hyperparams, message",
    [
        (
            '{ learning_rate = "fast" }',
            {"learning_rate": "fast"},
            "'learning_rate' must be a number",
        ),
        ('{ n_epochs = "3" }', {"n_epochs": "3"}, "'n_epochs' must be an integer"),
        ("{ n_steps = 0 }", {"n_steps": 0}, "'n_steps' must be >= 1"),
        ("{ gamma = nan }", {"gamma": float("nan")}, "'gamma' must be a finite number"),
        (
            '{ policy_kwargs = { net_arch = "nope" } }',
            {"policy_kwargs": {"net_arch": "nope"}},
            "rejected by PPO",
        ),
        (
            '{ policy_kwargs = { activation_fn = "relu" } }',
            {"policy_kwargs": {"activation_fn": "relu"}},
            "rejected by PPO",
        ),
        ("{ batch_size = 1 }", {"batch_size": 1}, "batch_size` must be greater than 1"),
    ],
)
def test_hyperparameter_types_are_checked_before_training(
    toml: str, hyperparams: dict, message: str, tmp_path: Path
) -> None:
    from crop_marl.experiments.sweep_spec import SpecError, load_spec

    with pytest.raises(ValueError, match=message):
        RunConfig(hyperparams=hyperparams).validate()
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC + f'[[method]]\nobservation = "action"\nhyperparams = {toml}\n')
    with pytest.raises(SpecError, match=message):
        load_spec(spec)


def test_stop_must_be_finite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for value in ("nan", "inf"):
        code, _, err = run(["train", "--stop", value, "--out", str(tmp_path), *TINY_ARGS], capsys)
        assert code == 2 and "stop must be a finite number" in one_line(err)
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace("steps = 512", "steps = 512\nstop = nan"))
    code, _, err = run(["sweep", str(spec), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "key 'stop'" in one_line(err)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--observation", "radius:rho=1000000"], "rho must be at most 100"),
        (["--observation", "object:eta=100000000"], "eta must be at most 10201"),
        (["--n-envs", "100000"], "n_envs must be at most 1024"),
        (["--observation", "object:eta=10201", "--n-envs", "1024"], "rollout buffer would take"),
        (["--seed", "-1"], "seed must be an integer in [0, 4294967295]"),
    ],
)
def test_memory_bounds_fail_fast_and_clearly(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t0 = time.perf_counter()
    code, _, err = run(["train", "--out", str(tmp_path), *TINY_ARGS, *argv], capsys)
    # argparse's own errors (bad --observation) come after its usage line, with the valid types
    assert code == 2 and "Traceback" not in err and message in err
    assert time.perf_counter() - t0 < 30
    assert not any(tmp_path.iterdir())


def test_a_binary_layout_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    layout = tmp_path / "map.txt"
    layout.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    code, _, err = run(["train", "--env", str(layout), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert f"{layout}: not a text layout" in one_line(err)


def test_a_101x101_layout_is_ready_in_well_under_a_second(tmp_path: Path) -> None:
    from crop_marl.gridworld.generate import dfs_maze
    from crop_marl.gridworld.parallel_env import GridParallelEnv

    maze = dfs_maze(101, np.random.default_rng(0))
    layout = tmp_path / "maze101.txt"
    layout.write_text(maze.to_text())
    t0 = time.perf_counter()
    env = GridParallelEnv(str(layout), observation="radius", random_start=True, n_agents=4)
    env.reset(seed=0)
    took = time.perf_counter() - t0
    assert took < 1.0, took  # measured ~0.1 s; a BFS from every cell took minutes


# -- 5. corrupt runs: named and skipped -----------------------------------------------------------


def test_a_report_goes_on_past_a_corrupt_config_and_a_corrupt_model(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "flat"  # runs directly in the folder (crop-marl train --out root)
    for run_dir in (runs / "HoleyGrid").iterdir():
        if run_dir.is_dir():
            shutil.copytree(run_dir, root / run_dir.name)
    (root / "HoleyGrid__full-ppo__s1" / "config.json").write_text("{not json")
    (root / "HoleyGrid__full-ppo__s0" / "model.zip").write_bytes(b"garbage")
    (root / "HoleyGrid__radius-ppo__s0" / "config.json").write_text('{"x": 1}')
    code, _, err = run(["report", str(root), "--out", str(tmp_path / "r")], capsys)
    assert code == 0, err
    md = (tmp_path / "r" / "report.md").read_text()
    assert f"{root / 'HoleyGrid__full-ppo__s1' / 'config.json'}: not valid JSON" in md
    assert f"{root / 'HoleyGrid__radius-ppo__s0' / 'config.json'}: no 'config' table" in md
    assert "model.zip: not a zip archive" in md
    assert "HoleyGrid__full-ppo__s1" in err and "not a zip archive" in err  # warned on stderr


def test_report_heatmap_of_an_unfinished_run_is_a_note(runs: Path, tmp_path: Path) -> None:
    unfinished = copy_run(runs, tmp_path)
    (unfinished / "done").unlink()
    path = build_report(runs, tmp_path / "r", heatmap_runs=[unfinished])
    assert f"{unfinished} is not a finished run" in path.read_text()


def test_evaluate_a_config_without_its_key_and_a_missing_model(
    runs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    keyless = copy_run(runs, tmp_path, "HoleyGrid__full-ppo__s1")
    (keyless / "config.json").write_text('{"run_name": "x"}')
    modelless = copy_run(runs, tmp_path, "HoleyGrid__radius-ppo__s0")
    (modelless / "model.zip").unlink()
    good = runs / "HoleyGrid" / "HoleyGrid__full-ppo__s0"
    argv = ["evaluate", str(keyless), str(good), str(modelless), "--env", "HoleyGrid"]
    code, out, err = run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 2 and "Traceback" not in err
    assert lines[0].endswith(
        f"{keyless / 'config.json'}: no 'config' table; not a config.json crop-marl train wrote"
    )
    assert lines[1].endswith(f"{modelless}: no model.zip (the run is marked done without it)")
    assert "model.zip.zip" not in err
    assert out.count("evaluation of") == 1  # the readable run in between was evaluated


def test_evaluate_goes_on_past_an_env_it_cannot_play(
    runs: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = runs / "HoleyGrid" / "HoleyGrid__full-ppo__s0"
    code, out, err = run(["evaluate", str(full), "--env", "Maze11", "--env", "HoleyGrid"], capsys)
    assert code == 2 and "observation shape (11, 11)" in one_line(err)
    assert "HoleyGrid" in out


def test_dry_run_keeps_its_state_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    code, _, err = run(["sweep", str(spec), "--out", str(tmp_path / "o"), "--dry-run"], capsys)
    assert code == 0 and err.count("[new]") == 2


# -- 6. durability --------------------------------------------------------------------------------


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_every_file_and_folder_is_on_disk_before_done(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def recording_fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", recording_fsync)
    run_dir = tmp_path / "run"
    train(RunConfig(**TINY), run_dir)
    run_dir = run_dir.resolve()
    done_at = max(i for i, p in enumerate(synced) if Path(p).name.startswith(".done.tmp"))
    before = {Path(p) for p in synced[:done_at]}
    events = list((run_dir / "tb").iterdir())
    for name in ("config.json", "metrics.csv", "model.zip", "summary.json"):
        assert run_dir / name in before, name
    assert set(events) <= before and run_dir / "tb" in before and run_dir in before
    assert Path(synced[-1]) == run_dir  # the rename of done, made durable


def test_a_failed_write_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from crop_marl.rl.rundir import write_atomic

    real_replace = os.replace

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError, match="No space left"):
        write_atomic(tmp_path / "summary.json", "{}")
    monkeypatch.setattr(os, "replace", real_replace)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.name != "posix", reason="flock")
def test_ray_task_temp_folders_left_by_killed_tasks_are_removed(tmp_path: Path) -> None:
    from crop_marl.experiments.sweep_jobs import TEMP_PREFIX
    from crop_marl.experiments.sweep_ray import _remove_stale_temp
    from crop_marl.rl.rundir import RunLock

    dead, live, other = (
        tmp_path / f"{TEMP_PREFIX}dead",
        tmp_path / f"{TEMP_PREFIX}live",
        tmp_path / "other",
    )
    for folder in (dead, live, other):
        (folder / "run").mkdir(parents=True)
        (folder / ".crop-marl-task.lock").write_text("")
    held = RunLock(live / ".crop-marl-task.lock")
    assert held.acquire()
    try:
        _remove_stale_temp(tmp_path)
    finally:
        held.release()
    assert not dead.exists() and live.is_dir() and other.is_dir()


def test_ray_cleanup_is_documented() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "ray stop" in readme


# -- helpers --------------------------------------------------------------------------------------


def test_fs_error_line_names_the_path_and_the_errno() -> None:
    from crop_marl.rl.rundir import fs_error_line

    cases = {
        errno.ENOSPC: "No space left on device [ENOSPC: the disk is full]",
        errno.EROFS: "Read-only file system [EROFS: the file system is read-only]",
        errno.ENAMETOOLONG: "[ENAMETOOLONG: a name in the path is longer",
        errno.EEXIST: "[EEXIST: something is already there]",
        errno.ENOTDIR: "[ENOTDIR: a part of the path is a file, not a folder]",
    }
    for code, words in cases.items():
        line = fs_error_line(OSError(code, os.strerror(code), "/x/y"))
        assert line.startswith("/x/y: ") and words in line, line
