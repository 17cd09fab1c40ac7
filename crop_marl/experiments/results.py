"""Results of runs, read back from their directories, and the statistics reports draw from them.

Everything here reads only what :func:`crop_marl.rl.train.train` saved (config.json, metrics.csv,
summary.json, the ``done`` marker, an ``error.txt`` a sweep left; through
:class:`crop_marl.rl.rundir.RunDir`) and is pure numpy afterwards, so the claim checker and the
tests can build :class:`RunData` tables of their own. A run that cannot be read is named with the
reason and left out; the others are read on.

Conventions:

- A *final* value is a run's last evaluation row (for a run that stopped early, the one at which
  it stopped).
- *Held* curves: a run's value at step x is its last evaluation at or before x; after its last
  evaluation it holds that value up to the experiment's last evaluation step, so means over seeds
  stay defined when runs stop early or evaluate at other steps.
- Confidence intervals are two-sided 95% Student-t intervals over seeds (none for one seed).
- Steps to a threshold: the first evaluation step at which the Validation Return reached it;
  ``inf`` for a run that never did, so a median over seeds is ``inf`` ("never") when at least half
  of them never did.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..gridworld.registry import get_spec
from ..rl.rundir import RunDir
from ..rl.rundir import read_metrics as read_metrics  # re-exported: the file format is RunDir's

VALIDATION = "validation"

# two-sided 95% Student-t critical values t_{0.975, df}, df = 1..30
_T975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)  # fmt: skip


def t_critical(df: int) -> float:
    """t_{0.975, df}: the half-width factor of a two-sided 95% interval (no scipy needed).

    Exact table for df <= 30, the Cornish-Fisher expansion beyond (error < 1e-4).

    Raises:
        ValueError: ``df < 1``.
    """
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / df + g2 / df**2 + g3 / df**3 + g4 / df**4


def mean_ci(values: Sequence[float] | NDArray[Any], axis: int = 0) -> tuple[Any, Any]:
    """Mean and the half-width of its 95% t-interval along ``axis`` (NaN half-width for n < 2)."""
    a = np.asarray(values, dtype=float)
    n = a.shape[axis]
    if n == 0:
        nan = np.full(np.delete(a.shape, axis), np.nan)
        return nan, nan.copy()
    mean = a.mean(axis=axis)
    if n < 2:
        return mean, np.full_like(np.asarray(mean, dtype=float), np.nan)
    half = t_critical(n - 1) * a.std(axis=axis, ddof=1) / math.sqrt(n)
    return mean, half


def _binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


def _bisect(f: Any, lo: float = 0.0, hi: float = 1.0) -> float:
    """The root of an increasing ``f`` on [lo, hi] to ~1e-12 (60 halvings)."""
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return (lo + hi) / 2


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper–Pearson) ``level`` interval of a success probability from k of n.

    The lower bound is the p at which P(X >= k) = α/2, the upper the p at which P(X <= k) = α/2;
    0 and 1 when k is 0 or n. No scipy needed.

    Raises:
        ValueError: not 0 <= k <= n, n >= 1 and 0 < level < 1.
    """
    if not (isinstance(n, int) and n >= 1 and isinstance(k, int) and 0 <= k <= n):
        raise ValueError(f"need integers 0 <= k <= n and n >= 1, got k={k!r}, n={n!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    alpha = 1 - level
    low = 0.0 if k == 0 else _bisect(lambda p: (1 - _binomial_cdf(k - 1, n, p)) - alpha / 2)
    high = 1.0 if k == n else _bisect(lambda p: alpha / 2 - _binomial_cdf(k, n, p))
    return low, high


@dataclass
class RunData:
    """One run as the reports see it.

    Attributes:
        experiment: the sweep's experiment (the run directory's parent folder).
        method: the run's method label (``radius-ppo``).
        seed, env: its seed and training env.
        metrics: column → (evaluations,) values; ``steps`` and ``validation/return`` always,
            ``<eval label>/return`` etc. for each evaluating env.
        budget: its step budget (config ``steps``).
        stop: its early-stop return (None: no early stop).
        eval_labels: the evaluating envs it was evaluated on, in order.
        observation: the observation's description (``object(eta=1,objects=...)``).
        observation_params: the training observation as data (``observations.observation_params``);
            None for runs written before config.json recorded it.
        targets: label → what config.json recorded about each env the run is evaluated on
            (``validation`` included: env, threshold, episodes, ...); empty for older runs.
        rad_eval_augment: whether RAD observations were augmented in evaluation.
        threshold: the training env's "solved" bar.
        finished: it has its ``done`` marker.
        summary: its summary.json (finished runs).
        run_dir: where it was read from (None for synthetic data).
        error: the last line of its error.txt, if any.
        config: its saved RunConfig fields (n_envs, eval_every, hyperparams, ...).
        trainer: what trained it: ``sb3`` or ``batched``.
        batch_size: how many runs trained together in its process (1 under SB3); a batched run's
            ``wall_seconds`` is its whole batch's, shared by them.
        versions: what config.json recorded it was made with (python, platform, cpu, packages);
            empty for runs that recorded none.
    """

    experiment: str
    method: str
    seed: int
    env: str
    metrics: dict[str, NDArray[np.float64]]
    budget: int = 0
    stop: float | None = None
    eval_labels: tuple[str, ...] = ()
    observation: str = ""
    observation_params: Any = None
    targets: dict[str, dict[str, Any]] = field(default_factory=dict)
    rad_eval_augment: bool = True
    threshold: float = math.nan
    finished: bool = True
    summary: dict[str, Any] = field(default_factory=dict)
    run_dir: Path | None = None
    error: str | None = None
    config: dict[str, Any] = field(default_factory=dict)
    trainer: str = "sb3"
    batch_size: int = 1
    versions: dict[str, str] = field(default_factory=dict)

    @property
    def wall_per_run(self) -> float:
        """Seconds of wall time this run cost: its wall time over the runs it trained beside."""
        return float(self.summary.get("wall_seconds", math.nan)) / self.batch_size

    @property
    def steps(self) -> NDArray[np.float64]:
        return self.metrics["steps"]

    @property
    def last_step(self) -> float:
        return float(self.steps[-1]) if len(self.steps) else 0.0

    def has(self, key: str) -> bool:
        return key in self.metrics and len(self.metrics[key]) > 0

    def final(self, key: str) -> float:
        """The last evaluation's value of ``key`` (NaN when absent)."""
        return float(self.metrics[key][-1]) if self.has(key) else math.nan

    def steps_to(self, threshold: float, key: str = f"{VALIDATION}/return") -> float:
        """First evaluation step at which ``key`` >= ``threshold``; inf if never."""
        if not self.has(key):
            return math.inf
        hit = np.nonzero(self.metrics[key] >= threshold)[0]
        return float(self.steps[hit[0]]) if len(hit) else math.inf

    def held(self, key: str, grid: NDArray[np.float64]) -> NDArray[np.float64]:
        """``key`` at each step of ``grid``: its last evaluation at or before it (module doc)."""
        values = self.metrics[key]
        idx = np.searchsorted(self.steps, grid, side="right") - 1
        return np.where(idx >= 0, values[np.clip(idx, 0, None)], np.nan)


def ret(label: str) -> str:
    """The metrics column of the mean return on ``label`` (``validation`` or an eval env)."""
    return f"{label}/return"


def step_grid(runs: Iterable[RunData]) -> NDArray[np.float64]:
    """Every evaluation step of any of ``runs``, sorted (the x-axis of held curves)."""
    steps = [r.steps for r in runs]
    return np.unique(np.concatenate(steps)) if steps else np.zeros(0)


def held_curves(
    runs: Sequence[RunData], key: str, grid: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(runs, len(grid)) held values of ``key``; rows of runs without the column are NaN."""
    rows = [r.held(key, grid) if r.has(key) else np.full(len(grid), np.nan) for r in runs]
    return np.array(rows).reshape(len(runs), len(grid))


def median_steps(values: Iterable[float]) -> float:
    """Median with ``inf`` for "never"; NaN for no values."""
    a = np.asarray(list(values), dtype=float)
    return float(np.median(a)) if len(a) else math.nan


def group(runs: Iterable[RunData]) -> dict[str, dict[str, list[RunData]]]:
    """experiment → method → runs sorted by seed, both in order of first appearance."""
    out: dict[str, dict[str, list[RunData]]] = {}
    for r in runs:
        out.setdefault(r.experiment, {}).setdefault(r.method, []).append(r)
    for methods in out.values():
        for rs in methods.values():
            rs.sort(key=lambda r: r.seed)
    return out


# -- reading run directories --------------------------------------------------------------------


def load_run(run_dir: str | Path, experiment: str | None = None) -> RunData:
    """One run directory as :class:`RunData` (finished or not).

    Raises:
        FileNotFoundError: no config.json.
        ValueError: unreadable files of a finished run (naming the file and the reason).
    """
    run = RunDir(run_dir)
    run_dir = run.path
    if not run.config_file.is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    data = run.read_config()
    config = data["config"]
    finished = run.is_finished()
    if run.metrics_file.is_file():
        metrics = run.read_metrics(strict=finished)
    elif finished:
        raise ValueError(f"{run_dir} is marked done but has no metrics.csv")
    else:
        metrics = {"steps": np.zeros(0), ret(VALIDATION): np.zeros(0)}
    if ret(VALIDATION) not in metrics:
        raise ValueError(f"{run.metrics_file}: no '{ret(VALIDATION)}' column")
    summary = run.read_summary() if finished else {}
    for key, kind in (("wall_seconds", (int, float)), ("skipped_eval_envs", dict)):
        if key in summary and not isinstance(summary[key], kind):
            raise ValueError(f"{run.summary_file}: {key!r} is {summary[key]!r}")
    labels = tuple(
        k[: -len("/return")] for k in metrics if k.endswith("/return") and k != ret(VALIDATION)
    )
    targets = {t["label"]: t for t in data.get("targets", []) if isinstance(t, dict)}
    threshold = summary.get("threshold", targets.get(VALIDATION, {}).get("threshold"))
    if not isinstance(threshold, (int, float)) or isinstance(threshold, bool):
        # Fallback for runs written before config.json recorded its targets (a sweep in that
        # format may still be running), or a summary that says nothing usable: the registry's bar.
        try:
            threshold = get_spec(config["env"]).threshold
        except (ValueError, OSError):  # a layout file that is not where the run saw it
            threshold = math.nan
    error = run.error_line()
    stop = config.get("stop")
    trainer = data.get("trainer") if isinstance(data.get("trainer"), dict) else {}
    batch = trainer.get("batch") if isinstance(trainer.get("batch"), list) else []
    versions = data.get("versions") if isinstance(data.get("versions"), dict) else {}
    return RunData(
        experiment=experiment or run_dir.parent.name,
        method=data.get("method", "?"),
        seed=int(config.get("seed", 0)),
        env=str(config.get("env")),
        metrics=metrics,
        budget=int(config.get("steps", 0)),
        stop=None if stop is None else float(stop),
        eval_labels=labels,
        observation=str(data.get("observation", "")),
        observation_params=data.get("observation_params"),
        targets=targets,
        rad_eval_augment=bool(config.get("rad_eval_augment", True)),
        threshold=float(threshold),
        finished=finished,
        summary=summary,
        run_dir=run_dir,
        error=error,
        config=config,
        trainer=str(trainer.get("name", config.get("trainer", "sb3"))),
        batch_size=max(1, len(batch)),
        versions={str(k): str(v) for k, v in versions.items()},
    )


def find_run_dirs(root: str | Path) -> list[tuple[str, Path]]:
    """(experiment, run_dir) under ``root``: ``root/<experiment>/<run>`` or ``root/<run>``.

    Runs directly under ``root`` (``crop-marl train --out root``) are grouped by training env.
    Hidden entries (locks, runs being moved into place) are skipped.
    """
    root = Path(root)
    found: list[tuple[str, Path]] = []
    for child in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if RunDir(child).config_file.is_file():
            try:
                env = RunDir(child).read_config()["config"]["env"]
            except (OSError, ValueError):  # load_runs names it when it reads it
                env = child.name
            found.append((Path(env).stem, child))
            continue
        for run in sorted(p for p in child.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if RunDir(run).config_file.is_file():
                found.append((child.name, run))
    return found


def load_runs(root: str | Path) -> tuple[list[RunData], list[str]]:
    """Every run under ``root`` (see :func:`find_run_dirs`) and a note per one that can't be read
    (``"<run_dir>: <reason>"``), the others read on.

    Raises:
        FileNotFoundError: ``root`` is not a folder, or holds no run directories.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root} is not a folder")
    dirs = find_run_dirs(root)
    if not dirs:
        raise FileNotFoundError(
            f"no run directories under {root} (expected {root}/<experiment>/<run>/config.json)"
        )
    runs, problems = [], []
    for experiment, run_dir in dirs:
        try:
            runs.append(load_run(run_dir, experiment))
        except (OSError, ValueError, KeyError, TypeError) as err:
            reason = str(err) if str(run_dir) in str(err) else f"{run_dir}: {err}"
            problems.append(reason)
    return runs, problems


FINALS_COLUMNS = ("set", "experiment", "method", "seed", "last_step", "env", "return", "success")
"""The columns of :func:`write_finals_csv`: one row per run and env it was evaluated on
(``validation`` first)."""


def write_finals_csv(sets: Sequence[tuple[str, Sequence[RunData]]], path: str | Path) -> Path:
    """Write each finished run's final return and success per env, of every (name, runs) set.

    A CSV of :data:`FINALS_COLUMNS` (NaN written empty), runs in (experiment, method, seed) order
    within each set: the per-seed numbers behind a report's means, for readers who want to
    recompute them. Returns ``path``.
    """
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(FINALS_COLUMNS)
        for name, runs in sets:
            for r in sorted(
                (r for r in runs if r.finished), key=lambda r: (r.experiment, r.method, r.seed)
            ):
                for env in (VALIDATION, *r.eval_labels):
                    values = (r.final(ret(env)), r.final(f"{env}/success"))
                    cells = ["" if math.isnan(v) else f"{v:.6g}" for v in values]
                    out.writerow(
                        [name, r.experiment, r.method, r.seed, int(r.last_step), env, *cells]
                    )
    return path
