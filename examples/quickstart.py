"""Quickstart: the three views of one environment, a CROP, and a short training run.

python examples/quickstart.py            # about a minute on 2 cores
"""

from __future__ import annotations

import gymnasium
import numpy as np

import crop_marl
from crop_marl.rl.train import RunConfig, evaluate_run, train


def main() -> None:
    # PettingZoo Parallel: two agents, each sees the 5x5 window around itself.
    env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius", render_mode="ansi")
    obs, _ = env.reset(seed=0)
    print(env.render())
    print("agent_0 sees (2 = itself, 5 = the other agent, 4 = hole, 0 = wall):")
    print(obs["agent_0"])

    # Gymnasium: one agent, random actions until the episode ends.
    gym_env = gymnasium.make("crop_marl/Maze7-v0", observation="object")
    obs, _ = gym_env.reset(seed=0)
    rng = np.random.default_rng(0)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = gym_env.step(int(rng.integers(4)))
        total += reward
        done = terminated or truncated
    print(f"random walk on Maze7: return {total:.0f}, reached the goal: {info['is_success']}")

    # Train Radius CROP PPO until HoleyGrid is solved, then evaluate on the shifted grid.
    config = RunConfig(env="HoleyGrid", observation="radius", steps=150_000, stop=40)
    summary = train(config, f"runs/quickstart/{config.run_name}", progress_bar=True)
    shift = evaluate_run(f"runs/quickstart/{config.run_name}", "HoleyGridShift")
    print(
        f"trained {summary['steps']:,} steps: "
        f"Validation {summary['final']['validation/return']:.0f}, "
        f"HoleyGridShift {shift.mean_return:.0f}"
    )


if __name__ == "__main__":
    main()
