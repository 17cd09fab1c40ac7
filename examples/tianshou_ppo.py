"""Tianshou's PPO on the Gymnasium view of HoleyGrid (one agent), then the shifted grid.

python examples/tianshou_ppo.py                          # Radius, 100,000 env steps
python examples/tianshou_ppo.py --observation full --csv curve.csv

Budget: 100,000 env steps (the paper's Radius PPO reaches Validation 40 in about 45,000 under
SB3's defaults). Printed per epoch: the mean return of the training episodes that ended in it;
at the end the greedy return on HoleyGrid and HoleyGridShift, and last ``final return: X``, the
last epoch's mean training return. Random play is about -60; the goal is 42 at best.

Settings: Tianshou's PPO with SB3's PPO defaults where they differ (4 env copies, 2,048 steps
each a rollout, 10 epochs of minibatches of 64, lr 3e-4, GAE 0.95, clip 0.2, entropy 0, value
coefficient 0.5, gradient norm 0.5, 64x64 tanh actor and critic).

Why the one-agent view: Tianshou's multi-agent layer (``MultiAgentOnPolicyAlgorithm`` over its
``PettingZooEnv``) is built for turn-based AEC games. Its wrapper returns the termination of
``env.last()`` (the agent about to act) as the whole episode's end and one reward vector per
step, so in a simultaneous-move grid where one agent can leave before the other an episode
would end at the first agent's end, and each agent's transition would carry the reward of the
previous cycle. The two-agent envs are in the BenchMARL, TorchRL and RLlib examples; here the
Gymnasium id ``crop_marl/HoleyGrid-v0`` enters Tianshou as any Gymnasium env does.

Needs ``pip install tianshou`` (2.x; torch and gymnasium as this package has them).
"""

from __future__ import annotations

import argparse
import csv

import gymnasium
import numpy as np
import torch
from tianshou.algorithm.modelfree.ppo import PPO
from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, CollectStats, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.trainer import OnPolicyTrainerParams
from tianshou.utils.logger.logger_base import LazyLogger
from tianshou.utils.net.common import Net
from tianshou.utils.net.discrete import DiscreteActor, DiscreteCritic

import crop_marl  # noqa: F401  (registers the crop_marl/<Name>-v0 ids)

COPIES, ROLLOUT = 4, 2048


class Curve(LazyLogger):
    """Keeps (env steps, mean return of the training episodes that ended) of every rollout."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[int, float]] = []

    def log_training_data(self, log_data: dict, step: int) -> None:
        returns = log_data.get("returns_stat")
        if returns:  # None for a rollout in which no episode ended
            self.rows.append((step, float(returns["mean"])))
            print(f"env steps {step:,}: mean training return {self.rows[-1][1]:.2f}")


def make_env(env_id: str, observation: str) -> gymnasium.Env:
    """The Gymnasium id with its int8 observation flattened to float32 (what an MLP reads)."""
    env = gymnasium.make(env_id, observation=observation)
    env = gymnasium.wrappers.FlattenObservation(env)
    return gymnasium.wrappers.TransformObservation(
        env,
        lambda o: o.astype(np.float32),
        gymnasium.spaces.Box(-np.inf, np.inf, env.observation_space.shape, np.float32),
    )


def greedy_return(policy: ProbabilisticActorPolicy, env_id: str, observation: str) -> float:
    """One greedy episode's return on ``env_id`` (the holey grids are deterministic)."""
    env = make_env(env_id, observation)
    obs, _ = env.reset(seed=0)
    total, done = 0.0, False
    policy.eval()
    while not done:
        with torch.no_grad():
            logits = policy.actor(torch.as_tensor(obs[None]))[0]
        obs, reward, terminated, truncated, _ = env.step(int(logits.argmax()))
        total += float(reward)
        done = terminated or truncated
    return total


def run(observation: str, steps: int, seed: int, csv_path: str | None) -> float:
    torch.manual_seed(seed)
    train_envs = DummyVectorEnv(
        [lambda: make_env("crop_marl/HoleyGrid-v0", observation) for _ in range(COPIES)]
    )
    train_envs.seed(seed)
    space = train_envs.observation_space[0]
    n_actions = int(train_envs.action_space[0].n)
    hidden = dict(hidden_sizes=[64, 64], activation=torch.nn.Tanh)
    actor = DiscreteActor(
        preprocess_net=Net(state_shape=space.shape, **hidden),
        action_shape=n_actions,
        softmax_output=False,
    )
    critic = DiscreteCritic(preprocess_net=Net(state_shape=space.shape, **hidden))
    policy = ProbabilisticActorPolicy(
        actor=actor,
        dist_fn=lambda logits: torch.distributions.Categorical(logits=logits),
        action_space=train_envs.action_space[0],
        deterministic_eval=True,
        action_scaling=False,  # Tianshou's default rescales Box actions; these are Discrete
    )
    algorithm = PPO(
        policy=policy,
        critic=critic,
        optim=AdamOptimizerFactory(lr=3e-4),
        eps_clip=0.2,
        vf_coef=0.5,
        ent_coef=0.0,
        max_grad_norm=0.5,
        gae_lambda=0.95,
        gamma=0.99,
    )
    collector = Collector[CollectStats](
        algorithm, train_envs, VectorReplayBuffer(COPIES * ROLLOUT, COPIES)
    )
    collector.reset()
    curve = Curve()
    params = OnPolicyTrainerParams(
        training_collector=collector,
        max_epochs=max(1, steps // (COPIES * ROLLOUT)),
        epoch_num_steps=COPIES * ROLLOUT,  # an epoch: one rollout and its update
        collection_step_num_env_steps=COPIES * ROLLOUT,
        update_step_num_repetitions=10,
        batch_size=64,
        test_collector=None,
        logger=curve,
        show_progress=False,
    )
    algorithm.create_trainer(params).run()
    rows = curve.rows
    for env_id in ("crop_marl/HoleyGrid-v0", "crop_marl/HoleyGridShift-v0"):
        print(f"{env_id}: greedy return {greedy_return(policy, env_id, observation):.1f}")
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["frames", "return"])
            writer.writerows(rows)
    return rows[-1][1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--observation", choices=["radius", "full"], default="radius")
    parser.add_argument("--steps", type=int, default=100_000, help="env steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default=None, help="write the curve (env steps, return) here")
    args = parser.parse_args()
    torch.set_num_threads(1)  # the fastest for networks this small
    print(f"final return: {run(args.observation, args.steps, args.seed, args.csv):.2f}")


if __name__ == "__main__":
    main()
