"""crop_marl.experiments.sweep_spec and .sweep: specs, runs in worker processes, failure, resume.

The end-to-end tests run real (tiny) sweeps: the tiny spec with the local backend, a sweep
SIGKILLed mid-run and resumed, a failing run, and the Ray backend on a local Ray instance.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from crop_marl.cli import main
from crop_marl.experiments.results import read_metrics
from crop_marl.experiments.sweep import run_sweep
from crop_marl.experiments.sweep_jobs import select
from crop_marl.experiments.sweep_ray import install
from crop_marl.experiments.sweep_spec import SpecError, load_spec, parse_spec
from crop_marl.gridworld.registry import get_spec
from crop_marl.rl.rundir import RunLock, is_finished

ROOT = Path(__file__).resolve().parents[1]
SPECS = ROOT / "examples" / "specs"
TINY = SPECS / "tiny.toml"


def write_spec(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


BASE = """
seeds = 2
[defaults]
n_envs = 2
eval_every = 1024
hyperparams = { n_steps = 256, batch_size = 64 }
[[experiment]]
env = "HoleyGrid"
steps = 2048
[[method]]
observation = "full"
[[method]]
observation = "radius"
"""


def run_dirs(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("*/*") if p.is_dir() and not p.name.startswith("."))


def assert_intact(out: Path) -> None:
    """Every run directory's files parse; a finished one has all of its files."""
    for run_dir in run_dirs(out):
        if (run_dir / "config.json").exists():
            json.loads((run_dir / "config.json").read_text())
        if is_finished(run_dir):
            read_metrics(run_dir / "metrics.csv", strict=True)
            json.loads((run_dir / "summary.json").read_text())
            assert (run_dir / "model.zip").stat().st_size > 0


# -- specs --------------------------------------------------------------------------------------


def test_the_paper_specs():
    ev = load_spec(SPECS / "evaluation.toml")
    runs = ev.runs()
    assert len(runs) == 4 * 8
    assert {r.method for r in runs} == {"full-ppo", "radius-ppo", "action-ppo", "object-ppo"}
    for r in runs:
        c = r.config
        assert (c.env, c.steps, c.stop, c.algo, c.n_envs, c.eval_every) == (
            "HoleyGrid",
            1_000_000,
            40.0,
            "ppo",
            4,
            8192,
        )
        assert (
            c.eval_envs
            == ["HoleyGridShift", "HoleyGridTarget"]
            == list(get_spec("HoleyGrid").evaluate_on)
        )
        assert r.run_dir("out") == Path("out/HoleyGrid") / f"HoleyGrid__{r.method}__s{c.seed}"
    assert sorted({r.config.seed for r in runs}) == list(range(8))

    bench = load_spec(SPECS / "benchmark.toml")
    runs = bench.runs()
    assert len(runs) == 3 * 6 * 8
    budgets = {
        (r.experiment, r.config.env, r.config.steps, tuple(r.config.eval_envs)) for r in runs
    }
    assert budgets == {
        ("Mazes7", "Mazes7", 200_000, ("Maze7",)),
        ("Maze11", "Maze11", 150_000, ("Mazes11",)),
        ("Mazes11", "Mazes11", 300_000, ("Maze11",)),
    }
    assert {r.method for r in runs} == {
        "full-ppo",
        "radius-ppo",
        "action-ppo",
        "object-ppo",
        "rad-ppo",
        "full-a2c",
    }
    assert all(r.config.stop is None for r in runs)
    rad = next(r for r in runs if r.method == "rad-ppo")
    assert rad.config.rad_eval_augment is True
    obj = next(r for r in runs if r.method == "object-ppo")
    assert obj.config.observation == {"type": "object", "eta": 1}

    tiny = load_spec(TINY).runs()
    assert len(tiny) == 4 and all(r.config.steps <= 4096 for r in tiny)


