"""The bench's numerics section: what ``deterministic = "portable"`` costs, and where.

A portable run pins torch's kernels to the x86-64 baseline (``ATEN_CPU_CAPABILITY=default``) and
MKL to its reproducible branch (``MKL_CBWR=COMPATIBLE``), :mod:`crop_marl.rl.determinism`. Both
are read once, when a process starts its first kernel, so every setting is measured in a fresh
Python process of its own (``python -m crop_marl.experiments.bench_numerics SETTING BUDGET``,
which prints one JSON line), one per setting in each of ``budget.reps`` interleaved rounds (the
order reversed every other round), and the figures are medians over the rounds:

- ``numerics.bmm_us.{setting}``: µs of one batched matrix product of the update's shape
  (:data:`PRODUCT`: the second hidden layer of 8 runs' actor and critic on one 64-sample
  minibatch, bias column included), one torch thread, CPU time;
- ``numerics.train_batched.steps_per_second.{native,portable}``: the batched trainer on 8 runs
  of HoleyGrid Radius (``train_batched``'s workload) unpinned and as a portable run;
- ``numerics.portable_time_ratio``: CPU time of the portable batch over the native one, taken
  within each round.

The settings (:data:`SETTINGS`): ``native`` (each library picks kernels for this CPU),
``aten_default`` and ``mkl_compatible`` (one pin alone) and ``portable`` (both, as portable runs
have them).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from dataclasses import asdict
from typing import Any

from ..rl.determinism import PORTABLE_ENV
from .bench_keys import Budget, numerics_key

SETTINGS: dict[str, dict[str, str]] = {
    "native": {},
    "aten_default": {"ATEN_CPU_CAPABILITY": PORTABLE_ENV["ATEN_CPU_CAPABILITY"]},
    "mkl_compatible": {"MKL_CBWR": PORTABLE_ENV["MKL_CBWR"]},
    "portable": dict(PORTABLE_ENV),
}
"""Each setting's environment variables (on top of the caller's, the pins removed)."""

TRAINED = ("native", "portable")
"""The settings the batched trainer also trains under (the others only time :data:`PRODUCT`)."""

PRODUCT = (16, 64, 65, 64)
"""(batch, rows, inner, columns) of the timed product: (2 nets x 8 runs, a 64-sample minibatch,
64 hidden units and the bias column) @ (..., 65, 64 hidden units), the second layer as
:class:`~crop_marl.rl.stacked.StackedActorCritic` runs it."""


def _time_product(repeats: int) -> float:
    """Median µs of one :data:`PRODUCT` product over 5 blocks of ``repeats`` (CPU time)."""
    import torch

    from .bench_envs import cpu

    batch, rows, inner, cols = PRODUCT
    g = torch.Generator().manual_seed(0)
    a = torch.randn(batch, rows, inner, generator=g)
    b = torch.randn(batch, inner, cols, generator=g)
    out = torch.empty(batch, rows, cols)
    torch.bmm(a, b, out=out)  # the first call loads the kernels
    blocks = []
    for _ in range(5):
        t0 = cpu()
        for _ in range(repeats):
            torch.bmm(a, b, out=out)
        blocks.append((cpu() - t0) / repeats)
    return 1e6 * statistics.median(blocks)


def measure(setting: str, budget: Budget) -> dict[str, Any]:
    """This process's figures under ``setting`` (whose variables the caller has set): the
    product's µs, for :data:`TRAINED` settings the batched trainer's rate on 8 runs, and what
    the process ran on (torch's kernel path, the variables of ``PORTABLE_ENV``)."""
    import torch

    from .bench_training import batched_sample

    torch.set_num_threads(1)
    figures: dict[str, Any] = {"bmm_us": _time_product(max(20, budget.train_steps // 16))}
    if setting in TRAINED:
        deterministic = "portable" if setting == "portable" else "off"
        if deterministic == "off":
            # numba's setup and the loops' cache loads, once a process (about 1.3 s: a sweep's
            # forkserver does them once for all its batches), are not the trainer's rate
            from ..rl import fused_preload  # noqa: F401 (imported for what it loads)
        figures["steps_per_second"] = batched_sample(8, budget, deterministic=deterministic)[0]
    figures["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    figures["environment"] = {k: os.environ.get(k) for k in PORTABLE_ENV}
    return figures


def _child(setting: str, budget: Budget) -> dict[str, Any]:
    """:func:`measure` in a fresh interpreter with ``setting``'s variables (and no others of
    ``PORTABLE_ENV``).

    Raises:
        RuntimeError: the process failed, or ran torch's CPU-specific kernels where the setting
            pins the baseline (the figures would not measure what they name).
    """
    env = {k: v for k, v in os.environ.items() if k not in PORTABLE_ENV}
    env.update(SETTINGS[setting])
    command = [sys.executable, "-m", __name__, setting, json.dumps(asdict(budget))]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(
            f"bench numerics: the {setting!r} process failed (exit {done.returncode}):\n"
            f"{done.stderr.strip()}"
        )
    figures: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    if "ATEN_CPU_CAPABILITY" in SETTINGS[setting] and figures["cpu_capability"] != "DEFAULT":
        raise RuntimeError(
            f"bench numerics: the {setting!r} process ran torch's {figures['cpu_capability']} "
            "kernels, not the baseline its ATEN_CPU_CAPABILITY asks for"
        )
    return figures


def bench_numerics(budget: Budget) -> dict[str, float]:
    """Every setting in its own process, ``budget.reps`` interleaved rounds (module docstring)."""
    samples: dict[str, list[float]] = {}
    order = list(SETTINGS)
    for rnd in range(budget.reps):
        got = {s: _child(s, budget) for s in (order if rnd % 2 == 0 else reversed(order))}
        for setting, figures in got.items():
            samples.setdefault(numerics_key("bmm_us", setting), []).append(figures["bmm_us"])
        for setting in TRAINED:
            key = numerics_key("train_batched.steps_per_second", setting)
            samples.setdefault(key, []).append(got[setting]["steps_per_second"])
        ratio = got["native"]["steps_per_second"] / got["portable"]["steps_per_second"]
        samples.setdefault(numerics_key("portable_time_ratio"), []).append(ratio)
    return {k: statistics.median(v) for k, v in samples.items()}


def _main(argv: list[str]) -> int:
    setting, budget = argv[0], Budget(**json.loads(argv[1]))
    print(json.dumps(measure(setting, budget)))
    return 0


__all__ = ["PRODUCT", "SETTINGS", "TRAINED", "bench_numerics", "measure"]

if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
