"""The ``crop-marl`` command line: envs, render, play, train, evaluate, demo, sweep, report, bench.

``envs`` and the parser itself need only the environment suite; a command that needs an extra
(``train`` for torch and SB3, ``human`` for pygame, …) says which in one line when it is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from .argtypes import positive_int
from .experiments import bench, report, sweep
from .gridworld.observations import make_observation, parse_observation_arg
from .gridworld.parallel_env import GridParallelEnv
from .gridworld.play import play
from .gridworld.registry import get_spec, names
from .gridworld.render import ansi, coverage_rgb, layout_rgb, mosaic, rgb_array
from .rl.choices import ALGO_CHOICES, CRITICS, DETERMINISTIC, VEC_BACKENDS
from .rl.video import EpisodeRecorder, check_video_path, write_video
from .tables import format_table

EXTRAS = {
    "torch": "train",
    "stable_baselines3": "train",
    "supersuit": "train",
    "matplotlib": "train",
    "tensorboard": "train",
    "rich": "train",
    "tqdm": "train",
    "rliable": "train",
    "scipy": "train",
    "PIL": "train",
    "ray": "ray",
    "pygame": "human",
    "imageio": "video",
    "imageio_ffmpeg": "video",
}
"""Top-level module → the extra of pyproject.toml that installs it."""
EXTRA_NAMES = {"train": "training extra", "ray": "ray extra", "human": "human extra"}


def missing_extra(command: str, err: ModuleNotFoundError) -> str | None:
    """The one line that says which extra ``command`` needs, or None if ``err`` is no extra's."""
    extra = EXTRAS.get((err.name or "").split(".")[0])
    if extra is None:
        return None
    what = EXTRA_NAMES.get(extra, f"{extra} extra")
    return f"crop-marl {command} needs the {what}: pip install 'crop-marl[{extra}]'"


def _observation(text: str) -> Any:
    try:
        spec = parse_observation_arg(text)
        make_observation(spec)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return spec


OBS_HELP = (
    "observation: full, radius, action, object, rad, with parameters after ':' "
    "(radius:rho=3, object:eta=2;objects=wall,goal) and '+' to compose (radius+object)"
)


def cmd_envs(args: argparse.Namespace) -> int:
    rows = []
    for name in names():
        spec = get_spec(name)
        distinct = len(set(spec.layouts))
        layouts = f"{len(spec.layouts)} ({distinct} distinct)" if spec.is_pool else "1"
        rows_, cols = spec.layouts[0].shape
        rows.append(
            (
                name,
                spec.paper,
                spec.n_agents,
                f"{rows_}x{cols}",
                layouts,
                spec.max_steps,
                f"{spec.optimal_return:g}",
                ", ".join(spec.evaluate_on),
            )
        )
    columns = ("name", "paper", "agents", "size", "layouts", "max steps", "optimal", "evaluated on")
    print(format_table(columns, rows, "crop_marl environments", right=("agents", "max steps")))
    return 0


def save_png(image: NDArray[np.uint8], path: str | Path) -> Path:
    """Write an RGB array ((rows, cols, 3) uint8) as PNG, creating the folder."""
    import matplotlib.image  # only this command writes PNGs: keep matplotlib out of the others

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, image)
    return path


def cmd_render(args: argparse.Namespace) -> int:
    env = GridParallelEnv(
        args.env,
        observation=args.observation,
        n_agents=args.n_agents,
        random_start=args.random_start,
    )
    core = env.core
    env.reset(seed=args.seed)  # --ansi draws the episode's world, also for a pool's mosaic
    if core.spec.is_pool and args.observation is None:
        count = min(args.count, len(core.layouts))
        image = mosaic([layout_rgb(layout) for layout in core.layouts[:count]], columns=5)
    else:
        image = (
            rgb_array(core.world)
            if args.observation is None
            else coverage_rgb(core.world, core.observation)
        )
    path = save_png(np.ascontiguousarray(image), args.out)
    print(
        f"wrote {path} ({core.spec.name}"
        + (f", {core.observation.describe()})" if args.observation else ")")
    )
    if args.ansi:
        print(ansi(core.world))
    return 0


def _config_from_args(args: argparse.Namespace):
    from .rl.config import RunConfig  # torch: imported by the commands that train or evaluate

    stop = None
    if args.stop is not None:
        try:
            stop = get_spec(args.env).threshold if args.stop == "env" else float(args.stop)
        except ValueError:
            raise ValueError(
                f"--stop takes a return to stop at, or no value, got {args.stop!r}"
            ) from None
    try:
        hyper = json.loads(args.hyperparams) if args.hyperparams else {}
    except json.JSONDecodeError as err:
        raise ValueError(f"--hyperparams is not valid JSON ({err}): {args.hyperparams!r}") from None
    return RunConfig(
        env=args.env,
        observation=args.observation or "full",
        algo=args.algo,
        seed=args.seed,
        steps=args.steps,
        stop=stop,
        n_envs=args.n_envs,
        n_agents=args.n_agents,
        random_start=args.random_start,
        eval_envs=args.eval_env,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_timing=args.eval_timing,
        step_limit=args.step_limit,
        hyperparams=hyper,
        vec=args.vec,
        fast_torch=args.fast_torch,
        trainer=args.trainer,
        deterministic=args.deterministic,
        critic=args.critic,
        shared_parameters=args.shared_parameters,
    )


