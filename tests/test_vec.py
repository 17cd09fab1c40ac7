"""The supersuit → SB3 vector stack (crop_marl.rl.vec) and the supersuit 3.11.0 faults it fixes.

Each fix has a test that passes with it and, beside it, the plain supersuit equivalent marked
``xfail(strict=True)``: it shows the fault today and turns red the day upstream fixes it (then
the fix can go). Layout of HoleyGrid (and of HoleyGrid_2a, whose agent_1 starts at (2, 1))::

    #########
    #A HHH G#      agent_0 at (1, 1): Right twice falls in the hole at (1, 3)
    #       #      Up bumps the wall
    #       #
    #       #
    #  HHH  #
    #########
"""

from __future__ import annotations

import subprocess
import sys
import warnings
from typing import Any

import numpy as np
import pytest
import supersuit
from pettingzoo.utils.wrappers import BaseParallelWrapper
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecMonitor

import crop_marl
from crop_marl.gridworld.parallel_env import GridParallelEnv
from crop_marl.rl.evaluate import run_episodes
from crop_marl.rl.seeding import ResetSeeds
from crop_marl.rl.vec import KeepEndedAgents, SeededSB3VecEnv, TeamMonitor, make_vec_env

UP, RIGHT, DOWN, LEFT = range(4)
AGENT = 2


def plain_sb3(par: Any, n_envs: int = 2) -> Any:
    """supersuit's own recipe: pettingzoo_env_to_vec_env_v1 then concat_vec_envs_v1 for SB3."""
    venv = supersuit.pettingzoo_env_to_vec_env_v1(par)
    return supersuit.concat_vec_envs_v1(venv, n_envs, num_cpus=0, base_class="stable_baselines3")


def ours_around(par: Any, n_envs: int = 2) -> SeededSB3VecEnv:
    """Our stack (as make_vec_env builds it) around any parallel env."""
    venv = supersuit.pettingzoo_env_to_vec_env_v1(KeepEndedAgents(par))
    return SeededSB3VecEnv(supersuit.concat_vec_envs_v1(venv, n_envs, num_cpus=0))


def grid_copies(venv: Any) -> list[GridParallelEnv]:
    """The GridParallelEnv inside each copy of a vector stack (ours or plain supersuit)."""
    while not hasattr(venv, "vec_envs"):
        venv = venv.venv
    out = []
    for markov in venv.vec_envs:
        env = markov.par_env
        while not isinstance(env, GridParallelEnv):
            env = env.env
        out.append(env)
    return out


def layout_draws(venv: Any, resets: int) -> list[tuple[bytes, ...]]:
    """Per copy, the maze each of ``resets`` resets drew."""
    draws: list[list[bytes]] = [[] for _ in grid_copies(venv)]
    for _ in range(resets):
        venv.reset()
        for i, env in enumerate(grid_copies(venv)):
            draws[i].append(env.core.layout.grid.tobytes())
    return [tuple(d) for d in draws]


class StripTimeLimit(BaseParallelWrapper):
    """Removes ``TimeLimit.truncated`` from infos: an env that does not set it, as most don't."""

    def step(self, actions):
        obs, rew, term, trunc, infos = self.env.step(actions)
        infos = {
            a: {k: v for k, v in i.items() if k != "TimeLimit.truncated"} for a, i in infos.items()
        }
        return obs, rew, term, trunc, infos