def test_precedence_scaling_seeds_and_order(tmp_path):
    spec = write_spec(
        tmp_path / "s.toml",
        """
seeds = [3, 5]
[defaults]
n_envs = 2
stop = 1.0
hyperparams = { n_steps = 64, gamma = 0.9 }
[[experiment]]
env = "Maze7"
steps = 10_000
eval_every = 2048
stop = "env"
[[experiment]]
env = "HoleyGrid"
name = "holey-short"
steps = 5000
methods = ["a2c-fo"]
[[method]]
observation = "radius"
eval_every = 4096
hyperparams = { gamma = 0.5 }
[[method]]
name = "a2c-fo"
observation = "full"
algo = "a2c"
stop = false
hyperparams = { n_steps = 5 }
""",
    )
    runs = load_spec(spec).runs()
    assert [r.key for r in runs] == [
        "Maze7/Maze7__radius-ppo__s3",
        "Maze7/Maze7__full-a2c__s3",
        "holey-short/HoleyGrid__full-a2c__s3",
        "Maze7/Maze7__radius-ppo__s5",
        "Maze7/Maze7__full-a2c__s5",
        "holey-short/HoleyGrid__full-a2c__s5",
    ]  # seed-major: a sweep stopped half-way holds every method with the same seeds
    radius, a2c, holey = runs[:3]
    assert radius.config.eval_every == 4096  # method over experiment
    assert radius.config.hyperparams == {"n_steps": 64, "gamma": 0.5}  # merged key by key
    assert radius.config.stop == get_spec("Maze7").threshold  # "env"
    assert a2c.config.eval_every == 2048 and a2c.config.stop is None
    assert holey.config.stop is None and holey.config.steps == 5000 and holey.config.n_envs == 2
    assert a2c.method == "a2c-fo"

    scaled = load_spec(spec).runs(seeds=1, steps_scale=0.05)
    assert [r.config.seed for r in scaled] == [0, 0, 0]
    assert [r.config.steps for r in scaled] == [500, 500, 250]
    assert scaled[0].config.eval_every == 4096  # evaluation spacing is not scaled
    with pytest.raises(SpecError, match="steps-scale"):
        load_spec(spec).runs(steps_scale=0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "seeds = 2\nstep = 3\n" + BASE.split("\n", 2)[2],
            r"the top level: unknown key 'step'; allowed: .*seeds",
        ),
        (
            BASE.replace("steps = 2048", "step = 2048"),
            r"\[\[experiment\]\] #1: unknown key 'step'; allowed: .*steps",
        ),
        (
            BASE.replace('observation = "full"', 'observation = "full"\nalgo = "dqn"'),
            r"\[\[method\]\] #1, key 'algo': expected one of ppo, a2c, mappo, got 'dqn'",
        ),
        (
            BASE.replace('observation = "radius"', 'observation = "radar"'),
            r"\[\[method\]\] #2, key 'observation': unknown observation type 'radar'",
        ),
        (
            BASE.replace('observation = "full"', 'algo = "ppo"'),
            r"\[\[method\]\] #1: missing key 'observation'",
        ),
        (
            BASE.replace('env = "HoleyGrid"', 'env = "HoleyGrd"'),
            r"unknown environment 'HoleyGrd'.*HoleyGrid",
        ),
        (
            BASE.replace('env = "HoleyGrid"', 'env = "HoleyGrid"\nmethods = ["full-ppo", "fo"]'),
            r"key 'methods': no \[\[method\]\] named 'fo'; the methods are full-ppo, radius-ppo",
        ),
        (BASE.replace("seeds = 2", "seeds = 0"), r"key 'seeds': expected a count >= 1"),
        (BASE.replace("seeds = 2", "seeds = [1, 1]"), r"key 'seeds'.*distinct"),
        (
            BASE.replace("steps = 2048", "steps = -5"),
            r"key 'steps': expected a positive integer, got -5",
        ),
        (
            BASE.replace("steps = 2048", 'steps = 2048\nstop = "yes"'),
            r"key 'stop': expected a return",
        ),
        (
            BASE.replace("n_steps = 256", "n_step = 256"),
            r"'n_step'.* PPO .*n_steps",
        ),
        (
            BASE.replace('observation = "radius"', 'observation = "full"'),
            r"two \[\[method\]\] tables are named 'full-ppo'",
        ),
        (
            BASE.replace('observation = "radius"', 'observation = "full"\nname = "fo2"'),
            r"same run directory 'HoleyGrid/HoleyGrid__full-ppo__s0'",
        ),
        (
            BASE + '[[experiment]]\nenv = "HoleyGrid"\n',
            r"two \[\[experiment\]\] tables are named 'HoleyGrid'",
        ),
        (
            BASE.replace("eval_every = 1024", "eval_every = 1024\nrandom_start = 1"),
            r"key 'random_start': expected true or false",
        ),
        ("seeds = 2\n", r"expected at least one \[\[method\]\] table"),
        ("seeds = [", r"not valid TOML"),
    ],
)
def test_spec_errors_name_the_file_the_key_and_what_is_allowed(tmp_path, text, message):
    path = write_spec(tmp_path / "bad.toml", text)
    with pytest.raises(SpecError, match=message) as err:
        load_spec(path)
    assert str(path) in str(err.value)


