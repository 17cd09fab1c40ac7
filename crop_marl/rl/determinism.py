"""``deterministic = "portable"``: a run whose metrics and weights are the same bits on any x86-64
CPU, and what it takes.

A run is already exactly repeatable on one machine (seeded numpy, torch and env resets, one
thread). Across CPUs its float arithmetic differs where a library picks its kernels by the CPU it
finds: torch's own CPU kernels (AVX2 or AVX512 versions of reductions, softmax, Adam's fused
step), MKL's BLAS and LAPACK (the networks' matmuls, the orthogonal initialisation's QR) and
oneDNN. Portable mode pins each of them to one path that every x86-64 CPU has:

- ``ATEN_CPU_CAPABILITY=default``: torch's kernels compiled for the x86-64 baseline, not AVX2 or
  AVX512. torch reads it once, at the first kernel it dispatches (importing torch runs none), so
  it must be in the environment before that.
- ``MKL_CBWR=COMPATIBLE``: MKL's conditional numerical reproducibility, the one branch that gives
  the same results on Intel and non-Intel CPUs. Read at MKL's first call.
- ``torch.backends.mkldnn.enabled = False``: no oneDNN kernels (ISA-specific).
- one torch thread (a reduction split among threads sums in another order), and
  ``torch.use_deterministic_algorithms(True)``.

numpy needs nothing: its generators' bit streams are integer arithmetic, the same everywhere, and
the env's float work is exact (sums of small rewards). What this cannot pin: another torch, MKL or
numpy version (config.json records them), the C library's ``log``/``exp`` that numpy's samplers
call, and another architecture (ARM).

Where the variables are set (:func:`pin_environment`): a local sweep's worker sets them first
thing (its forkserver imports torch but runs no kernel, so they still take); a Ray task gets them
as its ``runtime_env``; ``crop-marl train --deterministic portable`` sets them at startup. From
Python, call :func:`pin_environment` before any torch work. :func:`apply` (called by both
trainers) sets the in-process switches and refuses a portable run in a process whose torch
started without the pins.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from typing import Any

from .choices import DETERMINISTIC

PORTABLE_ENV: Mapping[str, str] = {
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE",
}
"""The environment a portable run's process needs before torch starts."""


def wants_portable(configs: Iterable[Any]) -> bool:
    """Whether any of ``configs`` (RunConfigs) asks for ``deterministic = "portable"``."""
    return any(getattr(c, "deterministic", "off") == "portable" for c in configs)


def environment() -> dict[str, str]:
    """The variables :data:`PORTABLE_ENV` sets."""
    return dict(PORTABLE_ENV)


def pin_environment() -> None:
    """Put :data:`PORTABLE_ENV` into this process's environment (and so its children's).

    Effective for torch only when called before torch dispatches its first kernel (importing
    torch dispatches none), for MKL before its first call.
    """
    os.environ.update(PORTABLE_ENV)


def unpinned() -> list[str]:
    """What keeps this process from portable runs: the variables of :data:`PORTABLE_ENV` that
    are missing or other, and torch's kernel path if it is not the baseline. Empty: pinned."""
    import torch

    problems = [
        f"{k}={os.environ.get(k, '(unset)')} (needs {v})"
        for k, v in PORTABLE_ENV.items()
        if os.environ.get(k, "").lower() != v.lower()
    ]
    capability = torch.backends.cpu.get_cpu_capability()
    if capability != "DEFAULT":
        problems.append(f"torch dispatches {capability} kernels (needs DEFAULT)")
    return problems


def apply(config: Any) -> None:
    """Set the in-process switches for ``config`` (a RunConfig) before it trains: its thread
    count always; for a portable run also no oneDNN and torch's deterministic algorithms.

    Raises:
        ValueError: a portable run in a process whose torch started unpinned (the variables
            must be in the environment before torch's first kernel, see :func:`pin_environment`).
    """
    import torch

    torch.set_num_threads(config.threads)
    portable = config.deterministic == "portable"
    torch.backends.mkldnn.enabled = not portable
    torch.use_deterministic_algorithms(portable)
    if portable:
        problems = unpinned()
        if problems:
            exports = " ".join(f"{k}={v}" for k, v in PORTABLE_ENV.items())
            raise ValueError(
                f"deterministic = 'portable' needs torch started with {exports} in the "
                f"environment; this process has {'; '.join(problems)}. crop-marl train and "
                "crop-marl sweep set them themselves; from Python set them in os.environ before "
                "importing torch (crop_marl.rl.determinism.pin_environment())"
            )


def device(config: Any, device: str) -> str:
    """The batched trainer's device for ``config``: a portable run trains on the CPU (``auto``
    becomes ``cpu``).

    Raises:
        ValueError: a portable run asked to train anywhere but the CPU.
    """
    if config.deterministic != "portable" or device == "cpu":
        return device
    if device == "auto":
        return "cpu"
    raise ValueError(
        f"device must be 'cpu' or 'auto' for deterministic = 'portable' runs, got {device!r}"
    )


def settings() -> dict[str, Any]:
    """What this process's numerics run on, for config.json: torch's kernel path, the threads,
    the variables of :data:`PORTABLE_ENV`, and the switches :func:`apply` sets."""
    import torch

    return {
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "mkldnn": bool(torch.backends.mkldnn.enabled),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        **{k: os.environ.get(k) for k in PORTABLE_ENV},
    }


__all__ = [
    "DETERMINISTIC",
    "PORTABLE_ENV",
    "apply",
    "device",
    "environment",
    "pin_environment",
    "settings",
    "unpinned",
    "wants_portable",
]
