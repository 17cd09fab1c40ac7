"""RLlib's multi-agent PPO on HoleyGrid_2a with one policy per agent.

python examples/rllib_ppo.py                            # Radius, 50,000 frames
python examples/rllib_ppo.py --observation full --csv curve.csv

Budget: 50,000 env-agent frames (25,000 env steps of two agents): about 26 minutes on 2 busy
shared cores. Measured with Radius (examples/reports/marl_libraries), the mean return over agents
of the last iteration's episodes: seed 2 ends at 32.1 (the only seed run so far). Random play is
about -60. The last line printed is ``final return: X``.

Needs ``pip install 'crop-marl[examples]'`` (ray[rllib]). RLlib's ``ParallelPettingZooEnv`` wraps
``crop_marl.parallel_env``; an agent that has reached a goal or a hole leaves RLlib's episode while
the other plays on, as in the env itself. Its ``FlattenObservations`` connector turns each agent's
int8 grid into the flat float vector RLlib's default MLP takes, and the policy mapping gives
agent_i its own module ``policy_i`` (no parameter sharing, unlike this project's PPO). RLlib sums
the agents' rewards into an episode's return; the curve here divides by the agent count.
Changed from RLlib's defaults: lr 3e-4 (5e-5), 2,500 env steps a batch, 8 epochs of minibatches
of 500, an entropy bonus of 0.01, MLPs of 64×64.
"""

from __future__ import annotations

import argparse
import csv

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.env_to_module import FlattenObservations
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

import crop_marl

ENV = "HoleyGrid_2a"


class GridParallelPettingZooEnv(ParallelPettingZooEnv):
    """``ParallelPettingZooEnv`` that ends the episode whenever the env has no agent left.

    RLlib's wrapper ends it when every agent of the step is terminated, or every one truncated:
    when one agent ends in a goal or a hole on the step at which the step limit truncates the
    other, neither holds and RLlib steps a finished env.
    """

    def step(self, action_dict):
        obs, rewards, terminateds, truncateds, infos = super().step(action_dict)
        if not self.par_env.agents and not terminateds["__all__"]:
            truncateds["__all__"] = True
        return obs, rewards, terminateds, truncateds, infos


def run(
    observation: str = "radius",
    frames: int = 50_000,
    seed: int = 0,
    csv_path: str | None = None,
    batch: int = 2500,
) -> float:
    """Train for ``frames`` env-agent frames (``batch`` env steps per PPO iteration); the mean
    return (over agents) of the last iteration's episodes."""
    agents = crop_marl.parallel_env(ENV).possible_agents
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    rows: list[tuple[int, float]] = []
    try:
        register_env(
            ENV,
            lambda config: GridParallelPettingZooEnv(
                crop_marl.parallel_env(ENV, observation=observation)
            ),
        )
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
                    rl_module_specs={
                        f"policy_{i}": RLModuleSpec(model_config={"fcnet_hiddens": [64, 64]})
                        for i in range(len(agents))
                    }
                )
            )
            .training(
                train_batch_size_per_learner=batch,
                minibatch_size=500,
                num_epochs=8,
                lr=3e-4,  # RLlib's default: 5e-5
                entropy_coeff=0.01,
            )
            .debugging(seed=seed)
        )
        algo = config.build_algo()
        for _ in range(frames // (batch * len(agents))):
            result = algo.train()
            runners = result["env_runners"]
            done = int(runners["num_env_steps_sampled_lifetime"]) * len(agents)
            # RLlib's episode return is the sum over agents
            rows.append((done, float(runners["episode_return_mean"]) / len(agents)))
            print(f"frames {done:,}: mean return {rows[-1][1]:.2f}")
        algo.stop()
    finally:
        ray.shutdown()
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["frames", "return"])
            writer.writerows(rows)
    return rows[-1][1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--observation", choices=["radius", "full"], default="radius")
    parser.add_argument("--frames", type=int, default=50_000, help="env-agent frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default=None, help="write the curve (frames, return) here")
    args = parser.parse_args()
    print(f"final return: {run(args.observation, args.frames, args.seed, args.csv):.2f}")


if __name__ == "__main__":
    main()
