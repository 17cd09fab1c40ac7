"""A finished run's digest: one sha256 over what it learned and measured, the same bits giving the
same line on any machine (``crop-marl digest RUNS``).

It hashes, in this order:

- metrics.csv without its timing columns (:data:`TIMING_COLUMNS`), as canonical text: the
  remaining column names in the file's order, then one line per evaluation of ``repr(float)``
  values (the shortest text that reads back as the same double), comma-separated;
- the policy's weights, ``policy.pth`` inside model.zip: for each tensor of its state dict in key
  order, its key, dtype and shape as text, then its values as raw little-endian bytes.

Nothing else (config.json's versions and CPU, summary.json's wall times, TensorBoard events,
the optimizer's state) enters it.
"""

from __future__ import annotations

import hashlib
import io
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

from .rundir import POLICY_ENTRY, RunDir, RunDirError, read_metrics

TIMING_COLUMNS = frozenset({"wall_time", "eval_seconds"})
"""The metrics columns that measure time (rl/protocol.py writes them), left out of a digest."""


def metrics_text(run: RunDir) -> str:
    """metrics.csv in the canonical form the digest hashes (timing columns left out)."""
    metrics = read_metrics(run.metrics_file)
    names = [n for n in metrics if n not in TIMING_COLUMNS and not n.endswith("_seconds")]
    lines = [",".join(names)]
    rows = len(metrics["steps"])
    lines += [",".join(repr(float(metrics[n][i])) for n in names) for i in range(rows)]
    return "\n".join(lines) + "\n"


def weights_bytes(run: RunDir) -> Iterator[bytes]:
    """The policy's state dict as the digest hashes it: per tensor in key order, a text header
    ``key dtype shape`` and the values as little-endian bytes."""
    import torch

    with zipfile.ZipFile(run.model_file) as archive:
        data = archive.read(POLICY_ENTRY)
    state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise RunDirError(f"{run.model_file}: its {POLICY_ENTRY} is not a state dict")
    for key, tensor in state.items():
        array = tensor.detach().cpu().contiguous().numpy()
        yield f"{key} {array.dtype.str} {tuple(array.shape)}\n".encode()
        yield array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()


def run_digest(path: str | os.PathLike[str]) -> str:
    """The sha256 (hex) of a finished run's metrics and policy weights.

    Raises:
        FileNotFoundError: ``path`` is not a finished run (no ``done``).
        RunDirError: an unreadable metrics.csv or model.zip.
    """
    run = RunDir(path)
    if not run.is_finished():
        raise FileNotFoundError(f"{run.path} is not a finished run (it has no {RunDir.DONE})")
    h = hashlib.sha256()
    h.update(b"metrics\n")
    h.update(metrics_text(run).encode())
    h.update(b"policy\n")
    for chunk in weights_bytes(run):
        h.update(chunk)
    return h.hexdigest()


def finished_runs(root: str | os.PathLike[str]) -> list[Path]:
    """The finished runs at or under ``root`` (a run, or a sweep folder), in path order."""
    root = Path(root)
    if RunDir(root).is_finished():
        return [root]
    return sorted(p.parent for p in root.rglob(RunDir.DONE) if RunDir(p.parent).is_finished())


def digest_lines(roots: list[str | os.PathLike[str]]) -> list[str]:
    """``<sha256>  <name>`` for every finished run under ``roots``: its path relative to the root
    it was found under (``experiment/run_name`` in a sweep), or its run name if it is a root."""
    lines = []
    for root in roots:
        base = Path(root)
        for run in finished_runs(base):
            name = run.name if run == base else run.relative_to(base).as_posix()
            lines.append(f"{run_digest(run)}  {name}")
    return lines


__all__ = ["TIMING_COLUMNS", "digest_lines", "finished_runs", "metrics_text", "run_digest"]
