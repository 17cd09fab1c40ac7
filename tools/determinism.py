"""What portable determinism costs and what it pins, measured on this machine.

    PYTHONPATH=. python tools/determinism.py --out /tmp/det > results.md

Each row trains the same fixed workload in a fresh process: one SB3 PPO run (HoleyGrid, Full,
4,096 steps) and a batch of two batched PPO runs (Mazes7, Full, 8,192 steps each). Two tables:

- **cost**: ``deterministic = "off"`` with one setting of portable mode at a time, then all of
  them (``portable``); training steps per CPU-second (``time.process_time``, so a loaded machine
  skews it less than wall time), each row repeated ``--repeat`` times, interleaved;
- **kernel paths**: the digests (:mod:`crop_marl.rl.digest`) of the workload's three runs under
  environments that make torch, MKL, oneDNN and numpy take the kernels of another CPU (as far as
  one CPU can: a kernel path it lacks cannot be taken), in both modes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

SB3_STEPS = 4096
BATCH_STEPS = 8192

COST_ROWS: list[tuple[str, dict[str, str], dict[str, bool]]] = [
    ("off (as installed)", {}, {}),
    ("ATEN_CPU_CAPABILITY=default", {"ATEN_CPU_CAPABILITY": "default"}, {}),
    ("MKL_CBWR=COMPATIBLE", {"MKL_CBWR": "COMPATIBLE"}, {}),
    ("torch.backends.mkldnn.enabled = False", {}, {"mkldnn_off": True}),
    ("torch.use_deterministic_algorithms(True)", {}, {"deterministic_algorithms": True}),
    ("portable (all of the above, 1 thread)", {}, {"portable": True}),
]

PATH_ROWS: list[tuple[str, dict[str, str]]] = [
    ("as installed", {}),
    ("ATEN_CPU_CAPABILITY=default", {"ATEN_CPU_CAPABILITY": "default"}),
    ("ATEN_CPU_CAPABILITY=avx2", {"ATEN_CPU_CAPABILITY": "avx2"}),
    ("MKL_CBWR=AVX2", {"MKL_CBWR": "AVX2"}),
    ("MKL_CBWR=AVX", {"MKL_CBWR": "AVX"}),
    ("MKL_CBWR=SSE4_2", {"MKL_CBWR": "SSE4_2"}),
    ("MKL_CBWR=COMPATIBLE", {"MKL_CBWR": "COMPATIBLE"}),
    ("MKL_ENABLE_INSTRUCTIONS=SSE4_2", {"MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}),
    ("ONEDNN_MAX_CPU_ISA=SSE41", {"ONEDNN_MAX_CPU_ISA": "SSE41"}),
    ("NPY_DISABLE_CPU_FEATURES=AVX2,FMA3", {"NPY_DISABLE_CPU_FEATURES": "AVX2 FMA3"}),
]

PINNED = ("ATEN_CPU_CAPABILITY", "MKL_CBWR")


def child(out: Path, switches: dict[str, bool]) -> None:
    """Train the workload into ``out`` in this process; print steps, CPU seconds and digests."""
    from crop_marl.rl import determinism
    from crop_marl.rl.batched import train_batch
    from crop_marl.rl.config import RunConfig
    from crop_marl.rl.digest import run_digest
    from crop_marl.rl.train import train

    portable = switches.get("portable", False)
    if not portable and switches:  # one of portable mode's in-process switches alone
        import torch

        def apply_one(config: RunConfig) -> None:
            torch.set_num_threads(config.threads)
            torch.backends.mkldnn.enabled = not switches.get("mkldnn_off", False)
            torch.use_deterministic_algorithms(switches.get("deterministic_algorithms", False))

        determinism.apply = apply_one  # both trainers call determinism.apply(config)
    mode = "portable" if portable else "off"
    if portable:
        determinism.pin_environment()
    sb3 = RunConfig(
        env="HoleyGrid",
        steps=SB3_STEPS,
        n_envs=2,
        eval_every=2048,
        hyperparams={"n_steps": 256, "batch_size": 64},
        vec="native",
        deterministic=mode,
    )
    batch = [
        RunConfig(
            env="Mazes7",
            steps=BATCH_STEPS,
            eval_every=4096,
            vec="native",
            trainer="batched",
            seed=s,
            deterministic=mode,
        )
        for s in (0, 1)
    ]
    t0 = time.process_time()
    train(sb3, out / "sb3")
    t1 = time.process_time()
    train_batch(batch, [out / f"batched{s}" for s in (0, 1)], device="cpu")
    t2 = time.process_time()
    print(
        json.dumps(
            {
                "sb3_rate": SB3_STEPS / (t1 - t0),
                "batched_rate": 2 * BATCH_STEPS / (t2 - t1),
                "digests": [run_digest(out / n) for n in ("sb3", "batched0", "batched1")],
            }
        )
    )


def spawn(out: Path, env: dict[str, str], switches: dict[str, bool]) -> dict:
    environ = {k: v for k, v in os.environ.items() if k not in PINNED}
    environ.update(env)
    args = [sys.executable, __file__, "--child", str(out), "--switches", json.dumps(switches)]
    done = subprocess.run(args, env=environ, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"child {env} {switches} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def cpu_line() -> str:
    model, flags = "unknown", []
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name") and model == "unknown":
            model = line.split(":", 1)[1].strip()
        if line.startswith("flags") and not flags:
            flags = [f for f in line.split(":", 1)[1].split() if f.startswith(("avx", "fma"))]
    return f"{model} ({' '.join(flags)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="scratch folder for the runs")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--switches", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, json.loads(args.switches))
        return
    if args.out is None:
        parser.error("--out is required")
    import torch

    print(f"CPU: {cpu_line()}; torch {torch.__version__}, 1 thread; workload: SB3 PPO HoleyGrid")
    print(f"Full {SB3_STEPS:,} steps + batched PPO Mazes7 Full 2 x {BATCH_STEPS:,} steps.\n")
    rates: dict[str, list[tuple[float, float]]] = {name: [] for name, _, _ in COST_ROWS}
    digests: dict[str, list[str]] = {}
    n = 0
    for _ in range(args.repeat):
        for name, env, switches in COST_ROWS:
            n += 1
            result = spawn(args.out / f"cost{n}", env, switches)
            rates[name].append((result["sb3_rate"], result["batched_rate"]))
            digests.setdefault(name, result["digests"])
    base_sb3 = min(r[0] for r in rates[COST_ROWS[0][0]])
    base_bat = min(r[1] for r in rates[COST_ROWS[0][0]])
    print("| setting | SB3 steps/CPU-s | batched steps/CPU-s | vs off | digests (SB3, batched) |")
    print("|---|---:|---:|---:|---|")
    for name, _, _ in COST_ROWS:
        sb3 = min(r[0] for r in rates[name])  # the slower of the repeats: each is noisy
        bat = min(r[1] for r in rates[name])
        rel = f"{sb3 / base_sb3:.2f}, {bat / base_bat:.2f}"
        short = ", ".join(d[:8] for d in digests[name])
        print(f"| {name} | {sb3:,.0f} | {bat:,.0f} | {rel} | {short} |")
    print("\nKernel paths of other CPUs, simulated by environment (digest prefixes):\n")
    print("| environment | off | portable |")
    print("|---|---|---|")
    for name, env in PATH_ROWS:
        n += 1
        off = spawn(args.out / f"path{n}", env, {})["digests"]
        n += 1
        port = spawn(args.out / f"path{n}", env, {"portable": True})["digests"]
        print(f"| {name} | {', '.join(d[:8] for d in off)} | {', '.join(d[:8] for d in port)} |")


if __name__ == "__main__":
    main()
