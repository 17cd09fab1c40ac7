"""MARL libraries side by side on HoleyGrid_2a: the curves figure and the table of the report.

    python examples/marl_libraries_report.py package RUNS CSV_DIR   # this package's rows (minutes)
    python examples/marl_libraries_report.py report CSV_DIR OUT     # figure and table

Every row trains on HoleyGrid_2a (two agents) for the same budget, FRAMES env-agent frames (env
steps × agents), with Radius or Full observations, and is logged as one CSV per run,
``<library>_<algorithm>_<observation>_s<seed>.csv`` with columns ``frames, return``: the mean
episode return over agents of the episodes that the training policy (stochastic) finished in an
iteration. The library rows come from the examples (``--csv``): ``benchmarl_mappo.py``,
``torchrl_ppo.py``, ``rllib_ppo.py``. ``package`` trains this package's batched PPO rows and
exports their ``rollout/ep_rew_mean`` the same way (SB3's mean over the last 100 finished
episodes, agent-mean), with the greedy Validation Return beside it as ``validation``.

``report`` writes ``curves.png`` (mean over seeds, thick; each seed, thin) and ``table.md``:
final return (the last logged value of each seed; mean ± 95% t-interval over seeds) and steps to
40 (the first frames at which the mean over seeds reached 40; — if it never did).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

FRAMES = 50_000
ENV = "HoleyGrid_2a"
THRESHOLD = 40.0
NAME = re.compile(
    r"(?P<library>[a-z]+)_(?P<algorithm>[a-z0-9]+)_(?P<observation>[a-z]+)_s(?P<seed>\d+)"
)
LIBRARIES = {
    "benchmarl": "BenchMARL",
    "rllib": "RLlib",
    "torchrl": "TorchRL",
    "package": "crop_marl",
}
ALGORITHMS = {
    ("benchmarl", "mappo"): "MAPPO",
    ("benchmarl", "ippo"): "IPPO",
    ("benchmarl", "mappo64e0"): "MAPPO, 64×64, 8 epochs",
    ("benchmarl", "mappo64e01"): "MAPPO, 64×64, 8 epochs, entropy 0.01",
    ("benchmarl", "ippo64e01"): "IPPO, 64×64, 8 epochs, entropy 0.01",
    ("rllib", "ppo"): "PPO, a policy per agent",
    ("torchrl", "ppo"): "PPO, shared parameters",
    ("package", "ppo"): "batched PPO, SB3's defaults",
    ("package", "ppobatch"): "batched PPO, 8 epochs of 2,500-step batches, entropy 0.01",
    ("package", "ppobatchent0"): "batched PPO, 8 epochs of 2,500-step batches",
    ("package", "mappo"): "batched MAPPO, SB3's defaults",
}
OBSERVATIONS = {"radius": "Radius", "full": "Full"}
# the examples' and this package's configurations as documented; the others (dashed) are the
# variants the report compares them with
MAIN = {
    ("benchmarl", "mappo"),
    ("benchmarl", "ippo"),
    ("rllib", "ppo"),
    ("torchrl", "ppo"),
    ("package", "ppo"),
    ("package", "mappo"),
}


# this package's rows: SB3's PPO defaults (a rollout of 2048 steps × 4 copies × 2 agents = 16,384
# frames, 10 epochs of minibatches of 64), and the batch the library rows use (2,500 env steps, 8
# epochs of minibatches of 500 env steps = 1,000 agent transitions, entropy bonus 0.01), and that
# batch without the entropy bonus (SB3's default 0); and MAPPO (its critic on state() and the
# agent's index) with SB3's PPO defaults
BATCH = {"n_steps": 625, "n_epochs": 8, "batch_size": 1000}
PACKAGE = {"ppo": {}, "ppobatch": {**BATCH, "ent_coef": 0.01}, "ppobatchent0": BATCH, "mappo": {}}


def package_rows(
    runs: Path, csv_dir: Path, seeds: int = 3, frames: int = FRAMES, rows: list[str] | None = None
) -> None:
    """Train this package's rows (:data:`PACKAGE`, or those named in ``rows``; both observations,
    ``seeds`` seeds each, the batched trainer, ``frames`` env-agent frames) into ``runs``
    (resumable) and export their curves to ``csv_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from crop_marl.rl.batched import train_batch
    from crop_marl.rl.train import RunConfig

    csv_dir.mkdir(parents=True, exist_ok=True)
    chosen = {name: h for name, h in PACKAGE.items() if rows is None or name in rows}
    for (algo, hyperparams), observation in itertools.product(chosen.items(), OBSERVATIONS):
        rollout = hyperparams.get("n_steps", 2048) * 4 * 2
        configs = [
            RunConfig(
                env=ENV,
                observation=observation,
                steps=frames - frames % rollout,
                seed=s,
                trainer="batched",
                algo="mappo" if algo == "mappo" else "ppo",  # MAPPO: its critic reads state()
                hyperparams=hyperparams,
            )
            for s in range(seeds)
        ]
        dirs = [runs / algo / c.run_name for c in configs]
        train_batch(configs, dirs)
        for config, run_dir in zip(configs, dirs, strict=True):
            events = EventAccumulator(str(next((run_dir / "tb").iterdir())))
            events.Reload()
            train = {e.step: e.value for e in events.Scalars("rollout/ep_rew_mean")}
            greedy = {e.step: e.value for e in events.Scalars("eval/validation/return")}
            out = csv_dir / f"package_{algo}_{observation}_s{config.seed}.csv"
            with out.open("w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(["frames", "return", "validation"])
                for step in sorted(train):
                    # the last greedy evaluation at or before this rollout's end
                    before = [s for s in greedy if s <= step]
                    writer.writerow([step, train[step], greedy[max(before)] if before else ""])


def read_curves(csv_dir: Path) -> dict[tuple[str, str, str], dict[int, list[tuple[int, float]]]]:
    """{(library, algorithm, observation): {seed: [(frames, return), …]}} from ``csv_dir``."""
    curves: dict = defaultdict(dict)
    for path in sorted(csv_dir.glob("*.csv")):
        m = NAME.fullmatch(path.stem)
        if not m:
            continue
        with path.open() as f:
            rows = [(int(r["frames"]), float(r["return"])) for r in csv.DictReader(f)]
        key = (m["library"], m["algorithm"], m["observation"])
        curves[key][int(m["seed"])] = [(fr, ret) for fr, ret in rows if not math.isnan(ret)]
    return dict(curves)


def t_interval(values: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95% t-interval (nan half-width for one value)."""
    from scipy import stats

    a = np.asarray(values, dtype=float)
    if len(a) < 2:
        return float(a.mean()), math.nan
    half = stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a))
    return float(a.mean()), float(half)


def mean_curve(seeds: dict[int, list[tuple[int, float]]], grid: np.ndarray) -> np.ndarray:
    """(seeds, len(grid)): each seed's last logged return at or before each grid point (nan
    before its first)."""
    out = np.full((len(seeds), len(grid)), np.nan)
    for i, rows in enumerate(seeds.values()):
        frames = np.array([f for f, _ in rows])
        values = np.array([v for _, v in rows])
        idx = np.searchsorted(frames, grid, side="right") - 1
        out[i, idx >= 0] = values[idx[idx >= 0]]
    return out


def steps_to(seeds: dict[int, list[tuple[int, float]]], threshold: float) -> int | None:
    """The first logged frames at which the mean over seeds reached ``threshold``."""
    grid = np.array(sorted({f for rows in seeds.values() for f, _ in rows}))
    values = mean_curve(seeds, grid)
    ok = ~np.isnan(values).any(0) & (values.mean(0) >= threshold)
    return int(grid[ok.argmax()]) if ok.any() else None


def order(key: tuple[str, str, str]) -> tuple[int, int, int]:
    library, algorithm, observation = key
    return (
        list(OBSERVATIONS).index(observation),
        list(LIBRARIES).index(library),
        list(ALGORITHMS).index((library, algorithm)),
    )


def table(curves) -> str:
    lines = [
        "| library | algorithm | observation | seeds | frames | final return (mean ± 95% CI) "
        "| steps to 40 |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in sorted(curves, key=order):
        library, algorithm, observation = key
        seeds = curves[key]
        finals = [rows[-1][1] for rows in seeds.values()]
        frames = sorted({rows[-1][0] for rows in seeds.values()})
        mean, half = t_interval(finals)
        ci = f"{mean:.1f} ± {half:.1f}" if not math.isnan(half) else f"{mean:.1f}"
        reached = steps_to(seeds, THRESHOLD)
        lines.append(
            f"| {LIBRARIES[library]} | {ALGORITHMS[(library, algorithm)]} "
            f"| {OBSERVATIONS[observation]} | {len(seeds)} | {'/'.join(f'{f:,}' for f in frames)} "
            f"| {ci} | {f'{reached:,}' if reached else '—'} |"
        )
    lines += [
        "",
        "Each seed's final return (seed: return):",
        "",
        "| library | algorithm | observation | seeds' finals |",
        "|---|---|---|---|",
    ]
    for key in sorted(curves, key=order):
        finals = ", ".join(f"{s}: {rows[-1][1]:.1f}" for s, rows in sorted(curves[key].items()))
        lines.append(
            f"| {LIBRARIES[key[0]]} | {ALGORITHMS[key[:2]]} | {OBSERVATIONS[key[2]]} | {finals} |"
        )
    return "\n".join(lines) + "\n"


def figure(curves, out: Path, frames: int = FRAMES) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(OBSERVATIONS), figsize=(12, 5.5), sharey=True)
    colors = dict(zip(ALGORITHMS, plt.get_cmap("tab20").colors, strict=False))
    handles = {}
    for ax, observation in zip(axes, OBSERVATIONS, strict=True):
        for key in sorted(curves, key=order):
            if key[2] != observation:
                continue
            seeds = curves[key]
            grid = np.array(sorted({f for rows in seeds.values() for f, _ in rows}))
            values = mean_curve(seeds, grid)
            label = f"{LIBRARIES[key[0]]} {ALGORITHMS[key[:2]]}"
            color = colors[key[:2]]
            style = "-" if key[:2] in MAIN else "--"
            (handles[label],) = ax.plot(grid, np.nanmean(values, 0), style, color=color, lw=2)
            if len(seeds) > 1:  # each seed thin: with 3 seeds a t-band spans most of the axis
                ax.plot(grid, values.T, style, color=color, lw=0.7, alpha=0.4)
        ax.axhline(THRESHOLD, color="grey", ls=":", lw=1)
        ax.set_title(f"{ENV}, {OBSERVATIONS[observation]}")
        ax.set_xlabel("env-agent frames")
        ax.set_xlim(0, frames)
        ax.set_ylim(-110, 50)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean training episode return (agent-mean)")
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=3, fontsize=8)
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("package", help="train this package's rows and export their curves")
    p.add_argument("runs", type=Path)
    p.add_argument("csv_dir", type=Path)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=FRAMES, help="env-agent frames per run")
    p.add_argument("--rows", nargs="+", choices=list(PACKAGE), help="only these rows")
    r = sub.add_parser("report", help="curves.png and table.md from the CSVs")
    r.add_argument("csv_dir", type=Path)
    r.add_argument("out", type=Path)
    r.add_argument("--frames", type=int, default=FRAMES, help="the budget: the x axis's end")
    args = parser.parse_args()
    if args.command == "package":
        package_rows(args.runs, args.csv_dir, args.seeds, args.frames, args.rows)
        return
    curves = read_curves(args.csv_dir)
    if not curves:
        raise SystemExit(f"error: no curve CSVs in {args.csv_dir}")
    args.out.mkdir(parents=True, exist_ok=True)
    figure(curves, args.out / "curves.png", args.frames)
    (args.out / "table.md").write_text(table(curves))
    print(table(curves))


if __name__ == "__main__":
    main()
