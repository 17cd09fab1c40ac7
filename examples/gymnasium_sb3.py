"""Gymnasium + stable-baselines3: PPO on a registered id, then the shifted grid it never saw.

python examples/gymnasium_sb3.py                 # 40,960 steps: 5 PPO rollouts of 4 x 2048
python examples/gymnasium_sb3.py --steps 81920   # a longer run
"""

from __future__ import annotations

import argparse

import gymnasium
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import crop_marl  # noqa: F401  (registers the crop_marl/<Name>-v0 ids)


def greedy_return(model: PPO, env_id: str, seed: int = 0) -> float:
    """One greedy episode's return on ``env_id`` (the holey grids' protocol)."""
    env = gymnasium.make(env_id, observation="radius")
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        done = terminated or truncated
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960)
    parser.add_argument("--n-steps", type=int, default=2048, help="rollout steps per env copy")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # the fastest for networks this small

    # four copies of the one-agent env, each observing the 5x5 Radius CROP around the agent
    venv = make_vec_env(
        "crop_marl/HoleyGrid-v0", n_envs=4, seed=args.seed, env_kwargs={"observation": "radius"}
    )
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, seed=args.seed, device="cpu", verbose=0)
    model.learn(args.steps)
    for env_id in ("crop_marl/HoleyGrid-v0", "crop_marl/HoleyGridShift-v0"):
        print(f"{env_id}: greedy return {greedy_return(model, env_id):.1f}")


if __name__ == "__main__":
    main()
