"""BenchMARL's MAPPO (its critic reads the env's ``state()``) or IPPO on HoleyGrid_2a.

python examples/benchmarl_mappo.py                      # MAPPO, 12,000 frames (~1 min on 2 cores)
python examples/benchmarl_mappo.py --algorithm ippo --frames 6000

Needs ``pip install 'crop-marl[examples]'`` (BenchMARL, TorchRL). The env enters BenchMARL as a
task of its own: TorchRL's ``PettingZooWrapper`` around ``crop_marl.parallel_env`` with the global
state on, and two TorchRL transforms, because BenchMARL's MLPs take flat float vectors while the
observations and the state are int8 grids. TorchRL's wrapper ends an episode when its first agent
ends (its default for Parallel envs), so an episode here is shorter than the env's own.
"""

from __future__ import annotations

import argparse
import tempfile
from typing import Any

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.environments.common import TaskClass
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from torchrl.data import Composite
from torchrl.envs import DTypeCastTransform, EnvBase, FlattenObservation, PettingZooWrapper

import crop_marl


class CropMarlTask(TaskClass):
    """A crop_marl environment as a BenchMARL task; ``config`` holds ``parallel_env``'s arguments
    (``env``, ``observation``, …)."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any):
        config = dict(self.config)
        return lambda: PettingZooWrapper(
            crop_marl.parallel_env(**config),
            categorical_actions=True,
            return_state=True,  # the MAPPO critic's input
            seed=seed,
            device=device,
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
                if key != "observation":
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


def run(algorithm: str = "mappo", frames: int = 12_000, seed: int = 0) -> float:
    """Train ``algorithm`` ("mappo" or "ippo") for ``frames`` env steps; the last mean return."""
    torch.set_num_threads(1)  # these networks are tiny: threads only add overhead
    task = CropMarlTask("HOLEYGRID_2A", {"env": "HoleyGrid_2a", "observation": "radius"})
    config = ExperimentConfig.get_from_yaml()
    config.max_n_frames = frames
    config.on_policy_collected_frames_per_batch = 2000
    config.on_policy_n_envs_per_worker = 4
    config.on_policy_n_minibatch_iters = 4
    config.on_policy_minibatch_size = 400
    config.lr = 3e-4
    config.evaluation = False
    config.render = False
    config.loggers = []
    config.create_json = False
    config.checkpoint_at_end = False
    config.save_folder = tempfile.mkdtemp(prefix="benchmarl_")
    algo = {"mappo": MappoConfig, "ippo": IppoConfig}[algorithm].get_from_yaml()
    experiment = Experiment(
        task=task,
        algorithm_config=algo,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=seed,
        config=config,
    )
    if algorithm == "mappo":
        state = experiment.state_spec["state"]
        print(f"MAPPO's critic reads the global state: {tuple(state.shape)} {state.dtype}")
    experiment.run()
    return float(experiment.mean_return)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithm", choices=["mappo", "ippo"], default="mappo")
    parser.add_argument("--frames", type=int, default=12_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    mean_return = run(args.algorithm, args.frames, args.seed)
    print(f"BenchMARL {args.algorithm.upper()} on HoleyGrid_2a: mean return {mean_return:.2f}")


if __name__ == "__main__":
    main()
