"""BenchMARL's MAPPO (its critic reads the env's ``state()``) or IPPO, trained on HoleyGrid_2a.

python examples/benchmarl_mappo.py                        # MAPPO, Radius, 50,000 frames
python examples/benchmarl_mappo.py --algorithm ippo --observation full --csv curve.csv

Budget: 50,000 env-agent frames (25,000 env steps of two agents): 10 to 16 minutes on 2 busy
shared cores. Measured with Radius (examples/reports/marl_libraries), the mean return over agents
of the last batch's episodes: MAPPO's seeds 0, 1, 2 end at 34.6, -29.2 and -50.4 (seeds 1 and 2
fell to about -95 first, their agents walking into walls until the step limit: the report's
"-100 trap"); IPPO's at 35.2, 31.7 and -64.8. Random play is about -60. The last line printed
is ``final return: X``.

Changed from BenchMARL's defaults: lr 3e-4 (5e-5), 2,500 env steps a batch over 10 env copies
(6,000 over 10), 20 epochs (45) of minibatches of 500 env steps (400); MLPs as its default
(256 × 256, tanh), entropy bonus as its default (0).

Needs ``pip install 'crop-marl[examples]'`` (BenchMARL, TorchRL). The env enters BenchMARL as a
task of its own: TorchRL's ``PettingZooWrapper`` around ``crop_marl.parallel_env`` with the global
state on, and two TorchRL transforms, because BenchMARL's MLPs take flat float vectors while the
observations and the state are int8 grids.

An agent that reaches a goal or a hole leaves the env. TorchRL's wrapper by default ends the whole
episode when the first agent is done (``done_on_any=True`` for Parallel envs), which changes the
task: the other agent's episode is cut short, and cut without being marked done. Here
``done_on_any=False, use_mask=True``: the episode runs until every agent has ended, and an ended
agent reports a zero observation, reward 0 and done at each later step (its action is ignored),
so nothing is learned from or bootstrapped through those steps.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
from typing import Any

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.environments.common import TaskClass
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from torchrl.data import Composite
from torchrl.envs import DTypeCastTransform, EnvBase, FlattenObservation
from torchrl_ppo import GridPettingZooWrapper  # examples/torchrl_ppo.py

import crop_marl

ENV = "HoleyGrid_2a"


class CropMarlTask(TaskClass):
    """A crop_marl environment as a BenchMARL task; ``config`` holds ``parallel_env``'s arguments
    (``env``, ``observation``, …)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any):
        config = dict(self.config)
        # return_state=True (its default here): the MAPPO critic's input
        return lambda: GridPettingZooWrapper(
            crop_marl.parallel_env(**config), seed=seed, device=device
        )

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return crop_marl.parallel_env(**self.config).core.max_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def get_env_transforms(self, env: EnvBase) -> list:
        keys = [(group, "observation") for group in env.group_map] + ["state"]
        state_dims = len(env.observation_spec["state"].shape)
        return [
            DTypeCastTransform(torch.int8, torch.float32, in_keys=keys),
            # an agent's observation (rows, cols) and the state (planes, rows, cols) → vectors
            FlattenObservation(-2, -1, in_keys=keys[:-1]),
            FlattenObservation(-state_dims, -1, in_keys=["state"]),
        ]

    def observation_spec(self, env: EnvBase):
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != "observation":  # the mask is TorchRL's bookkeeping, not an input
                    del spec[group][key]
        del spec["state"]
        return spec

    def state_spec(self, env: EnvBase):
        return Composite({"state": env.observation_spec["state"].clone()})

    def info_spec(self, env: EnvBase):
        return None

    def action_spec(self, env: EnvBase):
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase):
        return None

    @staticmethod
    def env_name() -> str:
        return "crop_marl"


class Curve(Callback):
    """Records (env-agent frames, mean episode return over agents) after each collected batch."""

    def __init__(self, n_agents: int):
        super().__init__()
        self.n_agents = n_agents
        self.rows: list[tuple[int, float]] = []

    def on_batch_collected(self, batch) -> None:
        frames = self.experiment.total_frames * self.n_agents  # BenchMARL counts env steps
        self.rows.append((frames, float(self.experiment.mean_return)))


def run(
    algorithm: str = "mappo",
    observation: str = "radius",
    frames: int = 50_000,
    seed: int = 0,
    csv_path: str | None = None,
    entropy: float = 0.0,
    epochs: int = 20,
    cells: int | None = None,
) -> float:
    """Train ``algorithm`` ("mappo" or "ippo") for ``frames`` env-agent frames; the mean return
    (over agents) of the last batch's episodes."""
    torch.set_num_threads(1)  # these networks are tiny: threads only add overhead
    n_agents = len(crop_marl.parallel_env(ENV).possible_agents)
    task = CropMarlTask(ENV.upper(), {"env": ENV, "observation": observation})
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = frames // n_agents
    config.on_policy_collected_frames_per_batch = 2500  # env steps per PPO iteration
    config.on_policy_n_envs_per_worker = 10
    config.on_policy_n_minibatch_iters = epochs  # epochs over a batch (its default: 45)
    config.on_policy_minibatch_size = 500  # env steps (of both agents)
    config.lr = 3e-4  # BenchMARL's default: 5e-5
    config.evaluation = False
    config.render = False
    config.loggers = []
    config.create_json = False
    config.checkpoint_at_end = False
    config.save_folder = tempfile.mkdtemp(prefix="benchmarl_")
    algo = {"mappo": MappoConfig, "ippo": IppoConfig}[algorithm].get_from_yaml()
    algo.entropy_coef = entropy  # its default: 0
    curve = Curve(n_agents)
    mlp = MlpConfig.get_from_yaml()  # 256 × 256, tanh
    if cells:
        mlp.num_cells = [cells, cells]
    experiment = Experiment(
        task=task,
        algorithm_config=algo,
        model_config=mlp,
        critic_model_config=mlp,
        seed=seed,
        config=config,
        callbacks=[curve],
    )
    if algorithm == "mappo":
        state = experiment.state_spec["state"]
        print(f"MAPPO's critic reads the global state: {tuple(state.shape)} {state.dtype}")
    experiment.run()
    for frames_done, mean_return in curve.rows:
        print(f"frames {frames_done:,}: mean return {mean_return:.2f}")
    if csv_path:
        with open(csv_path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["frames", "return"])
            writer.writerows(curve.rows)
    return curve.rows[-1][1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
    parser.add_argument("--observation", choices=["radius", "full"], default="radius")
    parser.add_argument("--frames", type=int, default=50_000, help="env-agent frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default=None, help="write the curve (frames, return) here")
    parser.add_argument("--entropy", type=float, default=0.0, help="entropy bonus coefficient")
    parser.add_argument("--epochs", type=int, default=20, help="epochs over each batch")
    parser.add_argument("--cells", type=int, default=None, help="MLP width (default 256)")
    args = parser.parse_args()
    final = run(
        args.algorithm,
        args.observation,
        args.frames,
        args.seed,
        args.csv,
        args.entropy,
        args.epochs,
        args.cells,
    )
    print(f"final return: {final:.2f}")


if __name__ == "__main__":
    main()
