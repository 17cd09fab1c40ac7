"""PettingZoo + supersuit: a CROP as supersuit's observation transform, and SB3 on the Parallel env.

python examples/pettingzoo_supersuit.py                 # 40,960 steps (agent-steps)
python examples/pettingzoo_supersuit.py --steps 81920   # a longer run

The CROPs are plain functions, so supersuit's ``observation_lambda_v0`` applies one to any
PettingZoo env's grid observation (here the AEC env with its Full observation). For training, the
Parallel env goes through ``crop_marl.make_vec_env``, which stacks env copies x agents into one SB3
VecEnv with one shared policy (supersuit's own stack, with the fixes for supersuit 3.11.0's faults).
"""

from __future__ import annotations

import argparse

import numpy as np
import supersuit
import torch
from stable_baselines3 import PPO

import crop_marl
from crop_marl import Radius


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960)
    parser.add_argument("--n-steps", type=int, default=2048, help="rollout steps per env copy")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # the fastest for networks this small

    # supersuit's transform on the AEC env: Full observation (7, 9) in, Radius CROP (5, 5) out
    crop = Radius(2)
    aec = supersuit.observation_lambda_v0(crop_marl.env("HoleyGrid_2a"), crop, crop.space)
    aec.reset(seed=args.seed)
    obs, *_ = aec.last()
    print(f"supersuit + Radius: {aec.agent_selection} observes {obs.shape} {obs.dtype}")

    # SB3 PPO with one policy shared by both agents of HoleyGrid_2a, 4 env copies
    venv = crop_marl.make_vec_env(
        {"env": "HoleyGrid_2a", "observation": "radius"}, n_envs=4, seed=args.seed
    )
    model = PPO("MlpPolicy", venv, n_steps=args.n_steps, seed=args.seed, device="cpu", verbose=0)
    model.learn(args.steps)

    # one greedy episode of the shared policy on the Parallel env
    env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius")
    obs, _ = env.reset(seed=args.seed)
    returns = dict.fromkeys(env.possible_agents, 0.0)
    while env.agents:
        actions = {a: int(model.predict(obs[a], deterministic=True)[0]) for a in env.agents}
        obs, rewards, *_ = env.step(actions)
        for agent, reward in rewards.items():
            returns[agent] += reward
    mean = np.mean(list(returns.values()))
    print(f"HoleyGrid_2a, shared PPO policy: returns {returns}, mean {mean:.1f}")


if __name__ == "__main__":
    main()
