"""Multi-agent training: the shared policy learns with two agents, and transfers across counts."""

from __future__ import annotations

import json

import pytest

from crop_marl.rl.config import RunConfig
from crop_marl.rl.train import evaluate_run, train


@pytest.mark.slow
def test_two_agent_radius_learns_holey_grid(tmp_path):
    # Measured here: seed 0 reaches a mean Validation Return of 39-41.5 (both agents at the goal)
    # after ~90k SB3 steps (= 45k steps of each of the 2 agent slots x 4 copies). The bound 30
    # and the 200k budget leave a wide margin, as the issue asks.
    config = RunConfig(env="HoleyGrid_2a", observation="radius", seed=0, steps=200_000, stop=30)
    summary = train(config, tmp_path / "run")
    final = summary["final"]
    assert final["validation/return"] > 30, final
    # team and per-agent metrics agree: the team return is the mean of the agents'
    team = final["validation/return"]
    agents = [final["validation/return_agent0"], final["validation/return_agent1"]]
    assert team == pytest.approx(sum(agents) / 2, abs=1e-3)
    assert final["validation/success"] == 1.0
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    for key in ("validation/collisions", "validation/holes", "HoleyGridShift_2a/return_agent1"):
        assert key in header
    # the trained 2-agent policy acts alone and in a crowd of four without retraining
    alone = evaluate_run(tmp_path / "run", "HoleyGrid_2a:n_agents=1")
    crowd = evaluate_run(tmp_path / "run", "HoleyGrid_2a:n_agents=4")
    assert alone.returns.shape == (1, 1) and crowd.returns.shape == (1, 4)
    assert (
        json.loads((tmp_path / "run" / "config.json").read_text())["config"]["env"]
        == "HoleyGrid_2a"
    )
