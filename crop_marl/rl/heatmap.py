"""Action heatmaps (the paper's Figure 4): a policy's greedy action in every free cell of a grid."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..gridworld.grid import ACTIONS, FIELD
from ..gridworld.parallel_env import GridParallelEnv
from ..gridworld.render import layout_rgb
from .evaluate import Policy, policy_agents

NO_ACTION = -1


def action_map(
    policy: Policy, env_options: dict[str, Any], layout_index: int = 0
) -> NDArray[np.int64]:
    """(rows, cols) the greedy action of one agent started on each free cell; −1 elsewhere.

    The env is built with ``env_options`` but one agent, so every cell is seen alone (a policy
    with one network per agent: agent 0's).
    """
    env = GridParallelEnv(**{**env_options, "n_agents": 1, "random_start": False})
    layout = env.core.layouts[layout_index]
    cells = np.argwhere(layout.grid == FIELD)
    observations = []
    for cell in cells:
        obs, _ = env.reset(
            seed=0, options={"starts": [cell.tolist()], "layout_index": layout_index}
        )
        observations.append(obs["agent_0"])
    batch = np.stack(observations)
    if policy_agents(policy) is not None:
        actions = policy(batch, True, np.zeros(len(batch), dtype=np.int64))  # type: ignore[call-arg]
    else:
        actions = policy(batch, True)
    out = np.full(layout.shape, NO_ACTION, dtype=np.int64)
    out[cells[:, 0], cells[:, 1]] = actions
    return out


def plot_action_map(
    ax: Any, env_options: dict[str, Any], actions: NDArray[np.int64], title: str = ""
) -> None:
    """Draw the grid with an arrow per free cell pointing along the chosen action."""
    from matplotlib.patches import Rectangle

    env = GridParallelEnv(**{**env_options, "n_agents": 1})
    layout = env.core.layouts[0]
    img = layout_rgb(layout, tile=1, starts=False)
    ax.imshow(img, interpolation="nearest")
    rows, cols = np.nonzero(actions != NO_ACTION)
    d = ACTIONS[actions[rows, cols]]
    # image rows grow downwards: an Up move (-1 row) is a +y arrow once y is flipped
    ax.quiver(
        cols,
        rows,
        d[:, 1],
        -d[:, 0],
        color="#1f4e99",
        scale=1.6,
        scale_units="xy",
        angles="uv",
        pivot="middle",
        width=0.012,
    )
    for r, c in layout.starts:
        ax.add_patch(Rectangle((c - 0.5, r - 0.5), 1, 1, fill=False, edgecolor="#1f77b4", lw=2))
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def save_action_maps(
    panels: list[tuple[str, dict[str, Any], NDArray[np.int64]]], path: str | Path
) -> Path:
    """One figure with a panel per (title, env_options, action map); written as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.8), squeeze=False)
    for ax, (title, options, actions) in zip(axes[0], panels, strict=True):
        plot_action_map(ax, options, actions, title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
