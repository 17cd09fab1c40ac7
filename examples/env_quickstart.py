"""The environment suite alone (the bare ``pip install crop-marl``): no torch, no SB3.

python examples/env_quickstart.py        # a second

PettingZoo Parallel and AEC, Gymnasium with its own step limit, the global state for centralised
critics, and Procgen-style generated mazes, each played with random actions.
"""

from __future__ import annotations

import gymnasium
import numpy as np

import crop_marl


def parallel_episode(env, rng: np.random.Generator, seed: int = 0) -> dict[str, float]:
    """One episode of random joint actions; each agent's return."""
    env.reset(seed=seed)
    returns = dict.fromkeys(env.possible_agents, 0.0)
    while env.agents:
        actions = {a: int(rng.integers(4)) for a in env.agents}
        _, rewards, _, _, _ = env.step(actions)
        for agent, reward in rewards.items():
            returns[agent] += reward
    return returns


def main() -> None:
    rng = np.random.default_rng(0)

    # PettingZoo Parallel: two agents, each seeing the Radius CROP around itself
    env = crop_marl.parallel_env("HoleyGrid_2a", observation="radius", render_mode="ansi")
    obs, _ = env.reset(seed=0)
    print(env.render())
    print(f"agent_0 observes {obs['agent_0'].shape}; the critic's state() is {env.state().shape}")
    print("HoleyGrid_2a, random actions:", parallel_episode(env, rng))

    # PettingZoo AEC: PettingZoo's own conversion of the same env
    aec = crop_marl.env("Mazes7", observation={"type": "object", "eta": 2})
    aec.reset(seed=0)
    for _agent in aec.agent_iter(max_iter=20):
        *_, terminated, truncated, _ = aec.last()
        aec.step(None if terminated or truncated else int(rng.integers(4)))
    par = aec.unwrapped  # the Parallel env inside: read-only layout and positions
    print(
        f"Mazes7 (AEC): layout {par.layout_index} of the pool, agents at {par.agent_positions}"
        f" ({', '.join(par.action_meanings)})"
    )

    # Gymnasium, one agent; the step limit is Gymnasium's max_episode_steps alone
    gym_env = gymnasium.make("crop_marl/Maze7-v0", observation="action", max_episode_steps=30)
    gym_env.reset(seed=0)
    total, steps, done = 0.0, 0, False
    while not done:
        _, reward, terminated, truncated, info = gym_env.step(int(rng.integers(4)))
        total, steps, done = total + reward, steps + 1, terminated or truncated
    print(f"Maze7 (Gymnasium): return {total:.0f} in {steps} steps, goal: {info['is_success']}")

    # Procgen-style mazes: a pool of 500 21x21 mazes, and a fresh maze at every reset
    mazes = crop_marl.parallel_env("Mazes", size=21, pool_size=500, pool_seed=7, generator="dfs")
    print("Mazes 21x21 (pool of 500):", parallel_episode(mazes, rng))
    fresh = gymnasium.make("crop_marl/Mazes-v0", size=9, pool_size=0, generator="wilson")
    first = fresh.reset(seed=1)[0]
    print(
        "a fresh 9x9 maze each reset; seed 1 again gives the same one:",
        bool((fresh.reset(seed=1)[0] == first).all()),
    )


if __name__ == "__main__":
    main()