class ClonedByState(GridParallelEnv):
    """A GridParallelEnv pickled by state, as most envs are.

    GridParallelEnv itself is an EzPickle: a pickled copy is rebuilt from the constructor
    arguments with a fresh random state, which hides the fault this class exposes.
    """

    def __getstate__(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


# --- a. seeding ---------------------------------------------------------------------------------


def test_ppo_seeds_and_resets_our_stack_with_a_seed() -> None:
    venv = make_vec_env({"env": "Mazes7", "observation": "radius"}, n_envs=2)
    PPO("MlpPolicy", venv, seed=0, device="cpu")  # calls venv.seed(0)
    assert venv.seed(5) == [5, 6]
    obs = venv.reset(seed=3)
    assert obs.shape == (2, 5, 5)
    for i, env in enumerate(grid_copies(venv)):
        ref = GridParallelEnv("Mazes7", observation="radius")
        ref.reset(seed=3 + i)
        assert env.core.layout is ref.core.layout
    venv.step(np.array([UP, UP]))
    assert np.array_equal(venv.reset(seed=3), obs)


@pytest.mark.xfail(
    strict=True,
    raises=AttributeError,
    reason="supersuit 3.11.0 bug: SB3VecEnvWrapper.seed() calls a "
    "seed() that ConcatVecEnv does not have",
)
def test_plain_supersuit_stack_cannot_be_seeded_by_ppo() -> None:
    PPO("MlpPolicy", plain_sb3(GridParallelEnv("HoleyGrid", observation="radius")), seed=0)


@pytest.mark.xfail(
    strict=True,
    raises=AttributeError,
    reason="supersuit 3.11.0 bug: SB3VecEnvWrapper.reset(seed=...) "
    "calls a seed() that ConcatVecEnv does not have",
)
def test_plain_supersuit_stack_cannot_reset_with_a_seed() -> None:
    plain_sb3(GridParallelEnv("HoleyGrid", observation="radius")).reset(seed=0)


def test_same_seed_same_trajectories() -> None:
    options = {"env": "Mazes7", "observation": "radius"}
    runs = []
    for _ in range(2):
        venv = make_vec_env(options, n_envs=2, seed=11)
        rng = np.random.default_rng(0)
        steps = [venv.reset()]
        for _ in range(150):  # past the end of an episode: auto-resets continue the seeded draws
            steps.append(venv.step(rng.integers(4, size=2))[0])
        runs.append(np.stack(steps))
    assert np.array_equal(runs[0], runs[1])


# --- b. copies share one cloned random state ----------------------------------------------------


def test_copy_i_is_reset_with_seed_plus_i_and_copies_differ() -> None:
    venv = make_vec_env({"env": "Mazes7", "observation": "radius"}, n_envs=4, seed=10)
    draws = layout_draws(venv, resets=8)
    for i, copy_draws in enumerate(draws):
        ref = GridParallelEnv("Mazes7", observation="radius")
        ref.reset(seed=10 + i)
        expected = [ref.core.layout.grid.tobytes()]
        for _ in range(7):
            ref.reset()
            expected.append(ref.core.layout.grid.tobytes())
        assert copy_draws == tuple(expected), f"copy {i} is not GridParallelEnv reset with 10 + {i}"
    assert len(set(draws)) == 4


def test_unseeded_copies_still_draw_their_own_mazes() -> None:
    venv = make_vec_env({"env": "Mazes7", "observation": "radius"}, n_envs=4)
    assert len(set(layout_draws(venv, resets=8))) == 4


def test_reset_seeds_applies_a_seed_once_and_draws_one_only_for_the_first_reset() -> None:
    seeds = ResetSeeds(slots=3)
    first = seeds.take()
    assert isinstance(first, int)  # drawn from OS entropy
    assert seeds.take() is None  # later resets go on with each copy's generator
    assert seeds.seed(7) == [7, 8, 9]
    assert seeds.take() == 7
    assert seeds.take() is None
    assert seeds.take(seed=3) == 3  # a reset's own seed wins


def test_grid_env_copies_are_rebuilt_not_cloned() -> None:
    # Why the plain-supersuit companion below needs ClonedByState: GridParallelEnv copies start
    # from a fresh random state (EzPickle), whatever the original had drawn.
    par = GridParallelEnv("Mazes7", observation="radius")
    par.reset(seed=0)
    venv = supersuit.concat_vec_envs_v1(supersuit.pettingzoo_env_to_vec_env_v1(par), 2)
    assert all(env._np_random is None for env in grid_copies(venv))


def test_our_stack_gives_state_cloned_copies_their_own_seeds() -> None:
    par = ClonedByState("Mazes7", observation="radius")
    par.reset(seed=0)  # its np_random now exists and is cloned into every copy
    assert len(set(layout_draws(ours_around(par, n_envs=4), resets=8))) == 4


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="supersuit 3.11.0 bug: concat_vec_envs_v1 clones one env, "
    "random state included, and resets the copies without seeds",
)
def test_plain_supersuit_copies_draw_the_same_mazes() -> None:
    par = ClonedByState("Mazes7", observation="radius")
    par.reset(seed=0)
    assert len(set(layout_draws(plain_sb3(par, n_envs=4), resets=8))) == 4