def print_summary(summary: dict[str, Any], run_dir: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{summary['run_name']}  ({run_dir})")
    table.add_column("env")
    table.add_column("return", justify="right")
    table.add_column("success", justify="right")
    final = summary["final"]
    labels = sorted({k.split("/")[0] for k in final}, key=lambda s: (s != "validation", s))
    for label in labels:
        table.add_row(label, f"{final[f'{label}/return']:.1f}", f"{final[f'{label}/success']:.0%}")
    console = Console()
    console.print(table)
    console.print(
        f"steps {summary['steps']:,}  wall {summary['wall_seconds']:.1f}s  "
        f"train {summary['train_steps_per_second']:.0f} steps/s  "
        f"evaluation {summary['eval_share']:.1%} of wall time  "
        f"steps to {summary['threshold']:g}: "
        + (
            "never"
            if summary["steps_to_threshold"] is None
            else f"{summary['steps_to_threshold']:,.0f}"
        )
    )
    for label, reason in summary.get("skipped_eval_envs", {}).items():
        console.print(f"[yellow]not evaluated on {label}[/]: {reason}")


def cmd_train(args: argparse.Namespace) -> int:
    from .rl.train import train

    config = _config_from_args(args)
    if config.deterministic == "portable":  # before torch's first kernel, which validate runs
        from .rl.determinism import pin_environment

        pin_environment()
    config.validate()
    run_dir = Path(args.out) / config.run_name if args.out_is_parent else Path(args.out)
    summary = train(config, run_dir, progress_bar=not args.no_progress, force=args.force)
    print_summary(summary, run_dir)
    return 0


def cmd_digest(args: argparse.Namespace) -> int:
    from .rl.digest import digest_lines

    for path in args.runs:
        if not Path(path).is_dir():
            raise ValueError(f"RUNS {path!r} is not a folder")
    lines = digest_lines(args.runs)
    if not lines:
        raise ValueError(f"no finished runs under {' '.join(args.runs)}")
    print("\n".join(lines))
    return 0


def _error_line(err: BaseException) -> str:
    from .rl.rundir import fs_error_line

    return fs_error_line(err) if isinstance(err, OSError) and err.filename else str(err)


def _safe_label(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label)


def video_paths(
    video: Path, run_dirs: Sequence[str], envs: Sequence[str]
) -> dict[tuple[str, str], Path]:
    """(run_dir, env) → its video file: ``--video`` itself for one recording; for several,
    ``NAME-<env>.gif`` (one run) or ``NAME-<run>-<env>.gif`` beside it, each file its own
    (runs of one name in different folders are told apart by their folders, ``expA-R``).

    Raises:
        ValueError: two recordings that would still share a file (a run or env given twice).
    """
    from .rl.checks import distinct_stems, path_labels

    pairs = [(r, e) for r in run_dirs for e in envs]
    if len(pairs) == 1:
        return {pairs[0]: video}
    runs = dict(zip(run_dirs, path_labels(run_dirs), strict=True))
    labels = {(r, e): e if len(run_dirs) == 1 else f"{runs[r]}-{e}" for r, e in pairs}
    seen: dict[str, tuple[str, str]] = {}
    for (r, e), label in labels.items() if len(labels) == len(pairs) else []:
        if label in seen:
            raise ValueError(
                f"--video: run {seen[label][0]} on {seen[label][1]} and run {r} on {e} would "
                f"write one file ({label}); give each run and env once"
            )
        seen[label] = (r, e)
    if len(labels) < len(pairs):
        twice = next(p for p in pairs if pairs.count(p) > 1)
        raise ValueError(
            f"--video: run {twice[0]} on {twice[1]} is asked for twice and would write one file "
            "twice; give each run and env once"
        )
    stem = distinct_stems(list(labels.values()), _safe_label)
    return {p: video.with_name(f"{video.stem}-{stem[labels[p]]}{video.suffix}") for p in pairs}


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Each run on each env; a run or env that fails is named with the reason, the rest go on
    (exit status 2 if any failed). ``--video`` records each run's episodes on each env."""
    from .rl.train import evaluate_run, load_run  # torch: imported by the commands that evaluate

    video = check_video_path(args.video) if args.video else None
    videos = video_paths(video, args.run_dir, args.env) if video else {}
    det = None if args.deterministic is None else args.deterministic == "greedy"
    columns = ("env", "episodes", "return", "per agent", "success", "holes", "collisions")
    right = ("episodes", "return", "success", "holes", "collisions")
    failed = 0
    for run_dir in args.run_dir:
        try:
            loaded = load_run(run_dir, trust_pickle=args.trust_pickle)
        except (OSError, ValueError) as err:
            print(f"crop-marl evaluate: error: {_error_line(err)}", file=sys.stderr)
            failed += 1
            continue
        rows = []
        for target in args.env:
            recorder = EpisodeRecorder(args.video_episodes) if video else None
            try:
                result = evaluate_run(
                    run_dir, target, args.episodes, det, args.seed, loaded=loaded, record=recorder
                )
            except (OSError, ValueError) as err:
                print(f"crop-marl evaluate: error: {_error_line(err)}", file=sys.stderr)
                failed += 1
                continue
            per_agent = " ".join(f"{r:.1f}" for r in result.agent_returns)
            rows.append(
                (
                    target,
                    len(result.lengths),
                    f"{result.mean_return:.2f}",
                    per_agent,
                    f"{result.success_rate:.0%}",
                    f"{result.hole_rate:.0%}",
                    f"{result.collisions_per_episode:.2f}",
                )
            )
            if recorder is not None and video is not None:
                path = write_video(recorder.frames(), videos[run_dir, target])
                kept, frames = len(recorder.states), recorder.n_frames
                print(f"wrote {path} ({kept} episode{'s' * (kept != 1)}, {frames} frames)")
        if rows:
            print(format_table(columns, rows, f"evaluation of {run_dir}", right=right))
    return 2 if failed else 0


def cmd_play(args: argparse.Namespace) -> int:
    env = GridParallelEnv(args.env, n_agents=args.n_agents, random_start=args.random_start)
    episodes = play(env, seed=args.seed)
    print(f"played {len(episodes)} episode{'s' * (len(episodes) != 1)}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .experiments.demo import run_demo

    run_demo(Path(args.out), seed=args.seed, steps=args.steps)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crop-marl",
        description="CROP (Compact Reshaped Observation Processing) on holey gridworlds and mazes.",
    )
    parser.add_argument("--version", action="version", version=f"crop-marl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("envs", help="list the registered environments")
    p.set_defaults(func=cmd_envs)

    p = sub.add_parser("render", help="draw an environment (a pool: some of its mazes) to PNG")
    p.add_argument("env", help="registered name or layout file")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument(
        "--observation",
        type=_observation,
        default=None,
        help=OBS_HELP + "; highlights what each agent observes",
    )
    p.add_argument("--n-agents", type=positive_int, default=None)
    p.add_argument("--random-start", action="store_true")
    p.add_argument("--count", type=positive_int, default=10, help="mazes shown for a pool")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ansi", action="store_true", help="also print the map as text")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser(
        "play",
        help="play an environment from the keyboard (arrows / WASD; several agents in turn)",
        description="Arrow keys or W A S D move the agent whose turn it is (framed in yellow); "
        "with several agents each chooses in turn and the env steps once all have. r restarts, "
        "q or Escape quits. Needs pygame: pip install 'crop-marl[human]'.",
    )
    p.add_argument("env", help="registered name or layout file")
    p.add_argument("--n-agents", type=positive_int, default=None)
    p.add_argument("--random-start", action="store_true")
    p.add_argument("--seed", type=int, default=0, help="the first episode's reset seed")
    p.set_defaults(func=cmd_play)

    p = sub.add_parser("train", help="train one run with the paper's protocol")
    p.add_argument("--env", default="HoleyGrid", help="training env (name or layout file)")
    p.add_argument("--observation", type=_observation, default=None, help=OBS_HELP)
    p.add_argument(
        "--algo",
        choices=ALGO_CHOICES,
        default="ppo",
        help="ppo, a2c, or mappo (PPO with --critic state; batched trainer)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=positive_int, default=1_000_000, help="step budget (default 1M)")
    p.add_argument(
        "--stop",
        nargs="?",
        const="env",
        default=None,
        help="stop once Validation Return reaches this (no value: the env's threshold)",
    )
    p.add_argument("--n-envs", type=positive_int, default=4)
    p.add_argument("--n-agents", type=positive_int, default=None)
    p.add_argument("--random-start", action="store_true")
    p.add_argument(
        "--eval-env",
        action="append",
        default=None,
        help="evaluating env, repeatable (default: the registry's), "
        "e.g. Maze11, HoleyGrid:n_agents=4",
    )
    p.add_argument("--eval-every", type=positive_int, default=8192)
    p.add_argument("--eval-episodes", type=positive_int, default=None)
    p.add_argument(
        "--eval-timing",
        choices=["after_update", "before_update"],
        default="after_update",
        help="evaluate after each update (default) or, as the paper's code, at the end of a "
        "rollout before its update",
    )
    p.add_argument(
        "--step-limit",
        choices=["truncate", "terminate"],
        default="truncate",
        help="the step limit truncates (default, bootstrapped) or terminates (the paper's code)",
    )
    p.add_argument(
        "--hyperparams",
        default=None,
        help="JSON overrides, e.g. '{\"learning_rate\": 1e-3}'; learning_rate and ent_coef take "
        'schedules: \'{"learning_rate": {"schedule": "linear", "start": 5e-4, "end": 0}}\'',
    )
    p.add_argument("--out", default="runs", help="folder for the run directory (default runs/)")
    p.add_argument(
        "--exact-out",
        dest="out_is_parent",
        action="store_false",
        help="use --out itself as the run directory (a folder that holds anything but a previous "
        "run's files is refused, never replaced)",
    )
    p.add_argument(
        "--vec",
        choices=VEC_BACKENDS,
        default="supersuit",
        help="vector env: supersuit's stack (reference) or the native one (same results, faster)",
    )
    p.add_argument(
        "--no-fast-torch",
        dest="fast_torch",
        action="store_false",
        help="train with torch's default Adam loop and distribution argument checks (the same "
        "algorithm, slower: crop-marl bench compares train.native_fast_torch.* and train.native.*)",
    )
    p.add_argument(
        "--trainer",
        choices=["sb3", "batched"],
        default="sb3",
        help="sb3: SB3's learn() (the reference); batched: the same PPO/A2C on stacked networks, "
        "the trainer sweeps use to train many runs per process",
    )
    p.add_argument(
        "--deterministic",
        choices=DETERMINISTIC,
        default="off",
        help="off: the same bits on this machine; portable: the same bits on any x86-64 CPU "
        "(torch's and MKL's kernels pinned, no oneDNN; slower, see README)",
    )
    p.add_argument(
        "--critic",
        choices=CRITICS,
        default="observation",
        help="what the critic reads (batched trainer): the actor's observation (default), the "
        "env's state() and the agent's one-hot index (centralised, MAPPO), or the agent's full "
        "observation (asymmetric actor-critic)",
    )
    p.add_argument(
        "--separate-parameters",
        dest="shared_parameters",
        action="store_false",
        help="one actor and critic per agent index instead of one shared network (batched "
        "trainer; the model then acts only with the training agent count)",
    )
    p.add_argument("--force", action="store_true", help="redo a finished run")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_train, out_is_parent=True)

    p = sub.add_parser(
        "digest",
        help="one sha256 per finished run over its metrics (no timings) and policy weights",
        description="Print '<sha256>  <name>' for every finished run under RUNS (a run or a sweep "
        "folder; name: its path under RUNS, e.g. HoleyGrid/HoleyGrid__full-ppo__s0). Two runs "
        "with the same line learned and measured the same bits.",
    )
    p.add_argument("runs", nargs="+", metavar="RUNS", help="run or sweep folders")
    p.set_defaults(func=cmd_digest)

    from .rl.rundir import TRUST_PICKLE_HELP

    p = sub.add_parser("evaluate", help="evaluate finished runs on any envs")
    p.add_argument("run_dir", nargs="+", help="finished run directories (one or more)")
    p.add_argument(
        "--env",
        action="append",
        required=True,
        help="env to evaluate on, repeatable: a name, a layout file, Name:n_agents=4",
    )
    p.add_argument(
        "--episodes", type=positive_int, default=None, help="default: the env's protocol"
    )
    p.add_argument("--actions", dest="deterministic", choices=["greedy", "sampled"], default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="FILE",
        help="record the episodes to FILE.gif (Pillow) or FILE.mp4 (crop-marl[video]); with "
        "several runs or envs, one file each: FILE-<env>.gif, FILE-<run>-<env>.gif (runs of "
        "one name in two folders: FILE-<folder>-<run>-<env>.gif)",
    )
    p.add_argument(
        "--video-episodes",
        type=positive_int,
        default=3,
        help="episodes in the video, the first ones (default 3; a maze protocol plays 100)",
    )
    p.add_argument("--trust-pickle", action="store_true", help=TRUST_PICKLE_HELP)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("demo", help="the paper's headline result in a few minutes")
    p.add_argument("--out", default="demo", help="folder for runs and pictures (default demo/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=positive_int, default=200_000, help="budget per run")
    p.set_defaults(func=cmd_demo)

    for module in (sweep, report, bench):
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ModuleNotFoundError as err:
        line = missing_extra(args.command, err)
        if line is None:
            raise
        print(line, file=sys.stderr)
        return 1
    except (ValueError, OSError) as err:  # bad input, or a filesystem fault (named by path)
        print(f"crop-marl {args.command}: error: {_error_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"crop-marl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["main", "build_parser"]