def test_spec_errors_through_the_cli(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    path = write_spec(tmp_path / "s.toml", BASE)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--only", "nothing"]) == 2
    assert "matches none of the 4 runs" in capsys.readouterr().err


def test_parse_spec_takes_the_tables_as_a_dict():
    spec = parse_spec(
        {
            "seeds": [4],
            "experiment": [{"env": "HoleyGrid", "steps": 8192}],  # one rollout: 2,048 x 4
            "method": [{"observation": {"type": "object", "eta": 2}}],
        },
        "inline",
    )
    (run,) = spec.runs()
    assert run.key == "HoleyGrid/HoleyGrid__object-ppo__s4" and spec.name == "inline"
    with pytest.raises(SpecError, match=r"^inline: \[\[experiment\]\] #1: missing key 'env'"):
        parse_spec({"experiment": [{}], "method": [{"observation": "full"}]}, "inline")


def test_select_and_dry_run(tmp_path, capsys):
    runs = load_spec(write_spec(tmp_path / "s.toml", BASE)).runs()
    assert [r.key for r in select(runs, ["*radius*"])] == [
        "HoleyGrid/HoleyGrid__radius-ppo__s0",
        "HoleyGrid/HoleyGrid__radius-ppo__s1",
    ]
    assert [r.config.run_name for r in select(runs, ["HoleyGrid/*__s1", "*full-ppo__s0"])] == [
        "HoleyGrid__full-ppo__s0",
        "HoleyGrid__full-ppo__s1",
        "HoleyGrid__radius-ppo__s1",
    ]
    result = run_sweep(tmp_path / "s.toml", tmp_path / "out", dry_run=True)
    assert result.selected == 4 and result.already_done == 0 and not (tmp_path / "out").exists()


def test_run_lock_is_exclusive_until_released(tmp_path):
    a, b = RunLock(tmp_path / ".x.lock"), RunLock(tmp_path / ".x.lock")
    assert a.acquire()
    assert not b.acquire()
    a.release()
    assert b.acquire()
    b.release()


def test_install_moves_a_packed_run_into_place_in_one_step(tmp_path):
    from crop_marl.experiments.sweep_ray import _pack

    src = tmp_path / "src"
    src.mkdir()
    (src / "metrics.csv").write_text("steps\n0\n")
    (src / "done").write_text("x\n")
    dest = tmp_path / "out" / "exp" / "run"
    dest.mkdir(parents=True)
    (dest / "error.txt").write_text("from an interrupted attempt")
    (dest / "config.json").write_text("{}")
    (dest.parent / ".run.incoming123").mkdir()  # left by a sweep killed while installing
    install(_pack(src), dest)
    assert sorted(p.name for p in dest.iterdir()) == ["done", "metrics.csv"]
    install(None, dest, error="Traceback\nValueError: bad\n")
    assert (dest / "error.txt").read_text().endswith("ValueError: bad\n")
    assert [p.name for p in dest.parent.iterdir()] == ["run"]  # no .incoming left behind


# -- sweeps -------------------------------------------------------------------------------------


def test_tiny_spec_end_to_end_and_a_rerun_redoes_nothing(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert main(["sweep", str(TINY), "--out", str(out), "--workers", "2"]) == 0
    dirs = run_dirs(out)
    assert [d.name for d in dirs] == [
        "HoleyGrid__full-ppo__s0",
        "HoleyGrid__full-ppo__s1",
        "HoleyGrid__radius-ppo__s0",
        "HoleyGrid__radius-ppo__s1",
    ]
    assert all(is_finished(d) for d in dirs)
    assert_intact(out)
    resolved = json.loads((out / "spec.json").read_text())
    assert resolved["name"] == "tiny" and len(resolved["runs"]) == 4
    assert resolved["runs"][0]["config"]["hyperparams"] == {"n_steps": 256, "batch_size": 64}
    summary = json.loads((dirs[0] / "summary.json").read_text())
    assert summary["steps"] >= 3072

    stamps = {d: ((d / "done").stat().st_mtime_ns, (d / "metrics.csv").read_bytes()) for d in dirs}
    capsys.readouterr()
    assert main(["sweep", str(TINY), "--out", str(out)]) == 0
    assert "4 finished, 0 to run" in capsys.readouterr().err
    assert stamps == {
        d: ((d / "done").stat().st_mtime_ns, (d / "metrics.csv").read_bytes()) for d in dirs
    }

    # another budget for the same folder: finished runs are kept, and the sweep says so
    capsys.readouterr()
    assert main(["sweep", str(TINY), "--out", str(out), "--steps-scale", "0.5"]) == 0
    err = capsys.readouterr().err
    assert "steps 3072 (planned 1536)" in err and "never redone" in err
    assert stamps == {
        d: ((d / "done").stat().st_mtime_ns, (d / "metrics.csv").read_bytes()) for d in dirs
    }
    assert len(list(out.glob("spec.*.json"))) == 1  # the previous resolved spec is kept
    assert json.loads((out / "spec.json").read_text())["options"]["steps_scale"] == 0.5

    # the report from these run directories has its figures and tables
    assert main(["report", str(out)]) == 0
    report = out / "report"
    assert {p.name for p in report.iterdir()} >= {
        "report.md",
        "curves_HoleyGrid.png",
        "heatmaps_HoleyGrid.png",
    }
    md = (report / "report.md").read_text()
    assert "| Method | Seeds | Validation |" in md and "| **C1**" in md


def test_a_failing_run_is_recorded_the_others_finish_and_the_next_sweep_retries_it(
    tmp_path, capsys
):
    path = write_spec(
        tmp_path / "s.toml",
        BASE.replace("seeds = 2", "seeds = 1")
        + """
[[method]]
observation = "action"
""",
    )
    # validation refuses a bad config before a sweep starts; one that goes bad after it (here:
    # edited in the parsed spec) fails in its worker, which validates again
    spec = load_spec(path)
    methods = list(spec.methods)
    methods[2] = {**methods[2], "hyperparams": {"batch_size": 1}}  # PPO refuses it when built
    spec = dataclasses.replace(spec, methods=tuple(methods))
    out = tmp_path / "out"
    assert run_sweep(spec, out, workers=2).exit_code == 1
    err = capsys.readouterr().err
    assert "1 failed" in err and "HoleyGrid__action-ppo__s0" in err and "error.txt" in err
    bad = out / "HoleyGrid" / "HoleyGrid__action-ppo__s0"
    text = (bad / "error.txt").read_text()
    assert "Traceback" in text and "batch_size" in text
    assert not is_finished(bad)
    assert is_finished(out / "HoleyGrid" / "HoleyGrid__full-ppo__s0")
    assert is_finished(out / "HoleyGrid" / "HoleyGrid__radius-ppo__s0")
    first = (bad / "error.txt").stat().st_mtime_ns

    assert run_sweep(spec, out).exit_code == 1
    assert "2 finished, 1 to run" in capsys.readouterr().err
    assert (bad / "error.txt").stat().st_mtime_ns != first  # cleared and retried


def _survivors(token: str) -> list[int]:
    """Processes whose environment carries ``token``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if token.encode() in (proc / "environ").read_bytes():
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")
def test_sigkill_mid_sweep_then_resume(tmp_path):
    spec = write_spec(tmp_path / "s.toml", BASE.replace("steps = 2048", "steps = 3072"))
    out = tmp_path / "out"
    token = uuid.uuid4().hex
    env = {**os.environ, "CROP_MARL_TEST_TOKEN": token}
    cmd = [
        sys.executable,
        "-m",
        "crop_marl.cli",
        "sweep",
        str(spec),
        "--out",
        str(out),
        "--workers",
        "1",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    finished, running = [], []
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            dirs = run_dirs(out)
            finished = [d for d in dirs if is_finished(d)]
            running = [d for d in dirs if not is_finished(d) and (d / "config.json").exists()]
            if finished and running:
                break
            time.sleep(0.05)
        assert finished and running, "never saw a finished run beside a running one"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        killed_at = time.time()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the workers end with the sweep: nothing writes into the run that was in progress
    t0 = time.monotonic()
    while _survivors(token) and time.monotonic() - t0 < 15:
        time.sleep(0.1)
    assert _survivors(token) == []
    interrupted = running[0]
    assert not is_finished(interrupted)
    assert_intact(out)
    before = {
        d: (
            (d / "done").read_text(),
            (d / "done").stat().st_mtime_ns,
            (d / "metrics.csv").read_bytes(),
        )
        for d in finished
    }

    resume = [*cmd[:-1], "2"]  # resuming with another worker count is fine
    done = subprocess.run(resume, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{len(finished)} finished, {4 - len(finished)} to run" in done.stderr
    # finished runs were not redone
    assert before == {
        d: (
            (d / "done").read_text(),
            (d / "done").stat().st_mtime_ns,
            (d / "metrics.csv").read_bytes(),
        )
        for d in finished
    }
    # the interrupted run was redone from scratch and finished
    assert is_finished(interrupted)
    assert (interrupted / "config.json").stat().st_mtime > killed_at
    rows = read_metrics(interrupted / "metrics.csv")
    assert rows["steps"][0] == 0 and list(rows["steps"]) == sorted(rows["steps"])
    assert all(is_finished(d) for d in run_dirs(out)) and len(run_dirs(out)) == 4
    assert_intact(out)


@pytest.mark.ray
def test_ray_backend_on_a_local_instance(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    code = main(
        [
            "sweep",
            str(TINY),
            "--out",
            str(out),
            "--backend",
            "ray",
            "--workers",
            "2",
            "--seeds",
            "1",
        ]
    )
    assert code == 0, capsys.readouterr().err
    dirs = run_dirs(out)
    assert [d.name for d in dirs] == ["HoleyGrid__full-ppo__s0", "HoleyGrid__radius-ppo__s0"]
    assert all(is_finished(d) for d in dirs)
    assert_intact(out)
    assert not [p for p in (out / "HoleyGrid").iterdir() if ".incoming" in p.name]
    capsys.readouterr()
    assert main(["sweep", str(TINY), "--out", str(out), "--backend", "ray", "--seeds", "1"]) == 0
    assert "2 finished, 0 to run" in capsys.readouterr().err


def test_ray_backend_missing_gives_a_clear_error(tmp_path, monkeypatch, capsys):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert main(["sweep", str(TINY), "--out", str(tmp_path / "o"), "--backend", "ray"]) == 2
    assert "pip install 'crop-marl[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
