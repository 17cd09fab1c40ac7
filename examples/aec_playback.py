"""Drive a PettingZoo AEC env turn by turn with a trained shared policy, as your own loop would.

    python examples/aec_playback.py RUN_DIR [--env HoleyGridShift_2a] [--n-agents 2]

RUN_DIR is a finished run (``crop-marl train ...``); without one, a short Radius run on HoleyGrid_2a
is trained first (about a minute). Each turn prints the acting agent, its action and the map.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import crop_marl
from crop_marl.gridworld.grid import ACTION_NAMES
from crop_marl.rl.train import RunConfig, load_run, train


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("run_dir", nargs="?", default=None)
    parser.add_argument("--env", default="HoleyGrid_2a")
    parser.add_argument("--n-agents", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    run_dir = args.run_dir
    if run_dir is None:
        config = RunConfig(env="HoleyGrid_2a", observation="radius", steps=200_000, stop=30)
        run_dir = Path("runs/aec_example") / config.run_name
        train(config, run_dir, progress_bar=True)
    config, model = load_run(run_dir)

    env = crop_marl.env(
        args.env, observation=config.eval_observation(), n_agents=args.n_agents, render_mode="ansi"
    )
    env.reset(seed=args.seed)
    print(env.render())
    returns = {agent: 0.0 for agent in env.possible_agents}
    for agent in env.agent_iter():
        observation, reward, termination, truncation, info = env.last()
        returns[agent] += reward
        if termination or truncation:
            action = None  # PettingZoo's rule: a finished agent steps with None
        else:
            action, _ = model.predict(observation, deterministic=True)
            action = int(action)
        env.step(action)
        if action is not None:
            print(f"{agent}: {ACTION_NAMES[action]}")
        if env.agents and agent == env.agents[-1]:
            print(env.render())
    print("returns:", {a: round(r) for a, r in returns.items()})


if __name__ == "__main__":
    main()
