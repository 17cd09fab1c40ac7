"""tools/authors_code: the authors' log reader and the comparison tables, on synthetic logs.

No checkout of the authors' code is needed: a TensorBoard event file with their tags is written
here, and the patch is applied to a stand-in file holding only the three patched lines.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest

from crop_marl.experiments.results import clopper_pearson

TOOLS = Path(__file__).resolve().parent.parent / "tools" / "authors_code"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"authors_code_{name}", TOOLS / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


run_authors = _load("run_authors")
compare = _load("compare")


def _write_events(logdir: Path, scalars: dict[str, list[tuple[int, float]]]) -> None:
    """An event file as their SummaryWriter leaves it: simple_value scalars by tag and step."""
    from tensorboard.compat.proto import event_pb2, summary_pb2
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    writer = EventFileWriter(str(logdir))
    for tag, points in scalars.items():
        for step, value in points:
            summary = summary_pb2.Summary(
                value=[summary_pb2.Summary.Value(tag=tag, simple_value=value)]
            )
            writer.add_event(event_pb2.Event(step=step, wall_time=0.0, summary=summary))
    writer.close()


def _fake_run(
    out: Path, obs: str, seed: int, val: list[float], shift: list[float], target: list[float]
) -> None:
    steps = [i * 8192 for i in range(len(val) - 1)]
    steps.append(steps[-1] + 4)  # the evaluation written when training ends: 4 env steps later
    logdir = run_authors.run_dir(out, obs, seed)
    logdir.mkdir(parents=True)
    _write_events(
        logdir,
        {
            "rewards/validation": list(zip(steps, val, strict=True)),
            "rewards/evaluation-0": list(zip(steps, shift, strict=True)),
            "rewards/evaluation-1": list(zip(steps, target, strict=True)),
            "rewards/return-100-mean": [(8192, -60.0)],
        },
    )
    (out / f"{obs}_s{seed}" / "done.json").write_text("{}")


def test_reader_takes_first_step_to_40_and_the_final_evaluation(tmp_path: Path) -> None:
    _fake_run(
        tmp_path, "radius", 3, [-100, 30, 40, 40], [-100, -100, 40, 40], [-100, -100, -100, -100]
    )
    _fake_run(tmp_path, "radius", 1, [-100, 40, 40], [-100, 38, 37], [-100, 40, 40])
    _fake_run(tmp_path, "full", 0, [-100, 40, 40], [-100, -57, -57], [-100, -100, -100])
    rows = run_authors.read_all(tmp_path)
    assert [(r["observation"], r["seed"]) for r in rows] == [
        ("full", 0),
        ("radius", 1),
        ("radius", 3),
    ]
    r3 = rows[2]
    assert r3["steps_to_40"] == 16384 and r3["final_step"] == 16388
    assert (r3["final_validation"], r3["final_shift"], r3["final_target"]) == (40.0, 40.0, -100.0)
    assert r3["keeps_goal"] == 1
    assert rows[1]["keeps_goal"] == 0  # 38 at the stop evaluation, 37 at the final one
    path = tmp_path / "authors.csv"
    run_authors.write_csv(rows, path)
    with open(path, newline="") as f:
        read = list(csv.DictReader(f))
    assert list(read[0]) == run_authors.CSV_FIELDS
    s = compare.stats(read, "radius")
    assert (s["k"], s["n"]) == (1, 2)
    assert (s["low"], s["high"]) == clopper_pearson(1, 2)
    assert s["median_steps"] == (8192 + 16384) / 2


def test_unfinished_runs_are_not_read(tmp_path: Path) -> None:
    _fake_run(tmp_path, "action", 0, [-100, 40, 40], [40, 40, 40], [40, 40, 40])
    (tmp_path / "action_s0" / "done.json").unlink()
    assert run_authors.read_all(tmp_path) == []
    assert not run_authors.is_finished(tmp_path, "action", 0)


def test_plan_interleaves_observations_by_seed() -> None:
    order = run_authors.plan([0, 1], ["full", "radius"])
    assert order == [("full", 0), ("radius", 0), ("full", 1), ("radius", 1)]
    order = run_authors.plan([0, 1, 2], ["full", "radius", "action"], favour="radius")
    assert order[:4] == [("radius", 0), ("full", 0), ("radius", 1), ("action", 0)]
    assert sorted(order) == sorted(run_authors.plan([0, 1, 2], ["full", "radius", "action"]))


def test_a_saved_model_without_done_marker_is_adopted(tmp_path: Path) -> None:
    _fake_run(tmp_path, "object", 2, [-100, 40, 40], [40, 40, 40], [-100, -100, -100])
    (tmp_path / "object_s2" / "done.json").unlink()
    assert not run_authors.is_finished(tmp_path, "object", 2)  # no model saved: cut
    model = run_authors.run_dir(tmp_path, "object", 2) / "model"
    model.mkdir()
    (model / "train.zip").write_bytes(b"")
    assert run_authors.is_finished(tmp_path, "object", 2)
    assert (tmp_path / "object_s2" / "done.json").exists()


def test_patch_changes_only_the_three_lines_and_refuses_other_code(tmp_path: Path) -> None:
    checkout = tmp_path / "checkout"
    (checkout / "algorithm").mkdir(parents=True)
    (checkout / ".git").mkdir()
    original = "\n".join(old for _, old, _ in run_authors.PATCH) + "\n"
    (checkout / "algorithm" / "evaluation.py").write_text(original)
    code = run_authors.scratch_copy(checkout, tmp_path / "scratch", patched=True)
    patched = (code / "algorithm" / "evaluation.py").read_text()
    assert patched == "\n".join(new for _, _, new in run_authors.PATCH) + "\n"
    assert not (code / ".git").exists()
    assert (checkout / "algorithm" / "evaluation.py").read_text() == original  # checkout untouched
    (checkout / "algorithm" / "evaluation.py").write_text("something else\n")
    with pytest.raises(ValueError, match="patch"):
        run_authors.scratch_copy(checkout, tmp_path / "scratch2", patched=True)


def test_report_tables_and_fisher(tmp_path: Path) -> None:
    rows = [
        {
            "seed": s,
            "observation": "radius",
            "steps_to_40": 40960 if s else "",
            "final_step": 40964,
            "final_validation": 40.0,
            "final_shift": 40.0 if s < 2 else -100.0,
            "final_target": -100.0,
            "keeps_goal": int(s < 2),
        }
        for s in range(4)
    ]
    text = compare.report({"authors": rows, "ours": rows}, None, "## Reading\n\nprose")
    low, high = clopper_pearson(2, 4)
    assert f"| Radius | 2/4 [{low:.2f}, {high:.2f}] |" in text
    assert "40,960 (1 never)" in text
    assert "p = 1.00" in text and text.rstrip().endswith("prose")
    # Fisher's exact test: 8/8 against 0/8 is 2/C(16, 8); a table against itself gives 1.
    assert math.isclose(compare.fisher_two_sided(8, 8, 0, 8), 2 / math.comb(16, 8))
    assert compare.fisher_two_sided(3, 8, 3, 8) == 1.0
    check = {
        "observation": "radius",
        "seed": 0,
        "tags": ["a", "b"],
        "values": 10,
        "identical": True,
        "patched": {"steps_to_40": 1, "final_shift": 40.0},
        "unpatched": {"steps_to_40": 1, "final_shift": 40.0},
    }
    assert "are identical" in compare.report({"authors": rows}, json.loads(json.dumps(check)), "")
