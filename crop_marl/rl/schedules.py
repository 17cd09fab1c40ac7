"""Hyperparameters that change during a run, written as data in a spec or a run config.

A schedule is a small table in place of a number::

    hyperparams = { learning_rate = { schedule = "linear", start = 5e-4, end = 0.0 },
                    ent_coef = { schedule = "linear", start = 0.1, end = 0.001, steps = 495_000 } }

``"linear"`` goes from ``start`` at step 0 to ``end`` at step ``steps`` (default: the run's whole
budget) and stays at ``end`` after that. These two are the paper's A2C settings (from the AI Safety
Gridworlds paper): the learning rate ``5e-4 · remaining progress`` and the entropy coefficient
``0.1 · max(1 − t / 5e5, 0.01)``, which is linear from 0.1 to 0.001 over 495,000 steps.

``learning_rate`` becomes SB3's own schedule (a function of the remaining progress);
``ent_coef`` is set on the model before each update by :class:`ScheduleCallback`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

SCHEDULED = ("learning_rate", "ent_coef")
"""The hyperparameters that may be given as a schedule."""

KINDS = ("linear",)
KEYS = frozenset({"schedule", "start", "end", "steps"})


@dataclass(frozen=True)
class LinearSchedule:
    """``start`` at step 0 to ``end`` at step ``steps`` (None: the run's budget), then ``end``."""

    start: float
    end: float
    steps: int | None = None

    def value(self, timestep: float, total: int) -> float:
        """The value after ``timestep`` of a run with ``total`` training steps."""
        span = self.steps or total
        return self.start + (self.end - self.start) * min(max(timestep / span, 0.0), 1.0)

    def sb3(self, total: int) -> Any:
        """SB3's form: a picklable function of the remaining progress (1 at the start, 0 at the
        end of ``total`` steps)."""
        return partial(_from_progress, self, total)


def _from_progress(schedule: LinearSchedule, total: int, progress_remaining: float) -> float:
    return schedule.value((1.0 - progress_remaining) * total, total)


def is_schedule(value: Any) -> bool:
    return isinstance(value, dict) and "schedule" in value


def parse_schedule(name: str, value: dict[str, Any]) -> LinearSchedule:
    """The schedule of hyperparameter ``name`` from its table.

    Raises:
        ValueError: ``name`` cannot be scheduled, or the table has an unknown kind or key, or a
            value that is not a finite number (``steps`` a positive integer).
    """
    if name not in SCHEDULED:
        raise ValueError(
            f"hyperparameter {name!r} cannot be a schedule; only {', '.join(SCHEDULED)} can"
        )
    unknown = sorted(set(value) - KEYS)
    if unknown:
        raise ValueError(f"schedule of {name}: unknown keys {unknown}; known: {sorted(KEYS)}")
    if value["schedule"] not in KINDS:
        raise ValueError(
            f"schedule of {name}: kind must be one of {KINDS}, got {value['schedule']!r}"
        )
    numbers = {}
    for key in ("start", "end"):
        v = value.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"schedule of {name}: {key} must be a finite number, got {v!r}")
        numbers[key] = float(v)
    steps = value.get("steps")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"schedule of {name}: steps must be a positive integer, got {steps!r}")
    return LinearSchedule(numbers["start"], numbers["end"], steps)


def resolve(hyperparams: dict[str, Any], total: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Split a run's hyperparameters into SB3 keyword arguments and the per-update schedules.

    Returns:
        (kwargs, per_update): ``kwargs`` for the algorithm's constructor, with a scheduled
        learning rate as SB3's function of progress and a scheduled ``ent_coef`` at its start
        value; ``per_update`` maps the attributes :class:`ScheduleCallback` sets before each
        update to their schedules.
    """
    kwargs, per_update = dict(hyperparams), {}
    for name, value in hyperparams.items():
        if not is_schedule(value):
            continue
        schedule = parse_schedule(name, value)
        if name == "learning_rate":
            kwargs[name] = schedule.sb3(total)
        else:
            kwargs[name] = schedule.value(0, total)
            per_update[name] = schedule
    return kwargs, per_update


class ScheduleCallback(BaseCallback):
    """Sets each scheduled attribute of the model (e.g. ``ent_coef``) before every update, from
    the steps taken so far — the paper's A2C recomputes its entropy coefficient this way."""

    def __init__(self, schedules: dict[str, LinearSchedule], total: int):
        super().__init__()
        self.schedules, self.total = schedules, total

    def _apply(self) -> None:
        for name, schedule in self.schedules.items():
            setattr(self.model, name, schedule.value(self.num_timesteps, self.total))

    def _on_training_start(self) -> None:
        self._apply()

    def _on_rollout_end(self) -> None:  # SB3 updates right after this
        self._apply()

    def _on_step(self) -> bool:
        return True