# --- c. truncation ------------------------------------------------------------------------------


def check_truncation(venv: Any) -> None:
    """HoleyGrid with max_steps=5 and n_envs=2, the agent bumping the wall: cut at step 5."""
    venv.reset()
    for t in range(1, 6):
        obs, _, dones, infos = venv.step(np.array([UP, UP]))
        for info in infos:  # SB3 reads info.get("TimeLimit.truncated", False)
            assert info.get("TimeLimit.truncated", False) is (t == 5), (t, info)
        assert dones.tolist() == [t == 5] * 2
    for info in infos:
        assert info["terminal_observation"][1, 1] == AGENT  # where it was cut, not the reset obs
    assert obs.shape == (2, 7, 9)


def test_our_stack_marks_truncation_for_sb3() -> None:
    check_truncation(make_vec_env({"env": "HoleyGrid", "observation": "full", "max_steps": 5}, 2))


def test_our_stack_marks_truncation_when_the_env_does_not() -> None:
    check_truncation(ours_around(StripTimeLimit(GridParallelEnv("HoleyGrid", max_steps=5))))


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="supersuit 3.11.0 bug: its SB3 wrapper folds truncations into "
    "dones and never sets info['TimeLimit.truncated']",
)
def test_plain_supersuit_stack_loses_truncation() -> None:
    check_truncation(plain_sb3(StripTimeLimit(GridParallelEnv("HoleyGrid", max_steps=5))))


@pytest.mark.parametrize(
    "actions, event",
    [([RIGHT, RIGHT], "fell_in_hole"), ([DOWN] + [RIGHT] * 6 + [UP], "is_success")],
    ids=["hole", "goal"],
)
def test_termination_at_the_step_limit_is_not_truncation(actions: list[int], event: str) -> None:
    # max_steps equals the episode's length: ending in the hole or the goal on the last allowed
    # step is a termination, so SB3 must not bootstrap it
    venv = make_vec_env(
        {"env": "HoleyGrid", "observation": "full", "max_steps": len(actions)}, n_envs=2
    )
    venv.reset()
    for t, a in enumerate(actions, 1):
        _, _, dones, infos = venv.step(np.array([a, a]))
        assert dones.tolist() == [t == len(actions)] * 2
    for info in infos:
        assert info[event] and info["TimeLimit.truncated"] is False
        assert "terminal_observation" in info


# --- d. agents that end early (black death) -----------------------------------------------------

# HoleyGrid_2a: agent_0 goes Right into the hole at step 2 (return -52); agent_1 goes Right along
# row 2 to (2, 7), then Up into the goal at step 7 (return -7 + 50 = 43).
SCRIPT = [(RIGHT, RIGHT)] * 6 + [(RIGHT, UP)]


