"""The batched trainer's learning choices: the critic's input (observation, state, full) and
separate parameters per agent; ``algo = "mappo"``; the SB3 trainer's refusals."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from crop_marl.gridworld.parallel_env import GridParallelEnv
from crop_marl.rl.algorithms import AgentModels
from crop_marl.rl.batched import BatchTrainer, make_run, train_batch
from crop_marl.rl.config import RunConfig
from crop_marl.rl.evaluate import sb3_policy
from crop_marl.rl.fastvec import NativeVecEnv
from crop_marl.rl.rundir import RunDir
from crop_marl.rl.stacked import StackedActorCritic, with_ones
from crop_marl.rl.train import evaluate_run, load_run

TINY = {"n_steps": 32, "batch_size": 32, "n_epochs": 2}


def _config(**kwargs) -> RunConfig:
    base = {
        "env": "HoleyGrid_2a",
        "observation": "radius",
        "trainer": "batched",
        "steps": 512,
        "n_envs": 2,
        "eval_every": 256,
        "hyperparams": dict(TINY),
    }
    return RunConfig(**{**base, **kwargs})


# -- configs ------------------------------------------------------------------------------------


def test_mappo_is_ppo_with_the_state_critic():
    config = _config(algo="mappo")
    assert (config.algo, config.critic) == ("ppo", "state")
    assert config.method == "radius-mappo"
    assert RunConfig.from_json(config.to_json()) == config
    assert _config(critic="full").method == "radius-ppo-fullcritic"
    assert _config(algo="mappo", shared_parameters=False).method == "radius-mappo-sep"
    with pytest.raises(ValueError, match="algo 'mappo' is PPO with critic 'state'"):
        _config(algo="mappo", critic="full")


@pytest.mark.parametrize(
    "kwargs, what",
    [({"critic": "state"}, "critic 'state'"), ({"shared_parameters": False}, "separate")],
)
def test_sb3_trainer_refuses_in_one_line_naming_the_batched_trainer(kwargs, what):
    config = _config(trainer="sb3", **kwargs)
    with pytest.raises(ValueError) as err:
        config.check_fields()
    message = str(err.value)
    assert what in message and "use trainer 'batched'" in message and "\n" not in message


def test_bad_critic_and_shared_parameters_values():
    with pytest.raises(ValueError, match="critic must be one of"):
        _config(critic="global").check_fields()
    with pytest.raises(ValueError, match="shared_parameters must be true or false"):
        _config(shared_parameters="no").check_fields()


def test_separate_parameters_need_a_fixed_agent_count():
    with pytest.raises(ValueError, match="1 agent\\(s\\), the training env 2"):
        _config(shared_parameters=False, eval_envs=["HoleyGrid_2a:n_agents=1"]).validate()


def test_cli_train_options_and_refusal(tmp_path):
    run = [sys.executable, "-m", "crop_marl", "train", "--env", "HoleyGrid_2a"]
    run += ["--observation", "radius", "--steps", "256", "--out", str(tmp_path), "--no-progress"]
    run += ["--hyperparams", '{"n_steps": 32}']  # one rollout: 32 steps x 4 copies x 2 agents
    refused = subprocess.run([*run, "--algo", "mappo"], capture_output=True, text=True)
    assert refused.returncode == 2
    assert "error:" in refused.stderr and "use trainer 'batched'" in refused.stderr
    ok = subprocess.run(
        [*run, "--trainer", "batched", "--critic", "full", "--separate-parameters"],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    config = RunDir(tmp_path / "HoleyGrid_2a__radius-ppo-fullcritic-sep__s0").load_config()
    assert (config.critic, config.shared_parameters) == ("full", False)


# -- the critic's inputs --------------------------------------------------------------------------


def test_vec_env_critic_inputs_are_state_and_one_hot_or_the_full_observation():
    options = {"env": "HoleyGrid_2a", "observation": "radius"}
    state_env = NativeVecEnv(options, 2, critic="state")
    full_env = NativeVecEnv(options, 2, critic="full")
    reference = [GridParallelEnv(**options) for _ in range(2)]
    state_env.seed(3)
    full_env.seed(3)
    state_env.reset()
    full_env.reset()
    for k, env in enumerate(reference):
        env.reset(seed=3 + k)
    rng = np.random.default_rng(0)
    for _ in range(30):
        for k, env in enumerate(reference):
            state = env.state().reshape(-1)
            for j in range(2):
                row = state_env.critic_obs[2 * k + j]
                np.testing.assert_array_equal(row[: state.size], state)
                np.testing.assert_array_equal(row[state.size :], np.eye(2)[j])
                world = env.core.world
                full = world.full_observation(j).reshape(-1) if world.alive[j] else 0
                np.testing.assert_array_equal(full_env.critic_obs[2 * k + j], full)
        actions = rng.integers(0, 4, size=4)
        state_env.step(actions)
        full_env.step(actions)
        for k, env in enumerate(reference):
            env.step({a: int(actions[2 * k + env.agent_index[a]]) for a in env.agents})
            if not env.agents:
                env.reset()


def test_stack_with_a_critic_input_of_its_own_matches_the_shared_one():
    """Fed the observation as its critic input, the split first layer computes what the shared
    one computes: the same outputs and the same gradients."""
    S, n, D, A = 3, 5, 7, 4
    shared = StackedActorCritic(S, D, A, "cpu")
    split = StackedActorCritic(S, D, A, "cpu", critic_dim=D)
    torch.manual_seed(0)
    shared.theta.normal_(0, 0.3)
    H = shared.H
    split.w1.copy_(shared.w1[..., :H])
    split.w1v.copy_(shared.w1[..., H:])
    split.w2.copy_(shared.w2)
    split.w3.copy_(shared.w3)
    x = with_ones(torch.randn(S, n, D))
    logits, values = (t.clone() for t in shared.forward(x))
    logits2, values2 = split.forward(x, x)
    torch.testing.assert_close(logits2, logits)
    torch.testing.assert_close(values2, values)
    dlogits, dvalues = torch.randn(S, n, A), torch.randn(S, n)
    shared.backward(x, dlogits, dvalues)
    split.backward(x, dlogits, dvalues, x)
    torch.testing.assert_close(split.g1, shared.g1[..., :H])
    torch.testing.assert_close(split.g1v, shared.g1[..., H:])
    torch.testing.assert_close(split.g2, shared.g2)
    torch.testing.assert_close(split.g3, shared.g3)


def test_mappo_value_reads_the_state_and_the_policy_does_not():
    run = make_run(_config(algo="mappo", steps=1024))
    trainer = BatchTrainer([run], torch.device("cpu"))
    trainer.train()  # the critic is trained: its value depends on the state it was fed
    native = run.venv.venv
    native.seed(5)
    obs = native.reset()
    D, C = trainer.obs_dim, trainer.critic_dim
    x = with_ones(torch.as_tensor(obs.reshape(1, -1, D), dtype=torch.float32))
    critic = torch.as_tensor(native.critic_obs[None], dtype=torch.float32)
    planes = native.envs[0].core.state_space.shape  # (1 + agents, rows, cols)
    size = int(np.prod(planes))
    state = critic[..., :size].reshape(1, -1, *planes)
    assert state[:, :, 1:].sum() > 0  # the agents are on the grid
    moved_state = state.clone()
    moved_state[:, :, 1:] = torch.roll(state[:, :, 1:], 1, dims=-1)  # each agent a cell over
    moved = critic.clone()
    moved[..., :size] = moved_state.reshape(1, -1, size)
    assert critic.shape[-1] == C
    logits, values = (t.clone() for t in trainer.stack.forward(x, with_ones(critic)))
    logits2, values2 = trainer.stack.forward(x, with_ones(moved))
    torch.testing.assert_close(logits2, logits)  # the actor reads its observation alone
    assert (values2 - values).abs().max() > 1e-4  # the critic reads the state


# -- training, saving, loading, evaluating --------------------------------------------------------


def test_separate_parameters_train_apart_save_and_load_per_agent(tmp_path):
    config = _config(shared_parameters=False, eval_envs=["HoleyGridShift_2a"], steps=1024)
    run_dir = tmp_path / config.run_name
    summary = train_batch([config], [run_dir])[0]
    assert summary["method"] == "radius-ppo-sep"
    assert (run_dir / "model.zip").is_file() and (run_dir / "model_agent1.zip").is_file()
    loaded_config, models = load_run(run_dir)
    assert isinstance(models, AgentModels) and models.n_agents == 2
    a, b = (m.policy.state_dict() for m in models.models)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # one network per agent
    # each agent's network moved from its initial parameters
    initial = make_run(config)
    for model, start in zip(models.models, initial.models, strict=True):
        moved = model.policy.action_net.weight - start.policy.action_net.weight
        assert moved.abs().max() > 1e-4
    result = evaluate_run(run_dir, "HoleyGridShift_2a", loaded=(loaded_config, models))
    assert result.returns.shape == (1, 2)
    with pytest.raises(ValueError, match="1 agent\\(s\\), but the policy has one network per"):
        evaluate_run(run_dir, "HoleyGrid_2a:n_agents=1", loaded=(loaded_config, models))
    pickled = load_run(run_dir, trust_pickle=True)[1]
    assert isinstance(pickled, AgentModels)
    obs = np.zeros((1, *models.observation_space.shape), dtype=np.int8)
    act = sb3_policy(models)
    assert act.n_agents == 2  # type: ignore[attr-defined]
    act(obs, True, np.array([1]))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"algo": "mappo"},
        {"algo": "mappo", "shared_parameters": False},
        {"critic": "full", "env": "HoleyGrid", "algo": "a2c", "hyperparams": {"n_steps": 16}},
    ],
)
def test_learning_choices_train_and_evaluate_in_one_batch(tmp_path, kwargs):
    configs = [_config(seed=s, **kwargs) for s in range(2)]
    dirs = [tmp_path / c.run_name for c in configs]
    summaries = train_batch(configs, dirs)
    assert [s["steps"] for s in summaries] == [512, 512]
    for d in dirs:
        config, model = load_run(d)
        target = "HoleyGridShift" if config.env == "HoleyGrid" else "HoleyGridShift_2a"
        assert np.isfinite(evaluate_run(d, target, loaded=(config, model)).mean_return)


def test_batch_of_one_trains_as_in_a_batch_of_two(tmp_path):
    """Separate parameters and the state critic keep the batched trainer's promise: a run trains
    the same alone as beside another."""
    config = _config(algo="mappo", shared_parameters=False, eval_envs=[])
    other = _config(algo="mappo", shared_parameters=False, eval_envs=[], seed=9)
    alone = train_batch([config], [tmp_path / "a" / config.run_name])[0]
    together = train_batch(
        [other, config], [tmp_path / "b" / other.run_name, tmp_path / "b" / config.run_name]
    )[1]
    assert alone["final"] == together["final"]
    m1 = load_run(tmp_path / "a" / config.run_name)[1]
    m2 = load_run(tmp_path / "b" / config.run_name)[1]
    for p, q in zip(m1.models, m2.models, strict=True):
        for key, value in p.policy.state_dict().items():
            torch.testing.assert_close(q.policy.state_dict()[key], value)


@pytest.mark.slow
def test_radius_mappo_learns_holeygrid_2a(tmp_path):
    """Radius MAPPO reaches a Validation Return of 38 on HoleyGrid_2a within 150k steps (seed 1:
    measured at 65,536 steps to 40 with a 300k budget; seeds 0 and 2 at 81,920)."""
    config = RunConfig(
        env="HoleyGrid_2a",
        observation="radius",
        algo="mappo",
        trainer="batched",
        steps=150_000,
        stop=38,
        seed=1,
        eval_envs=[],
    )
    summary = train_batch([config], [tmp_path / config.run_name])[0]
    assert summary["final"]["validation/return"] >= 38
