"""Run the CROP authors' own code on HoleyGrid and read its TensorBoard logs (issue 22, part 1).

The authors' repository is not part of this project: pass a checkout of it. Their code runs in its
own Python 3.10 venv (``setup.sh``); this script uses only the standard library to drive it, and
reads the logs with TensorBoard's event reader, imported from that venv (``read`` runs itself
there). Commands::

    python run_authors.py run  --checkout CROP --venv VENV --out RUNS [--seeds 32] [--jobs 2]
    python run_authors.py read --venv VENV --out RUNS --csv results.csv
    python run_authors.py check --checkout CROP --venv VENV --out RUNS [--seed 0] [--obs radius]

``run`` trains, for every seed, PPO with Full, Radius, Action and Object through their
``python -m run PPO [CROP <name>] --stop -s SEED -d cpu --path DIR``, one ``--path`` per
observation and seed, interleaved by seed so that a cut leaves each observation with about the
same count. A run with a ``done.json`` (written when their process exits 0) is skipped and a cut
one is started again, so rerunning the same command resumes. Each run gets one torch thread.

Patched (default) or not (``--unpatched``): the patch skips only the video and heatmap figures
their evaluation writes at every evaluation (no logged return comes from them); it is applied to
a scratch copy of the checkout, never to the checkout itself (``scratch_copy``). ``check`` runs
one seed both ways and compares every logged return.

What their logs mean (read from their code, ``algorithm/evaluation.py`` and ``algorithm.py``):
an evaluation every 8,192 steps (2048 steps x 4 envs), and one before training, runs one greedy
episode on each of ``validation`` (the training layout ``Train`` = HoleyGrid), ``evaluation-0``
(``Obstacle`` = HoleyGridShift) and ``evaluation-1`` (``Target`` = HoleyGridTarget), each logged
as ``rewards/<label>``. Their stop rule: training stops at the first evaluation whose validation
return reaches the env's reward threshold, ``round(worst + 0.99 * (best - worst))`` over Train's
reward range (-150, 42), which is 40; when training ends one more evaluation is logged (4 env
steps later, the same policy). That last evaluation is the run's final one.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

#: Observation name here -> the method words of their command line (no words: Full Observation).
OBSERVATIONS: dict[str, list[str]] = {
    "full": [],
    "radius": ["CROP", "Radius"],
    "action": ["CROP", "Action"],
    "object": ["CROP", "Object"],
}
#: Their log folder for each observation: f"{path}/Train/PPO/{' '.join(method[::-1])}/{seed}".
LOG_NAMES: dict[str, str] = {
    "full": "Full Observation",
    "radius": "Radius CROP",
    "action": "Action CROP",
    "object": "Object CROP",
}
TAGS = {
    "validation": "rewards/validation",
    "shift": "rewards/evaluation-0",
    "target": "rewards/evaluation-1",
}
SOLVED = 40.0  #: the training threshold (their stop rule fires at a validation return >= 40)
SHIFT_SOLVED = 38.0  #: the paper's shift threshold: "keeps the goal on the shift"

#: The patch: (file, exact text, replacement). Each text must occur exactly once. It turns off
#: the frame recording, the video and the heatmap figures of every evaluation; the evaluation
#: episodes, their returns and the stop rule are untouched.
PATCH: list[tuple[str, str, str]] = [
    (
        "algorithm/evaluation.py",
        "write_video:bool=True):",
        "write_video:bool=False):",
    ),
    (
        "algorithm/evaluation.py",
        "callback=record_video, **eval_kwargs)",
        "callback=record_video if write_video else None, **eval_kwargs)",
    ),
    (
        "algorithm/evaluation.py",
        "    [self.writer.add_figure(",
        "    if write_video: [self.writer.add_figure(",
    ),
]


def scratch_copy(checkout: Path, dest: Path, patched: bool) -> Path:
    """Copy the authors' checkout (without .git) to ``dest`` and apply ``PATCH`` if asked.

    Raises:
        ValueError: if a patched text is not found exactly once (their code changed).
    """
    marker = dest / (".patched" if patched else ".unpatched")
    if marker.exists():
        return dest
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(checkout, dest, ignore=shutil.ignore_patterns(".git", "results"))
    if patched:
        for rel, old, new in PATCH:
            file = dest / rel
            text = file.read_text()
            if text.count(old) != 1:
                raise ValueError(f"patch: {rel} holds {old!r} {text.count(old)} times, not once")
            file.write_text(text.replace(old, new))
    marker.write_text("")
    return dest


def run_dir(out: Path, obs: str, seed: int) -> Path:
    """The folder one run logs to (their layout below our --path)."""
    return out / f"{obs}_s{seed}" / "Train" / "PPO" / LOG_NAMES[obs] / str(seed)


def is_finished(out: Path, obs: str, seed: int) -> bool:
    """A run is finished when its ``done.json`` exists (written after their process exits 0), or
    when their code saved its model (its last act) and no process still writes the run: a run
    whose runner was stopped while it went on. Such a run gets its ``done.json`` here."""
    base = out / f"{obs}_s{seed}"
    if (base / "done.json").exists():
        return True
    saved = run_dir(out, obs, seed) / "model" / "train.zip"
    if saved.exists() and str(base) not in live_paths():
        (base / "done.json").write_text(json.dumps({"adopted": True}))
        return True
    return False


def live_paths() -> set[str]:
    """The ``--path`` of every process running their ``python -m run`` now (Linux /proc)."""
    paths = set()
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:  # the process ended meanwhile
            continue
        words = [a.decode(errors="replace") for a in args]
        if "run" in words and "--path" in words[:-1] and "-m" in words:
            paths.add(words[words.index("--path") + 1])
    return paths


_SLOT = threading.Lock()


def wait_for_slot(jobs: int, out: Path) -> None:
    """Block until fewer than ``jobs`` of their runs under ``out`` are alive (this runner's or a
    stopped runner's that go on): never more than ``jobs`` at once."""
    while sum(p.startswith(str(out)) for p in live_paths()) >= jobs:
        time.sleep(5)


def run_one(
    code: Path, python: Path, out: Path, obs: str, seed: int, threads: int = 1, jobs: int = 2
) -> str:
    """Train one run of their code; its stdout/stderr go to ``OUT/<obs>_s<seed>/log.txt``."""
    base = out / f"{obs}_s{seed}"
    if is_finished(out, obs, seed):
        return f"{obs} s{seed}: already finished"
    cmd = [str(python), "-m", "run", "PPO", *OBSERVATIONS[obs], "--stop", "-s", str(seed)]
    cmd += ["-d", "cpu", "--path", str(base)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with _SLOT:
        wait_for_slot(jobs, out)
        if is_finished(out, obs, seed):  # again: a stopped runner's run may have ended meanwhile
            return f"{obs} s{seed}: finished by another runner"
        if str(base) in live_paths():
            return f"{obs} s{seed}: still running under another runner, left to it"
        if base.exists():  # a cut run: start it again from scratch (their seed picks the folder)
            shutil.rmtree(base)
        base.mkdir(parents=True)
        start = time.monotonic()
        log = open(base / "log.txt", "w")  # noqa: SIM115 (open for the whole run, closed below)
        proc = subprocess.Popen(cmd, cwd=code, stdout=log, stderr=subprocess.STDOUT, env=env)
        while str(base) not in live_paths() and proc.poll() is None:  # until it counts as alive
            time.sleep(0.2)
    proc.wait()
    log.close()
    wall = time.monotonic() - start
    if proc.returncode != 0:
        return f"{obs} s{seed}: FAILED rc={proc.returncode} after {wall:.0f}s, see {base}/log.txt"
    (base / "done.json").write_text(json.dumps({"cmd": cmd, "wall_s": round(wall, 1)}))
    return f"{obs} s{seed}: done in {wall:.0f}s"


def plan(
    seeds: list[int], observations: list[str], favour: str | None = None
) -> list[tuple[str, int]]:
    """Seed-major order: every observation's seed k before any seed k+1. With ``favour``, every
    other run is that observation's next seed and the runs between them are the others' in
    seed-major order (for a short session: the favoured one gets about half the runs)."""
    if favour is None:
        return [(obs, seed) for seed in seeds for obs in observations]
    mine = [(favour, s) for s in seeds] if favour in observations else []
    rest = [(o, s) for s in seeds for o in observations if o != favour]
    merged = [x for pair in zip(mine, rest, strict=False) for x in pair]
    n = min(len(mine), len(rest))
    return merged + mine[n:] + rest[n:]


# --- reading (runs inside the authors' venv, which has tensorboard) --------------------------


def read_scalars(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every ``rewards/*`` scalar of the event files in ``logdir`` as (step, value), by step."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {
        tag: sorted((int(e.step), float(e.value)) for e in acc.Scalars(tag))
        for tag in acc.Tags()["scalars"]
        if tag.startswith("rewards/")
    }


def summarize(scalars: dict[str, list[tuple[int, float]]]) -> dict[str, float | int | None]:
    """One run's figures from its scalars.

    Returns:
        ``steps_to_40``: the step of the first validation return >= 40 (None if never);
        ``final_validation``, ``final_shift``, ``final_target``: the values at the last logged
        step (the evaluation written when training ended); ``final_step``; ``keeps_goal``:
        1 if ``final_shift`` >= 38 else 0.
    """
    val = scalars[TAGS["validation"]]
    steps_to_40 = next((s for s, v in val if v >= SOLVED), None)
    final = {k: scalars[tag][-1][1] for k, tag in TAGS.items()}
    return {
        "steps_to_40": steps_to_40,
        "final_step": val[-1][0],
        "final_validation": final["validation"],
        "final_shift": final["shift"],
        "final_target": final["target"],
        "keeps_goal": int(final["shift"] >= SHIFT_SOLVED),
    }


CSV_FIELDS = [
    "seed",
    "observation",
    "steps_to_40",
    "final_step",
    "final_validation",
    "final_shift",
    "final_target",
    "keeps_goal",
]


def read_all(out: Path) -> list[dict[str, object]]:
    """The finished runs under ``out`` as CSV rows, sorted by observation then seed."""
    rows = []
    for obs in OBSERVATIONS:
        for base in sorted(out.glob(f"{obs}_s*")):
            seed = int(base.name.rsplit("_s", 1)[1])
            if not is_finished(out, obs, seed):
                continue
            rows.append(
                {
                    "seed": seed,
                    "observation": obs,
                    **summarize(read_scalars(run_dir(out, obs, seed))),
                }
            )
    rows.sort(key=lambda r: (list(OBSERVATIONS).index(str(r["observation"])), int(r["seed"])))  # type: ignore[arg-type]
    return rows


def write_csv(rows: list[dict[str, object]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r[k] is None else r[k]) for k in CSV_FIELDS})


# --- commands --------------------------------------------------------------------------------


def in_venv(venv: Path, argv: list[str]) -> int:
    """Rerun this script with the venv's python (for the commands that need tensorboard)."""
    return subprocess.run([str(venv / "bin" / "python"), __file__, *argv]).returncode


def cmd_run(a: argparse.Namespace) -> int:
    code = scratch_copy(
        Path(a.checkout),
        Path(a.out) / ("code_patched" if not a.unpatched else "code_unpatched"),
        not a.unpatched,
    )
    out = Path(a.out) / ("patched" if not a.unpatched else "unpatched")
    python = Path(a.venv) / "bin" / "python"
    todo = [
        (o, s)
        for o, s in plan(list(range(a.first_seed, a.first_seed + a.seeds)), a.obs, a.favour)
        if not is_finished(out, o, s)
    ]
    print(f"{len(todo)} runs to do under {out}", flush=True)

    def one(task: tuple[str, int]) -> None:
        msg = run_one(code, python, out, *task, jobs=a.jobs)
        print(time.strftime("%H:%M:%S"), msg, flush=True)

    with ThreadPoolExecutor(a.jobs) as pool:
        list(pool.map(one, todo))
    return 0


def cmd_check(a: argparse.Namespace) -> int:
    """One seed patched and unpatched, in parallel; then compare every logged rewards/* scalar."""
    python = Path(a.venv) / "bin" / "python"
    base = Path(a.out)
    jobs = []
    for patched in (True, False):
        code = scratch_copy(
            Path(a.checkout), base / ("code_patched" if patched else "code_unpatched"), patched
        )
        jobs.append((code, base / ("check_patched" if patched else "check_unpatched")))
    with ThreadPoolExecutor(2) as pool:
        for msg in pool.map(lambda j: run_one(j[0], python, j[1], a.obs, a.seed), jobs):
            print(msg, flush=True)
    return in_venv(Path(a.venv), ["compare", str(base), a.obs, str(a.seed)])


def cmd_compare(a: argparse.Namespace) -> int:
    base = Path(a.out)
    p = read_scalars(run_dir(base / "check_patched", a.obs, a.seed))
    u = read_scalars(run_dir(base / "check_unpatched", a.obs, a.seed))
    tags = sorted(set(p) | set(u))
    same = all(p.get(t) == u.get(t) for t in tags)
    n = sum(len(v) for v in p.values())
    result = {
        "observation": a.obs,
        "seed": a.seed,
        "tags": tags,
        "values": n,
        "identical": same,
        "patched": summarize(p),
        "unpatched": summarize(u),
    }
    (base / "check.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0 if same else 1


def cmd_read(a: argparse.Namespace) -> int:
    if "tensorboard" not in sys.modules and not _has_tensorboard():
        return in_venv(Path(a.venv), sys.argv[1:])
    rows = read_all(Path(a.out) / a.which)
    write_csv(rows, Path(a.csv))
    print(f"{len(rows)} runs -> {a.csv}")
    return 0


def _has_tensorboard() -> bool:
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--checkout", required=True)
    r.add_argument("--venv", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--seeds", type=int, default=32)
    r.add_argument("--first-seed", type=int, default=0)
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--obs", nargs="+", default=list(OBSERVATIONS), choices=list(OBSERVATIONS))
    r.add_argument("--unpatched", action="store_true")
    r.add_argument("--favour", choices=list(OBSERVATIONS), help="give this one every other run")
    c = sub.add_parser("check")
    c.add_argument("--checkout", required=True)
    c.add_argument("--venv", required=True)
    c.add_argument("--out", required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--obs", default="radius", choices=list(OBSERVATIONS))
    cp = sub.add_parser("compare")
    cp.add_argument("out")
    cp.add_argument("obs")
    cp.add_argument("seed", type=int)
    rd = sub.add_parser("read")
    rd.add_argument("--venv", required=True)
    rd.add_argument("--out", required=True)
    rd.add_argument("--which", default="patched")
    rd.add_argument("--csv", required=True)
    a = p.parse_args(argv)
    return {"run": cmd_run, "check": cmd_check, "compare": cmd_compare, "read": cmd_read}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