def test_keep_ended_agents_marks_the_real_last_step_and_keeps_the_width() -> None:
    n_envs = 2
    venv = make_vec_env({"env": "HoleyGrid_2a", "observation": "full"}, n_envs, seed=0)
    first = venv.reset()
    for t, pair in enumerate(SCRIPT, 1):
        obs, rewards, dones, infos = venv.step(np.array(pair * n_envs))
        assert obs.shape == (2 * n_envs, 7, 9) and rewards.shape == dones.shape == (2 * n_envs,)
        for g in range(0, 2 * n_envs, 2):  # both copies play the same script
            a0, a1 = g, g + 1
            if t < 7:
                assert not dones[a1] and rewards[a1] == -1
            if t == 1:
                assert not dones[a0] and rewards[a0] == -1
            elif t == 2:  # the hole step itself is agent_0's done, and a termination
                assert dones[a0] and rewards[a0] == -51
                assert infos[a0]["fell_in_hole"] and infos[a0]["TimeLimit.truncated"] is False
            else:  # ended: no reward, done (nothing to bootstrap), zero observation
                assert dones[a0] and rewards[a0] == 0
                assert t == 7 or not obs[a0].any()  # at 7 the obs is the next episode's
            if t == 7:  # the last agent ends: the episode resets right here
                assert dones[a1] and rewards[a1] == 49 and infos[a1]["is_success"]
                assert "terminal_observation" in infos[a0] and "terminal_observation" in infos[a1]
                assert infos[a0]["episode"]["l"] == 7
                assert infos[a0]["episode"]["r"] == pytest.approx((-52 + 43) / 2)
    assert np.array_equal(obs, first)  # the reset observation, no all-zero step in between
    _, rewards, dones, _ = venv.step(np.array([UP, UP] * n_envs))
    assert rewards.tolist() == [-1] * 2 * n_envs and not dones.any()


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="supersuit 3.11.0 bug: black_death_v3 tests "
    "terminations & truncations instead of OR, so the episode never ends in time",
)
def test_plain_black_death_ends_the_episode_with_its_last_agent() -> None:
    # Only the fault is asserted. Black death by design marks an ended agent done only when the
    # whole episode ends (ours: at its own last step); that difference stays after a fix.
    par = supersuit.black_death_v3(GridParallelEnv("HoleyGrid_2a", observation="full"))
    venv = plain_sb3(par, n_envs=1)
    first = venv.reset()
    for pair in SCRIPT:
        obs, _, dones, _ = venv.step(np.array(pair))
    assert dones.all() and np.array_equal(obs, first)


