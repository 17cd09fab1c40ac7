"""The README's main command: the paper's headline result in a few minutes on a laptop.

Radius CROP and Full Observation PPO train on HoleyGrid until the Validation Return reaches 40,
then both play HoleyGridShift (the holes moved): the table shows who still reaches the goal, and
a picture shows each policy's action in every cell of the shifted grid.
"""

from __future__ import annotations

from pathlib import Path

from ..rl.config import RunConfig
from ..rl.evaluate import sb3_policy
from ..rl.heatmap import action_map, save_action_maps
from ..rl.targets import resolve_target
from ..rl.train import evaluate_run, load_run, train

METHODS = (("radius", "Radius CROP"), ("full", "Full Observation"))
SHIFT = "HoleyGridShift"


def run_demo(out: Path, seed: int = 0, steps: int = 200_000) -> list[dict]:
    """Train both methods into ``out``, evaluate them on the shift, print and draw the outcome."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    rows = []
    panels = []
    for obs, title in METHODS:
        config = RunConfig(env="HoleyGrid", observation=obs, seed=seed, steps=steps, stop=40.0)
        run_dir = out / config.run_name
        console.print(f"[bold]training {title}[/] on HoleyGrid until Validation Return >= 40 ...")
        summary = train(config, run_dir, progress_bar=True)
        shift = evaluate_run(run_dir, SHIFT)
        rows.append((title, summary, shift))
        run_config, model = load_run(run_dir)
        options = resolve_target(run_config, SHIFT).options
        panels.append((f"{title} on {SHIFT}", options, action_map(sb3_policy(model), options)))

    table = Table(
        title="CROP demo: train on HoleyGrid, evaluate on HoleyGridShift (paper: Table/Fig. 3)"
    )
    for col in (
        "method",
        "steps to 40",
        "Validation (HoleyGrid)",
        "Evaluation (HoleyGridShift)",
        "reaches goal",
    ):
        table.add_column(col)
    for title, summary, shift in rows:
        table.add_row(
            title,
            "never"
            if summary["steps_to_threshold"] is None
            else f"{summary['steps_to_threshold']:,.0f}",
            f"{summary['final']['validation/return']:.0f}",
            f"{shift.mean_return:.0f}",
            "yes" if shift.success_rate == 1 else "no",
        )
    console.print(table)
    picture = save_action_maps(panels, out / "actions_on_shift.png")
    console.print(f"action heatmaps: {picture}")
    console.print(
        "The paper: all observations learn HoleyGrid, but only the CROPs keep reaching the goal "
        "once the holes move (Full Observation stays at or below -50). Measured here under the "
        "authors' protocol (8 seeds): Full fails the shift in all 8, Radius keeps the goal in 3, "
        "Action in 8 and Object in 7 (examples/reports/paper/report.md)."
    )
    return [{"method": t, **s} for t, s, _ in rows]
