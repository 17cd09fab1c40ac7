"""Portable determinism (crop_marl.rl.determinism) and run digests (crop_marl.rl.digest).

The slow test reruns examples/specs/golden.toml and compares its digests with the committed
examples/reports/golden/digest.txt line for line: on any x86-64 machine with the pinned
packages, the same bits.
"""

from __future__ import annotations

import csv
import io
import re
import zipfile
from pathlib import Path

import pytest
import torch

from crop_marl.cli import main
from crop_marl.rl import determinism
from crop_marl.rl.config import RunConfig
from crop_marl.rl.digest import TIMING_COLUMNS, digest_lines, metrics_text, run_digest
from crop_marl.rl.rundir import POLICY_ENTRY, RunDir
from crop_marl.rl.train import train

ROOT = Path(__file__).resolve().parents[1]
TINY = {"n_envs": 2, "hyperparams": {"n_steps": 256, "batch_size": 64}, "vec": "native"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("digest") / "run"
    train(RunConfig(steps=512, eval_every=256, **TINY), path)
    return path


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"deterministic": "exact"}, r"deterministic must be one of \('off', 'portable'\), got"),
        ({"deterministic": "portable", "threads": 2}, r"threads must be 1 with deterministic"),
    ],
)
def test_bad_deterministic_settings_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        RunConfig(**overrides).check_fields()


def test_specs_set_it_and_check_it():
    from crop_marl.experiments.sweep_spec import SpecError, load_spec, parse_spec

    golden = load_spec(ROOT / "examples/specs/golden.toml").runs()
    assert {r.config.deterministic for r in golden} == {"portable"}
    assert {r.config.trainer for r in golden} == {"sb3", "batched"}
    paper = load_spec(ROOT / "examples/specs/paper.toml").runs()
    assert {r.config.deterministic for r in paper} == {"portable"}
    bad = {"defaults": {"deterministic": "always"}, "experiment": [{"env": "HoleyGrid"}]}
    bad["method"] = [{"observation": "full"}]
    with pytest.raises(SpecError, match="deterministic.*one of off, portable"):
        parse_spec(bad)


def test_portable_runs_are_refused_in_a_process_started_unpinned(monkeypatch):
    for name in determinism.PORTABLE_ENV:
        monkeypatch.delenv(name, raising=False)
    assert any("ATEN_CPU_CAPABILITY=(unset)" in p for p in determinism.unpinned())
    with pytest.raises(ValueError, match="needs torch started with ATEN_CPU_CAPABILITY=default"):
        determinism.apply(RunConfig(deterministic="portable"))
    determinism.apply(RunConfig())  # off: nothing to refuse
    assert torch.backends.mkldnn.enabled and not torch.are_deterministic_algorithms_enabled()


def test_portable_batches_train_on_the_cpu():
    portable = RunConfig(deterministic="portable", trainer="batched")
    assert determinism.device(portable, "auto") == "cpu"
    assert determinism.device(portable, "cpu") == "cpu"
    assert determinism.device(RunConfig(trainer="batched"), "auto") == "auto"
    with pytest.raises(ValueError, match="device must be 'cpu' or 'auto' for deterministic"):
        determinism.device(portable, "cuda")


def test_a_digest_is_the_metrics_without_timings_and_the_weights(run_dir: Path, tmp_path: Path):
    run = RunDir(run_dir)
    text = metrics_text(run)
    header = text.splitlines()[0].split(",")
    assert header[0] == "steps" and "validation/return" in header
    assert not TIMING_COLUMNS & set(header) and set(run.read_metrics()) >= TIMING_COLUMNS
    digest = run_digest(run_dir)
    assert re.fullmatch(r"[0-9a-f]{64}", digest)
    assert digest_lines([run_dir]) == [f"{digest}  run"]

    copy = tmp_path / "run"
    copy.mkdir()
    for name in RunDir.FILES:
        if (run_dir / name).exists():
            (copy / name).write_bytes((run_dir / name).read_bytes())
    assert run_digest(copy) == digest

    rows = list(csv.reader(io.StringIO(run.metrics_file.read_text())))
    timing = [rows[0].index(c) for c in TIMING_COLUMNS]
    for row in rows[1:]:
        for i in timing:
            row[i] = "123.5"
    _write_csv(copy / RunDir.METRICS, rows)
    assert run_digest(copy) == digest  # another machine's timings: the same digest

    returns = rows[0].index("validation/return")
    rows[-1][returns] = repr(float(rows[-1][returns]) + 1e-9)
    _write_csv(copy / RunDir.METRICS, rows)
    assert run_digest(copy) != digest  # one return a bit off: another digest
    _write_csv(copy / RunDir.METRICS, list(csv.reader(io.StringIO(run.metrics_file.read_text()))))

    _nudge_first_weight(copy / RunDir.MODEL)
    assert run_digest(copy) != digest  # one weight a bit off: another digest


def _write_csv(path: Path, rows: list[list[str]]) -> None:
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def _nudge_first_weight(model_zip: Path) -> None:
    with zipfile.ZipFile(model_zip) as archive:
        entries = {n: archive.read(n) for n in archive.namelist()}
    state = torch.load(io.BytesIO(entries[POLICY_ENTRY]), weights_only=True)
    key = next(iter(state))
    state[key] = torch.nextafter(state[key], state[key] + 1)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    entries[POLICY_ENTRY] = buffer.getvalue()
    with zipfile.ZipFile(model_zip, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def test_the_digest_command(run_dir: Path, tmp_path: Path, capsys):
    assert main(["digest", str(run_dir.parent)]) == 0
    assert capsys.readouterr().out == f"{run_digest(run_dir)}  run\n"
    assert main(["digest", str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["digest", str(tmp_path)]) == 2
    assert "no finished runs under" in capsys.readouterr().err


@pytest.mark.slow
def test_the_golden_runs_give_the_committed_digests(tmp_path: Path):
    """examples/specs/golden.toml, swept here, gives examples/reports/golden/digest.txt's lines:
    the same bits as the machine that wrote them (README, "Reproducible bits")."""
    from crop_marl.experiments.sweep import run_sweep

    result = run_sweep(ROOT / "examples/specs/golden.toml", tmp_path / "golden", workers=2)
    assert result.exit_code == 0
    expected = (ROOT / "examples/reports/golden/digest.txt").read_text().splitlines()
    assert digest_lines([tmp_path / "golden"]) == expected
