"""The paper's evaluation protocol during training, as an SB3 callback (:class:`ProtocolEval`).

It evaluates at the start, every ``eval_every`` steps and at the end, without training: the
Validation Return on the training env and the Evaluation Return on each of its evaluating envs,
with each env's protocol (holey grids: one greedy episode; mazes: the mean of 100 sampled ones)
unless the config overrides it, and appends each row to metrics.csv.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from .config import EVAL_SEED, RunConfig
from .evaluate import EvalResult, run_episodes, sb3_policy
from .rundir import RunDir, named_errors
from .targets import ResolvedTarget, resolve_targets


class ProtocolEval(BaseCallback):
    """Evaluates at the start, every ``eval_every`` steps and at the end; writes metrics.csv.

    Stops training once the Validation Return reaches ``stop`` (when set).
    """

    def __init__(
        self,
        config: RunConfig,
        run_dir: RunDir | str | Path,
        model_space: Any,
        verbose: int = 0,
        targets: list[ResolvedTarget] | None = None,
    ):
        """``targets``: the training env's, then the evaluating envs' (resolved here if None)."""
        super().__init__(verbose)
        self.config = config
        self.run_dir = run_dir if isinstance(run_dir, RunDir) else RunDir(run_dir)
        self.seed = EVAL_SEED * (config.seed + 1)
        if targets is None:
            targets = resolve_targets(config)
        self.targets: list[ResolvedTarget] = targets[:1]
        self.skipped: dict[str, str] = {}
        for target in targets[1:]:
            reason = target.unfit(model_space)
            if reason:
                self.skipped[target.label] = reason
            else:
                self.targets.append(target)
        self.next_eval = 0
        self._before_update = config.eval_timing == "before_update"
        self._fresh = self._stop = False
        self.rows: list[dict[str, float]] = []
        self.eval_seconds = 0.0
        self.start_time = time.perf_counter()
        self.stopped_early = False
        self._csv: Any = None
        self.acting: Any = None
        """What acts in evaluations: None, the trained model; else e.g. an
        :class:`~crop_marl.rl.algorithms.AgentModels` (a run with separate parameters)."""
        self.played: tuple[list[EvalResult], float] | None = None
        """The next evaluation's results, one per target, and the seconds they took, when they
        were played beforehand (the batched trainer plays its runs' evaluations together,
        :mod:`crop_marl.rl.joint_eval`); the evaluation takes them instead of playing."""

    def evaluates_on(self, hook: str) -> bool:
        """Whether the next call of ``hook`` (``training_start``, ``rollout_start``, ``step`` or
        ``training_end``) evaluates, asked just before it (the model's step count already
        advanced for ``step``); changes nothing. The hooks decide by the same tests."""
        if hook == "training_start":
            return True
        if hook == "training_end":
            return self._final_due()
        steps = self.model.num_timesteps if hook == "step" else self.num_timesteps
        return steps >= self.next_eval and self._before_update == (hook == "step")

    def evaluate_all(self) -> dict[str, float]:
        t0 = time.perf_counter()
        row: dict[str, float] = {"steps": float(self.num_timesteps)}
        results, earlier = self._results()
        for target, result in zip(self.targets, results, strict=True):
            for key, value in result.summary().items():
                row[f"{target.label}/{key}"] = value
        took = time.perf_counter() - t0 + earlier
        self.eval_seconds += took
        row["wall_time"] = time.perf_counter() - self.start_time
        row["eval_seconds"] = took
        self._write(row)
        for key, value in row.items():
            if "/" in key:
                self.logger.record(f"eval/{key}", value)
        self.logger.dump(self.num_timesteps)
        self.rows.append(row)
        return row

    def _results(self) -> tuple[list[EvalResult], float]:
        """Each target's results (those played beforehand, if any) and the seconds spent on
        them before this call."""
        if self.played is not None:
            results, seconds = self.played
            self.played = None
            if len(results) != len(self.targets):
                raise ValueError(f"{len(results)} results played for {len(self.targets)} targets")
            return results, seconds
        policy = sb3_policy(self.model if self.acting is None else self.acting)
        return [
            run_episodes(policy, t.options, t.episodes, t.deterministic, self.seed)
            for t in self.targets
        ], 0.0

    def _write(self, row: dict[str, float]) -> None:
        path = self.run_dir.metrics_file
        with named_errors(path):  # a full disk on a write names no file by itself
            if self._csv is None:
                self._file = path.open("w", newline="", encoding="utf-8")
                self._csv = csv.DictWriter(self._file, fieldnames=list(row))
                self._csv.writeheader()
            self._csv.writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )
            self._file.flush()

    # after_update: SB3 calls on_rollout_start after each update, so evaluating there scores the
    # model that exists at that step count. before_update (the paper's code): _on_step sees the
    # step count reach the next evaluation while the rollout's update is still to come, so it
    # scores the same model one rollout later, and a False from it skips that update.
    def _on_training_start(self) -> None:
        self.start_time = time.perf_counter()
        self.evaluate_all()
        self._fresh = True
        self._stop = False
        self.next_eval = self.config.eval_every

    def _due(self) -> bool:
        if self.num_timesteps < self.next_eval:
            return False
        while self.next_eval <= self.num_timesteps:
            self.next_eval += self.config.eval_every
        return True

    def _evaluate_and_check_stop(self) -> None:
        row = self.evaluate_all()
        self._fresh = True
        if self.config.stop is not None and row["validation/return"] >= self.config.stop:
            self.stopped_early = self._stop = True

    def _on_rollout_start(self) -> None:
        if not self._before_update and self._due():
            self._evaluate_and_check_stop()

    def _on_step(self) -> bool:
        if self._before_update and self._due():
            self._evaluate_and_check_stop()
        return not self._stop  # False ends learn() before the next update

    def _on_rollout_end(self) -> None:
        self._fresh = False  # an update follows

    def _on_training_end(self) -> None:
        # The end of training: score the final model, unless that row exists. Before-update
        # timing scores the model before the last update at the final step count and, as the
        # paper's code, leaves it at that (the saved model then has that one update more).
        if self._final_due():
            self.evaluate_all()
        self.close()

    def _final_due(self) -> bool:
        if self._before_update:
            return self.rows[-1]["steps"] < self.num_timesteps
        return not self._fresh

    def close(self) -> None:
        """Close metrics.csv (also when training failed)."""
        if self._csv is not None:
            with named_errors(self.run_dir.metrics_file):
                self._file.close()
            self._csv = None


def steps_to_threshold(rows: list[dict[str, float]], key: str, threshold: float) -> float | None:
    """First evaluation step at which ``key`` reached ``threshold`` (None if never)."""
    for row in rows:
        if row.get(key, -math.inf) >= threshold:
            return row["steps"]
    return None
