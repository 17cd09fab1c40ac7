"""``crop-marl bench`` runs and reports every figure under its stable key (no timing assertions)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from crop_marl.cli import main
from crop_marl.experiments import bench

OBS = ("full", "radius", "action", "object", "rad")


def expected_keys() -> set[str]:
    keys = {
        f"env.{view}.{env}.{obs}"
        for view in ("parallel", "aec", "gym")
        for env in ("HoleyGrid", "Maze11", "Mazes11")
        for obs in OBS
    }
    keys |= {"env.parallel.HoleyGrid_4a.radius", "agent_steps.parallel.HoleyGrid_4a.radius"}
    keys |= {f"obs_us.{obs}" for obs in OBS}
    keys |= {"vec.supersuit_path", "vec.native", "vec.dummy_gym"}
    for obs in OBS:
        keys |= {
            f"train.ceiling.{obs}",
            f"train.supersuit.{obs}",
            f"train.native.{obs}",
            f"train_ratio_to_ceiling.{obs}",
            f"train_ratio_to_ceiling_supersuit.{obs}",
            f"train_rollout_ratio.native.{obs}",
            f"train_rollout_ratio.supersuit.{obs}",
            f"train.native_fast_torch.{obs}",
            f"train_ratio_to_ceiling_native_fast_torch.{obs}",
        }
    keys |= {
        "train_profile.obs_to_float_us",
        "train_profile.policy_forward_us",
        "train_profile.env_step_us.ceiling",
        "train_profile.env_step_us.supersuit",
        "train_profile.env_step_us.native",
    }
    keys |= {"eval_share.Mazes7", "eval_share.Mazes7_projected_200k"}
    keys |= {"eval_seconds_per_evaluation.Mazes7"}
    keys |= {f"eval_{k}.Mazes7.8" for k in ("joint_speedup", "joint_seconds", "alone_seconds")}
    keys |= {"sweep_scaling", "sweep_seconds.1", "sweep_seconds.2"}
    keys |= {"train_batched_speedup", "train_batched_speedup_32", "train_batched_speedup_1"}
    keys |= {"train_batched.steps_per_second.sb3"}
    keys |= {"train_batched.steps_per_second.mappo", "train_batched.mappo_time_ratio"}
    for what in ("8", "sb3"):
        keys |= {
            f"train_batched.wall_seconds.{what}",
            f"train_batched.wall_steps_per_second.{what}",
        }
    for n in (1, 8, 32):
        keys |= {
            f"train_batched.steps_per_second.{n}",
            f"train_batched.update_share.{n}",
            f"train_batched.update_ms_per_minibatch.{n}",
        }
    keys |= {
        f"numerics.bmm_us.{s}" for s in ("native", "aten_default", "mkl_compatible", "portable")
    }
    keys |= {f"numerics.train_batched.steps_per_second.{s}" for s in ("native", "portable")}
    keys |= {"numerics.portable_time_ratio"}
    return keys


def check_result(result: dict) -> None:
    figures = {k: v for k, v in result.items() if k not in ("meta", "targets")}
    assert set(figures) == expected_keys()
    for key, value in figures.items():
        assert isinstance(value, float) and math.isfinite(value) and value > 0, key
    meta = result["meta"]
    assert meta["mode"] in ("quick", "full", "smoke")
    assert {"timer", "statistic", "cpu_count", "load_average_start", "versions"} <= set(meta)
    assert set(result["targets"]) == set(bench.TARGETS)
    for key, target in result["targets"].items():
        assert set(target) == {"what", "direction", "target", "value", "met"}
        assert target["direction"] == bench.TARGETS[key][1], key
    json.dumps(result)  # every value is plain JSON


def test_every_key_with_a_tiny_budget(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    smoke = replace(
        bench.QUICK,
        mode="smoke",
        reps=1,
        train_reps=1,
        env_seconds=0.002,
        vec_seconds=0.002,
        train_steps=64,
        train_hyper={"n_steps": 16, "batch_size": 32, "n_epochs": 1},
        eval_steps=64,
        eval_hyper={"n_steps": 16, "batch_size": 32, "n_epochs": 1},
        sweep_runs=2,
        sweep_steps=64,
    )
    monkeypatch.setattr(bench, "QUICK", smoke)
    result = bench.run_bench(quick=True)
    check_result(result)
    bench.print_tables(result)
    out = capsys.readouterr().out
    assert "crop-marl bench" in out and "targets" in out


def test_tables_are_built_from_the_figures_alone(capsys) -> None:
    """Every figure set to a distinct value: each table cell shows the one figure its row and
    column name, with no measuring."""
    keys = sorted(expected_keys())
    result: dict = {k: float(i + 1) for i, k in enumerate(keys)}
    budget = {"eval_steps": 8192, "sweep_runs": 2, "sweep_rounds": 1}
    result["meta"] = {
        "mode": "synthetic",
        "statistic": "none",
        "cpu_count": 1,
        "load_average_start": [0.0],
        "budget": budget,
    }
    items = bench.report_items(result)
    tables = {item.title: item for item in items if isinstance(item, bench.TableData)}
    envs = tables["one env, random actions (steps/s)"]
    assert envs.columns == ["view / env", *OBS]
    gym = next(row for row in envs.rows if row[0] == "gym Maze11")
    value = result[bench.env_key("gym", "Maze11", "object")]
    assert gym[1 + OBS.index("object")] == f"{value:,.0f}"
    training = next(t for title, t in tables.items() if title.startswith("PPO on HoleyGrid"))
    assert [row[0] for row in training.rows] == list(OBS)
    rad = training.rows[OBS.index("rad")]
    assert rad[training.columns.index("ss ratio")] == (
        f"{result['train_ratio_to_ceiling_supersuit.rad']:.3f}"
    )
    assert rad[-1] == f"{result['train_ratio_to_ceiling_native_fast_torch.rad']:.3f}"
    lines = [item for item in items if isinstance(item, str)]
    assert any(line.startswith("evaluation share of a 8,192-step Mazes7 run") for line in lines)
    joint = result["eval_joint_speedup.Mazes7.8"]
    assert any(
        line.startswith("one evaluation point of 8 runs") and f"{joint:.2f}×" in line
        for line in lines
    )
    bench.print_tables(result)
    assert "crop-marl bench" in capsys.readouterr().out


def test_sections_can_be_chosen_and_unknown_ones_are_refused() -> None:
    result = bench.run_bench(quick=True, sections=["obs"])
    assert {k for k in result if k.startswith("obs_us.")} == {f"obs_us.{o}" for o in OBS}
    assert not any(k.startswith("env.") for k in result)
    with pytest.raises(ValueError, match="unknown bench sections"):
        bench.run_bench(quick=True, sections=["nope"])


def test_numerics_settings_each_run_in_a_process_of_their_own(monkeypatch) -> None:
    """Each numerics setting's process holds its own pins and no others, whatever the caller's
    environment holds, and the pinned ones run torch's baseline kernels."""
    from crop_marl.experiments import bench_numerics

    monkeypatch.setenv("MKL_CBWR", "AVX2")  # a caller's pin must not leak into any setting
    tiny = replace(bench.QUICK, train_steps=64, train_hyper={"n_steps": 16, "batch_size": 32})
    seen = {s: bench_numerics._child(s, tiny) for s in ("native", "aten_default", "portable")}
    assert seen["native"]["environment"] == {"ATEN_CPU_CAPABILITY": None, "MKL_CBWR": None}
    assert seen["aten_default"]["environment"] == {
        "ATEN_CPU_CAPABILITY": "default",
        "MKL_CBWR": None,
    }
    assert seen["portable"]["environment"] == {
        "ATEN_CPU_CAPABILITY": "default",
        "MKL_CBWR": "COMPATIBLE",
    }
    assert seen["aten_default"]["cpu_capability"] == seen["portable"]["cpu_capability"] == "DEFAULT"
    assert {s for s, f in seen.items() if "steps_per_second" in f} == {"native", "portable"}
    assert all(f["bmm_us"] > 0 for f in seen.values())


@pytest.mark.slow
def test_cli_quick_mode_writes_every_key(tmp_path: Path, capsys) -> None:
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    check_result(result)
    assert result["meta"]["mode"] == "quick"
    assert "targets" in capsys.readouterr().out