def test_widths_stay_fixed_through_terminations() -> None:
    n_envs, n = 2, 4
    venv = make_vec_env({"env": "HoleyGrid_4a", "observation": "radius"}, n_envs, seed=0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    ended = np.zeros(n_envs * n, dtype=bool)
    episodes = early_ends = 0
    for _ in range(1500):
        obs, rewards, dones, infos = venv.step(rng.integers(4, size=n_envs * n))
        assert obs.shape == (n_envs * n, 5, 5)
        assert rewards.shape == dones.shape == (n_envs * n,)
        for g in range(0, n_envs * n, n):
            group = slice(g, g + n)
            before = ended[group].copy()
            assert dones[group][before].all(), "an ended agent came back before the reset"
            assert not rewards[group][before].any(), "an ended agent was rewarded"
            if dones[group].all():
                episodes += 1
                assert "episode" in infos[g] and 1 <= infos[g]["episode"]["l"] <= 100
                assert not any("episode" in i for i in infos[g + 1 : g + n])
                ended[group] = False
            else:
                assert "episode" not in infos[g]
                assert not obs[g : g + n][before].any(), "an ended agent saw more than zeros"
                early_ends += int(np.sum(dones[group] & ~before))
                ended[group] = before | dones[group]
    assert episodes > 10 and early_ends > 10  # both paths were exercised


# --- e. episodes are env episodes, not agent slots ----------------------------------------------


def test_team_monitor_counts_env_episodes() -> None:
    # agent_0 falls in the hole at step 2 (-52), agent_1 bumps the wall until the cut at 5 (-5)
    options = {"env": "HoleyGrid_2a", "observation": "full", "max_steps": 5}
    venv = make_vec_env(options, n_envs=2, seed=0)
    venv.reset()
    seen = []
    for t in range(1, 11):
        _, _, _, infos = venv.step(np.array([RIGHT, LEFT] * 2))
        seen += [(t, slot, i["episode"]) for slot, i in enumerate(infos) if "episode" in i]
    assert [(t, slot) for t, slot, _ in seen] == [(5, 0), (5, 2), (10, 0), (10, 2)]
    assert all(ep["r"] == pytest.approx(-28.5) and ep["l"] == 5 for _, _, ep in seen)
    assert venv.episode_count == 4


def test_vec_monitor_counts_an_episode_per_agent_slot() -> None:
    # both agents bump walls until the cut, so every slot ends with the env: VecMonitor still
    # counts two episodes for each env episode, TeamMonitor one
    options = {"env": "HoleyGrid_2a", "observation": "full", "max_steps": 5}
    team = make_vec_env(options, n_envs=2, seed=0)
    per_slot = VecMonitor(make_vec_env(options, n_envs=2, seed=0).venv)
    for venv in (team, per_slot):
        venv.reset()
        for _ in range(10):
            venv.step(np.array([UP, LEFT] * 2))
    assert team.episode_count == 4
    assert per_slot.episode_count == 2 * team.episode_count


class SlotScript:
    """An SB3-like model acting by slot: agent_0 Right, agent_1 Left."""

    def predict(
        self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        return np.array([RIGHT, LEFT] * (len(obs) // 2)), None


def test_sb3_evaluate_policy_counts_agent_slots_run_episodes_counts_episodes() -> None:
    options = {"env": "HoleyGrid_2a", "observation": "full", "max_steps": 5}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "not wrapped with a Monitor"
        returns, lengths = evaluate_policy(
            SlotScript(),
            make_vec_env(options, n_envs=1).venv,
            n_eval_episodes=2,
            return_episode_rewards=True,
        )
    # two "episodes" out of one env episode: each agent's return and its own length
    assert returns == [-52, -5] and lengths == [2, 5]

    def by_row(batch: np.ndarray, deterministic: bool) -> np.ndarray:  # agent_0 is on row 1
        return np.array([RIGHT if np.argwhere(o == AGENT)[0][0] == 1 else LEFT for o in batch])

    result = run_episodes(by_row, options, episodes=1, deterministic=True)
    assert result.returns.tolist() == [[-52, -5]] and result.lengths.tolist() == [5]


def test_team_monitor_rejects_slots_that_do_not_split_into_groups() -> None:
    venv = make_vec_env({"env": "HoleyGrid", "observation": "radius"}, n_envs=3)
    with pytest.raises(ValueError, match="3 slots"):
        TeamMonitor(venv.venv, agents_per_env=2)


@pytest.mark.parametrize("n_envs", [0, -1, 1.5, "2"])
def test_make_vec_env_rejects_bad_n_envs(n_envs: Any) -> None:
    with pytest.raises(ValueError, match="n_envs"):
        make_vec_env({"env": "HoleyGrid"}, n_envs=n_envs)


# --- the public entry point -------------------------------------------------------------------


def test_make_vec_env_is_public_and_trains_sb3s_ppo() -> None:
    assert crop_marl.make_vec_env is make_vec_env and "make_vec_env" in crop_marl.__all__
    venv = crop_marl.make_vec_env({"env": "HoleyGrid_2a", "observation": "radius"}, 2, seed=0)
    assert venv.num_envs == 4  # 2 copies x 2 agents, one shared policy
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", n_steps=32, batch_size=64)
    model.learn(total_timesteps=128)
    assert model.num_timesteps >= 128


def test_import_crop_marl_loads_no_training_library() -> None:
    code = (
        "import sys, crop_marl\n"
        "heavy = ('torch', 'stable_baselines3', 'supersuit', 'matplotlib')\n"
        "print([m for m in heavy if m in sys.modules])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
