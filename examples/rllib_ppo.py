"""RLlib's multi-agent PPO on HoleyGrid_2a with one policy per agent.

python examples/rllib_ppo.py                 # 4 iterations of 400 env steps (~1 min on 2 cores)
python examples/rllib_ppo.py --iterations 20

Needs ``pip install 'crop-marl[examples]'`` (ray[rllib]). RLlib's ``ParallelPettingZooEnv`` wraps
``crop_marl.parallel_env`` as it is; its ``FlattenObservations`` connector turns each agent's int8
grid into the flat float vector RLlib's default MLP takes, and the policy mapping gives agent_i
its own module ``policy_i`` (no parameter sharing, unlike this project's SB3 training).
"""

from __future__ import annotations

import argparse

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.env_to_module import FlattenObservations
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

import crop_marl

ENV = "HoleyGrid_2a"


def make_env(config: dict) -> ParallelPettingZooEnv:
    return ParallelPettingZooEnv(crop_marl.parallel_env(ENV, observation="radius"))


def run(iterations: int = 4, seed: int = 0) -> float:
    """Train for ``iterations`` PPO iterations; the mean episode return of the last one."""
    agents = crop_marl.parallel_env(ENV).possible_agents
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        register_env(ENV, make_env)
        config = (
            PPOConfig()
            .environment(ENV)
            .env_runners(
                num_env_runners=0,  # sample in the driver: nothing to gain from more processes
                env_to_module_connector=lambda env, spaces, device: FlattenObservations(
                    multi_agent=True
                ),
            )
            .multi_agent(
                policies={f"policy_{i}" for i in range(len(agents))},
                policy_mapping_fn=lambda agent, episode, **kw: "policy_" + agent.split("_")[1],
            )
            .rl_module(
                rl_module_spec=MultiRLModuleSpec(
                    rl_module_specs={f"policy_{i}": RLModuleSpec() for i in range(len(agents))}
                )
            )
            .training(train_batch_size_per_learner=400, minibatch_size=100, num_epochs=4)
            .debugging(seed=seed)
        )
        algo = config.build_algo()
        mean_return = float("nan")
        for _ in range(iterations):
            result = algo.train()
            mean_return = float(result["env_runners"]["episode_return_mean"])
        algo.stop()
    finally:
        ray.shutdown()
    return mean_return


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mean_return = run(args.iterations, args.seed)
    # RLlib sums the agents' rewards into an episode's return
    print(f"RLlib PPO (one policy per agent) on {ENV}: episode return {mean_return:.2f}")


if __name__ == "__main__":
    main()
