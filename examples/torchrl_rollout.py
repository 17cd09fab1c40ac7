"""TorchRL's PettingZooWrapper around a crop_marl env: one rollout of random actions.

python examples/torchrl_rollout.py              # HoleyGrid_2a, a few seconds

Needs ``pip install 'crop-marl[examples]'`` (TorchRL). The wrapper takes the Parallel env as it is
and reads ``state()`` with ``return_state=True``; agents ``agent_0``, ``agent_1`` form TorchRL's
group ``agent``, so observations come stacked as ``("agent", "observation")``.
"""

from __future__ import annotations

import argparse

import torch
from torchrl.envs import PettingZooWrapper

import crop_marl


def run(env_name: str = "HoleyGrid_2a", steps: int = 100, seed: int = 0) -> float:
    """One rollout of at most ``steps`` random joint actions; the mean return over agents."""
    env = PettingZooWrapper(
        crop_marl.parallel_env(env_name, observation="radius"),
        categorical_actions=True,
        return_state=True,
        seed=seed,
    )
    torch.manual_seed(seed)  # the random policy draws from torch's generator
    rollout = env.rollout(steps)  # stops at the first done (TorchRL's default for Parallel envs)
    rewards = rollout["next", "agent", "reward"]  # (steps, agents, 1)
    print(
        f"{len(rollout)} steps; observation {tuple(rollout['agent', 'observation'].shape[1:])}, "
        f"state {tuple(rollout['state'].shape[1:])}"
    )
    return float(rewards.sum(0).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HoleyGrid_2a")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mean_return = run(args.env, seed=args.seed)
    print(f"TorchRL rollout of random actions on {args.env}: mean return {mean_return:.2f}")


if __name__ == "__main__":
    main()
