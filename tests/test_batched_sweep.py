"""Sweeps with the batched trainer: grouping into batches, run directories, resumption after a
batch dies, busy locks, failures, the --trainer override and the Ray backend (tiny budgets)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stable_baselines3 import PPO

from crop_marl.cli import main
from crop_marl.experiments.results import read_metrics
from crop_marl.experiments.sweep import run_sweep
from crop_marl.experiments.sweep_jobs import lock_path, plan_jobs
from crop_marl.experiments.sweep_spec import SpecError, load_spec, parse_spec
from crop_marl.rl.rundir import RunLock, is_finished

SPEC = """
seeds = 2
[defaults]
n_envs = 2
eval_every = 512
trainer = "batched"
hyperparams = { n_steps = 128, batch_size = 64, n_epochs = 2 }
[[experiment]]
env = "HoleyGrid"
steps = 768
[[method]]
observation = "full"
[[method]]
observation = "rad"
[[method]]
observation = "radius"
"""


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def run_dirs(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("*/*") if p.is_dir() and not p.name.startswith("."))


def stamps(dirs: list[Path]) -> dict[Path, int]:
    return {d: (d / "done").stat().st_mtime_ns for d in dirs}


def test_plan_jobs_groups_batched_runs_by_key() -> None:
    spec = parse_spec(
        {
            "seeds": 5,
            # one rollout (256 steps x 2 copies) is the whole budget
            "defaults": {"n_envs": 2, "trainer": "batched", "hyperparams": {"n_steps": 256}},
            "experiment": [{"env": "HoleyGrid", "steps": 512}],
            "method": [
                {"observation": "full"},
                {"observation": "rad"},  # the size of full: same batches
                {"observation": "radius"},  # another size
                {"observation": "action", "trainer": "sb3"},  # one job per run
            ],
        }
    )
    runs = spec.runs()
    jobs = plan_jobs(runs, workers=1, max_batch=8)
    sizes = sorted(len(j) for j in jobs)
    assert sizes == [1] * 5 + [5, 5, 5]  # 10 full+rad runs in 2 batches, 5 radius runs in 1
    assert all(len({r.config.observation != "radius" for r in job}) == 1 for job in jobs)
    assert sum(len(j) for j in jobs) == len(runs) == 20
    assert all(len(j) == 1 for j in jobs if j[0].config.trainer == "sb3")
    # a batch never mixes observation sizes, and every run is in exactly one job
    assert sorted(r.key for j in jobs for r in j) == sorted(r.key for r in runs)
    # with more workers than jobs, batches split so every worker gets one
    few = [r for r in runs if r.config.observation == "radius"]
    assert sorted(len(j) for j in plan_jobs(few, workers=2, max_batch=8)) == [2, 3]
    assert sorted(len(j) for j in plan_jobs(few, workers=1, max_batch=2)) == [1, 2, 2]
    with pytest.raises(ValueError, match="max_batch"):
        plan_jobs(few, max_batch=0)


def test_jobs_come_longest_first() -> None:
    """Longest-first: the largest summed budget first, equal ones in the runs' order, and jobs
    that may stop early after all others, so two workers end at about the same time."""
    spec = parse_spec(
        {
            "seeds": 2,
            "defaults": {"n_envs": 2, "trainer": "batched", "hyperparams": {"n_steps": 256}},
            "experiment": [
                {"env": "HoleyGrid", "steps": 4096, "stop": 40},  # the largest budget, may stop
                {"env": "Maze7", "steps": 512},
                {"env": "Maze11", "steps": 1024},
            ],
            # Full: another observation size on each env, so one batch per experiment
            "method": [{"observation": "full"}, {"observation": "action", "trainer": "sb3"}],
        }
    )
    jobs = plan_jobs(spec.runs(), workers=2, max_batch=8)
    assert [(job[0].key.split("/")[1], len(job)) for job in jobs] == [
        ("Maze11__full-ppo__s0", 2),  # 2 × 1024 steps
        ("Maze7__full-ppo__s0", 2),  # 2 × 512: as long as each of the next two, and before them
        ("Maze11__action-ppo__s0", 1),
        ("Maze11__action-ppo__s1", 1),
        ("Maze7__action-ppo__s0", 1),
        ("Maze7__action-ppo__s1", 1),
        ("HoleyGrid__full-ppo__s0", 2),
        ("HoleyGrid__action-ppo__s0", 1),
        ("HoleyGrid__action-ppo__s1", 1),
    ]


def test_batched_sweep_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = write(tmp_path / "s.toml", SPEC)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--dry-run"]) == 0
    listing = capsys.readouterr().err
    assert "batched runs in 2 batch(es)" in listing and "batch 2" in listing
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "2", "--device", "cpu"]) == 0
    dirs = run_dirs(out)
    assert len(dirs) == 6 and all(is_finished(d) for d in dirs)
    for d in dirs:
        data = json.loads((d / "config.json").read_text())
        assert data["config"]["trainer"] == "batched" and data["trainer"]["device"] == "cpu"
        rows = read_metrics(d / "metrics.csv", strict=True)
        assert list(rows["steps"]) == [0, 512, 768]
        model = PPO.load(d / "model.zip", device="cpu")
        assert model.num_timesteps == 768
    batches = {tuple(json.loads((d / "config.json").read_text())["trainer"]["batch"]) for d in dirs}
    assert sorted(map(len, batches)) == [2, 4]  # radius x 2 seeds; full and rad x 2 seeds
    before = stamps(dirs)
    capsys.readouterr()
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    assert "6 finished, 0 to run" in capsys.readouterr().err
    assert stamps(dirs) == before
    assert main(["report", str(out)]) == 0


def test_an_unfinished_run_of_a_batch_is_redone_alone(tmp_path: Path) -> None:
    spec = write(tmp_path / "s.toml", SPEC.replace("seeds = 2", "seeds = 1"))
    out = tmp_path / "out"
    assert run_sweep(spec, out, workers=1, device="cpu").exit_code == 0
    dirs = run_dirs(out)
    victim = next(d for d in dirs if "rad-ppo" in d.name)
    (victim / "done").unlink()  # as if the batch had died before this run finished
    kept = stamps([d for d in dirs if d != victim])
    result = run_sweep(spec, out, workers=1, device="cpu")
    assert result.exit_code == 0 and [o.run.config.run_name for o in result.outcomes] == [
        victim.name
    ]
    assert stamps([d for d in dirs if d != victim]) == kept
    assert json.loads((victim / "config.json").read_text())["trainer"]["batch"] == [victim.name]


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_mid_batch_then_resume(tmp_path: Path) -> None:
    """A batch whose short run has finished and whose long run is still training is killed;
    the same command keeps the short run and redoes the long one."""
    # one method: the only batch is the short run and the long one (budgets may differ in one)
    text = SPEC.replace("seeds = 2", "seeds = 1").replace(
        '[[method]]\nobservation = "full"\n[[method]]\nobservation = "rad"\n', ""
    )
    text += '\n[[experiment]]\nenv = "HoleyGrid"\nname = "long"\nsteps = 40960\n'
    spec = write(tmp_path / "s.toml", text)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "crop_marl.cli", "sweep", str(spec), "--out", str(out)]
    cmd += ["--workers", "1", "--device", "cpu"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    short = out / "HoleyGrid" / "HoleyGrid__radius-ppo__s0"
    long = out / "long" / "HoleyGrid__radius-ppo__s0"
    deadline = time.monotonic() + 600  # generous: the cores may be shared
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if is_finished(short) and (long / "metrics.csv").is_file():
                break
            time.sleep(0.05)
        assert is_finished(short) and not is_finished(long), "never saw the batch half done"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    time.sleep(1.0)  # the worker notices its parent is gone and exits
    done_at = (short / "done").stat().st_mtime_ns
    text = text.replace("steps = 40960", "steps = 1536")  # resume with a smaller budget: quicker
    write(tmp_path / "s.toml", text)
    result = run_sweep(spec, out, workers=1, device="cpu")
    assert result.exit_code == 0
    assert [o.run.key for o in result.outcomes] == ["long/HoleyGrid__radius-ppo__s0"]
    assert (short / "done").stat().st_mtime_ns == done_at
    assert is_finished(long) and list(read_metrics(long / "metrics.csv")["steps"])[-1] == 1536


def test_a_busy_run_of_a_batch_is_reported_and_the_rest_trains(tmp_path: Path) -> None:
    spec = write(tmp_path / "s.toml", SPEC.replace('[[method]]\nobservation = "full"\n', ""))
    out = tmp_path / "out"
    planned = load_spec(spec).runs()
    held = next(r for r in planned if r.config.observation == "rad" and r.config.seed == 1)
    lock = RunLock(lock_path(out, held))
    assert lock.acquire()
    try:
        result = run_sweep(spec, out, workers=1, device="cpu")
    finally:
        lock.release()
    status = {o.run.key: o.status for o in result.outcomes}
    assert status.pop(held.key) == "busy" and set(status.values()) == {"done"}
    assert result.exit_code == 1
    assert run_sweep(spec, out, workers=1, device="cpu").exit_code == 0  # then it trains


def test_a_failing_batch_is_recorded_and_retried(tmp_path: Path) -> None:
    text = SPEC.replace("seeds = 2", "seeds = 1") + '\n[[method]]\nobservation = "action"\n'
    # validation refuses a bad config before a sweep starts; one that goes bad after it (here:
    # edited in the parsed spec) fails in its batch's worker, which validates again
    spec = load_spec(write(tmp_path / "s.toml", text))
    methods = list(spec.methods)
    methods[3] = {**methods[3], "hyperparams": {"batch_size": 1}}  # PPO refuses it when built
    spec = dataclasses.replace(spec, methods=tuple(methods))
    out = tmp_path / "out"
    result = run_sweep(spec, out, workers=2, device="cpu")
    assert result.exit_code == 1
    failed = [o for o in result.outcomes if o.status == "failed"]
    assert [o.run.config.run_name for o in failed] == ["HoleyGrid__action-ppo__s0"]
    bad = out / "HoleyGrid" / "HoleyGrid__action-ppo__s0"
    assert "Traceback" in (bad / "error.txt").read_text() and "batch_size" in failed[0].message
    assert sum(o.status == "done" for o in result.outcomes) == 3
    again = run_sweep(spec, out, workers=1, device="cpu")
    assert [o.status for o in again.outcomes] == ["failed"]  # retried (and fails again)


def test_trainer_override_and_spec_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = write(tmp_path / "s.toml", SPEC.replace('trainer = "batched"\n', ""))
    out = tmp_path / "out"
    assert (
        main(
            [
                "sweep",
                str(spec),
                "--out",
                str(out),
                "--seeds",
                "1",
                "--only",
                "*radius*",
                "--trainer",
                "batched",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    (d,) = run_dirs(out)
    assert json.loads((d / "config.json").read_text())["config"]["trainer"] == "batched"
    resolved = json.loads((out / "spec.json").read_text())
    assert {r["config"]["trainer"] for r in resolved["runs"]} == {"batched"}
    # the same folder under SB3: the finished run is kept, and the sweep says how it differs
    capsys.readouterr()
    assert main(["sweep", str(spec), "--out", str(out), "--seeds", "1", "--only", "*radius*"]) == 0
    assert "trainer 'batched' (planned 'sb3')" in capsys.readouterr().err

    bad = write(tmp_path / "bad.toml", SPEC.replace('trainer = "batched"', 'trainer = "jax"'))
    with pytest.raises(SpecError, match=r"\[defaults\], key 'trainer'.*sb3, batched"):
        load_spec(bad)
    unsupported = write(
        tmp_path / "u.toml",
        SPEC.replace("n_epochs = 2 }", "n_epochs = 2, target_kl = 0.02 }"),
    )
    with pytest.raises(SpecError, match="target_kl"):
        load_spec(unsupported)
    override = write(
        tmp_path / "o.toml",
        SPEC.replace('trainer = "batched"\n', "").replace(
            "n_epochs = 2 }", "n_epochs = 2, target_kl = 0.02 }"
        ),
    )
    with pytest.raises(ValueError, match="--trainer batched: HoleyGrid/.*target_kl"):
        run_sweep(override, out, trainer="batched", dry_run=True)


def test_deterministic_override(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--deterministic sets every run's numerics over the spec's: a portable run's worker pins
    its kernels (config.json's numerics), spec.json records the option, and a later sweep of the
    same folder with the other value keeps the finished run and names the difference."""
    spec = write(tmp_path / "s.toml", SPEC)
    out = tmp_path / "out"
    args = ["sweep", str(spec), "--out", str(out), "--seeds", "1", "--only", "*radius*"]
    assert main([*args, "--deterministic", "portable"]) == 0
    (d,) = run_dirs(out)
    saved = json.loads((d / "config.json").read_text())
    assert saved["config"]["deterministic"] == "portable"
    assert saved["numerics"]["MKL_CBWR"] == "COMPATIBLE"
    assert saved["numerics"]["torch_cpu_capability"] == "DEFAULT"
    resolved = json.loads((out / "spec.json").read_text())
    assert resolved["options"]["deterministic"] == "portable"
    assert {r["config"]["deterministic"] for r in resolved["runs"]} == {"portable"}
    capsys.readouterr()
    assert main([*args, "--deterministic", "off"]) == 0
    assert "deterministic 'portable' (planned 'off')" in capsys.readouterr().err
    with pytest.raises(ValueError, match="deterministic must be one of off, portable, got 'on'"):
        run_sweep(spec, out, deterministic="on", dry_run=True)
    threaded = write(tmp_path / "t.toml", SPEC.replace("n_envs = 2\n", "n_envs = 2\nthreads = 2\n"))
    with pytest.raises(ValueError, match="--deterministic portable: HoleyGrid/.*threads must be 1"):
        run_sweep(threaded, out, deterministic="portable", dry_run=True)


