"""Multi-agent shift experiments, short version: a few minutes on a laptop.

    python examples/multi_agent_shift.py                 # short: 1 seed, a third of the budget
    python examples/multi_agent_shift.py --full          # the committed report's runs (hours)

Runs ``examples/specs/multi_agent.toml`` (hole shift with two agents, agent-count shift, size shift,
start shift; Full against the three CROPs) through ``crop-marl sweep`` and writes the report with
``crop-marl report``. Interrupt at any time; rerunning resumes where it stopped.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from crop_marl.cli import main as crop_marl

SPEC = Path(__file__).parent / "specs" / "multi_agent.toml"
SHORT = ["hole_shift_2a/*", "agents_1_to_2_4/*", "size_Maze7/*"]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--out", default="runs/multi_agent_short")
    parser.add_argument(
        "--full", action="store_true", help="every experiment, every seed, full budgets"
    )
    args = parser.parse_args()
    sweep = ["sweep", str(SPEC), "--out", args.out]
    if not args.full:
        sweep += ["--seeds", "1", "--steps-scale", "0.35"]
        for pattern in SHORT:
            sweep += ["--only", pattern]
    code = crop_marl(sweep)
    report = crop_marl(["report", args.out])
    print(f"report: {Path(args.out) / 'report' / 'report.md'}")
    return code or report


if __name__ == "__main__":
    raise SystemExit(main())
