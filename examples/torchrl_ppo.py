"""TorchRL's PettingZooWrapper around a crop_marl env, and a PPO training loop on it.

python examples/torchrl_ppo.py                          # Radius, 50,000 frames
python examples/torchrl_ppo.py --observation full --csv curve.csv

Budget: 50,000 env-agent frames (25,000 env steps of two agents): 10 to 15 minutes on 2 busy
shared cores. Measured with Radius (examples/reports/marl_libraries), the mean return over agents
of the last batch's finished episodes: seeds 0 and 2 end at 33.6 and 33.7; seed 1 ends at -100,
its agents walking into walls until the step limit (the report's "-100 trap"). Random play is
about -60. The last line printed is ``final return: X``.

Needs ``pip install 'crop-marl[examples]'`` (TorchRL). PPO as TorchRL's multi-agent tutorial
builds it: one actor and one critic, each a ``MultiAgentMLP`` shared by both agents (parameter
sharing, as this project's own PPO), reading the agent's own observation; GAE from each agent's
own reward and done; ``ClipPPOLoss`` with normalized advantages and an entropy bonus of 0.01;
2,500 env steps a batch, 8 epochs of minibatches of 500, Adam at 3e-4, MLPs of 64×64 (tanh).
The wrapper below keeps an episode running until every agent has ended, and two transforms turn
the int8 grids into the float vectors the MLPs take.
"""

from __future__ import annotations

import argparse
import csv

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import SyncDataCollector
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import (
    Compose,
    DTypeCastTransform,
    FlattenObservation,
    PettingZooWrapper,
    RewardSum,
    SerialEnv,
    TransformedEnv,
)
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

import crop_marl

ENV = "HoleyGrid_2a"


class GridPettingZooWrapper(PettingZooWrapper):
    """TorchRL's ``PettingZooWrapper`` for a crop_marl Parallel env, with the episode kept whole.

    - ``done_on_any=False, use_mask=True``: the episode ends when every agent has ended (TorchRL's
      default for Parallel envs ends it at the first agent's end, which changes the task); an
      ended agent reports a zero observation, reward 0 and done at every later step, and its
      action is ignored.
    - ``agents``, ``possible_agents`` and ``state()`` are read from the env directly, and the
      action-mask pass (these envs have no action masks) is skipped: TorchRL reaches an attribute
      of the wrapped env through ``dir()`` of the wrapper at each call, which made stepping about
      2.5 times slower.
    """

    def __init__(self, env, **kwargs):
        kwargs.setdefault("categorical_actions", True)
        kwargs.setdefault("return_state", True)
        super().__init__(env, done_on_any=False, use_mask=True, **kwargs)

    @property
    def agents(self) -> list[str]:
        return self._env.agents

    @property
    def possible_agents(self) -> list[str]:
        return self._env.possible_agents

    def state(self):
        return self._env.state()

    def _update_action_mask(self, td, observation_dict, info_dict):
        return observation_dict, info_dict


def make_env(observation: str = "radius", n_envs: int = 10, seed: int = 0) -> TransformedEnv:
    """``n_envs`` copies of HoleyGrid_2a in one batched TorchRL env with float observations and
    each agent's episode return at ``("agent", "episode_reward")``."""

    def one() -> GridPettingZooWrapper:
        return GridPettingZooWrapper(crop_marl.parallel_env(ENV, observation=observation))

    env = SerialEnv(n_envs, one)
    env.set_seed(seed)
    obs = ("agent", "observation")
    return TransformedEnv(
        env,
        Compose(
            DTypeCastTransform(torch.int8, torch.float32, in_keys=[obs]),
            FlattenObservation(-2, -1, in_keys=[obs]),  # (rows, cols) → rows·cols
            RewardSum(in_keys=[("agent", "reward")], out_keys=[("agent", "episode_reward")]),
        ),
    )


def run(
    observation: str = "radius",
    frames: int = 50_000,
    seed: int = 0,
    csv_path: str | None = None,
    lr: float = 3e-4,
    batch: int = 2500,
    epochs: int = 8,
    minibatch: int = 500,
) -> float:
    """Train for ``frames`` env-agent frames (``batch`` env steps per PPO iteration); the mean
    return (over agents) of the last batch's finished episodes."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)  # these networks are tiny: threads only add overhead
    env = make_env(observation, seed=seed)
    n_agents = len(crop_marl.parallel_env(ENV).possible_agents)
    obs_dim = env.observation_spec["agent", "observation"].shape[-1]
    n_actions = env.full_action_spec["agent", "action"].space.n

    def mlp(outputs: int) -> MultiAgentMLP:
        return MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=outputs,
            n_agents=n_agents,
            centralised=False,  # each agent's own observation
            share_params=True,
            depth=2,
            num_cells=64,
            activation_class=nn.Tanh,
        )

    actor = ProbabilisticActor(
        TensorDictModule(mlp(n_actions), [("agent", "observation")], [("agent", "logits")]),
        spec=env.full_action_spec["agent", "action"],
        in_keys=[("agent", "logits")],
        out_keys=[("agent", "action")],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        log_prob_key=("agent", "log_prob"),
    )
    critic = TensorDictModule(mlp(1), [("agent", "observation")], [("agent", "state_value")])
    steps = frames // n_agents
    collector = SyncDataCollector(
        env, actor, frames_per_batch=batch, total_frames=steps - steps % batch
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=minibatch,
    )
    loss = ClipPPOLoss(
        actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, normalize_advantage=True
    )
    loss.set_keys(
        reward=("agent", "reward"),
        action=("agent", "action"),
        done=("agent", "done"),  # each agent's own end: nothing bootstraps past it
        terminated=("agent", "terminated"),
        advantage=("agent", "advantage"),
        value_target=("agent", "value_target"),
        value=("agent", "state_value"),
        sample_log_prob=("agent", "log_prob"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    optimizer = torch.optim.Adam(loss.parameters(), lr)

    rows: list[tuple[int, float]] = []
    done_frames = 0
    for data in collector:
        done_frames += data.numel() * n_agents
        ended = data["next", "done"].squeeze(-1)  # (envs, steps): the whole episode ended
        returns = data["next", "agent", "episode_reward"][ended]  # (episodes, agents, 1)
        if len(returns):
            rows.append((done_frames, float(returns.mean())))
            print(f"frames {done_frames:,}: mean return {rows[-1][1]:.2f}")
        with torch.no_grad():
            loss.value_estimator(data, params=loss.critic_network_params, target_params=None)
        buffer.extend(data.reshape(-1))
        for _ in range(epochs * (batch // minibatch)):
            losses = loss(buffer.sample())
            total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
            optimizer.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
            optimizer.step()
        collector.update_policy_weights_()
    collector.shutdown()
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