def test_train_command_with_the_batched_trainer(tmp_path: Path) -> None:
    code = main(
        [
            "train",
            "--observation",
            "radius",
            "--steps",
            "256",
            "--n-envs",
            "2",
            "--eval-every",
            "256",
            "--hyperparams",
            '{"n_steps": 128}',
            "--trainer",
            "batched",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 0
    run = tmp_path / "HoleyGrid__radius-ppo__s0"
    assert is_finished(run) and json.loads((run / "config.json").read_text())["trainer"]
    assert main(["evaluate", str(run), "--env", "HoleyGridShift"]) == 0


@pytest.mark.ray
def test_batched_sweep_on_ray(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    spec = write(tmp_path / "s.toml", SPEC.replace("seeds = 2", "seeds = 1"))
    out = tmp_path / "ray"
    result = run_sweep(spec, out, workers=2, backend="ray", device="cpu")
    assert result.exit_code == 0, [o.message for o in result.outcomes]
    dirs = run_dirs(out)
    assert len(dirs) == 3 and all(is_finished(d) for d in dirs)
    assert not [p for p in (out / "HoleyGrid").iterdir() if ".incoming" in p.name]
    for d in dirs:
        assert json.loads((d / "config.json").read_text())["trainer"]["name"] == "batched"
        PPO.load(d / "model.zip", device="cpu")
