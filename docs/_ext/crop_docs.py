"""Sphinx extension: the environment and observation pages, generated from the registry.

At ``builder-inited`` it writes ``envs/`` (an index and a page per registered environment),
``observations/`` (a page per observation type), ``cli.md`` (the command line's reference, from
its argument parser), ``reference.md`` (the env module's docstring) and their pictures
(``_generated/``) into the documentation's source folder, drawn with the package's own render
functions. Nothing there is kept by hand: a new entry in ``envs/registry.toml`` gets its page at
the next ``make docs``. A file is rewritten only when its content changes, so Sphinx rebuilds
only what moved.
"""

from __future__ import annotations

import inspect
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

import crop_marl
from crop_marl.gridworld import registry
from crop_marl.gridworld.augment import Rad
from crop_marl.gridworld.crop import TIE_RULES, Action, Full, Object, Radius
from crop_marl.gridworld.grid import CODE_NAMES, GOAL_REWARD, HOLE_REWARD, STEP_REWARD
from crop_marl.gridworld.parallel_env import GridParallelEnv, env_id_name
from crop_marl.gridworld.render import coverage_rgb, layout_rgb, mosaic

OBSERVATIONS = {"full": Full, "radius": Radius, "action": Action, "object": Object, "rad": Rad}
"""The observation types with a page, by the name ``observation=`` takes."""
SHAPE_ENVS = ("HoleyGrid", "HoleyGrid_2a", "Maze7", "Maze15")
"""Where each observation page shows its space."""
MAZE_SIZES = (7, 11, 15, 21, 31)
"""The Mazes family page's pictures."""
MOSAIC_COUNT = 20

ARGUMENTS = {
    "observation": "what each agent observes: a name, a dict with parameters, or a list "
    "(see [Observations](../observations/index.md))",
    "n_agents": "agents on the grid (extra ones start on free cells of column 1, then 2, ...)",
    "max_steps": "the step limit (through `gymnasium.make`: `max_episode_steps`)",
    "max_cycles": "PettingZoo's name for `max_steps`",
    "random_start": "every agent starts on a random free cell at each reset",
    "render_mode": '`"ansi"`, `"rgb_array"`, or `"human"` (pygame, the `human` extra)',
    "step_limit": '`"truncate"` (Gymnasium\'s meaning) or `"terminate"` (the paper\'s code)',
    "size": "odd side length, 5 to 101 (the largest layout side)",
    "pool_size": "mazes in the pool, one drawn at each reset; 0: a fresh maze at every reset",
    "pool_seed": "seeds the pool (the same arguments give the same pool), >= 0",
    "generator": '`"dfs"` (depth-first), `"wilson"` (uniform spanning trees) or `"paper"`',
    "distinct": "redraw duplicates, so the pool holds `pool_size` different mazes (refused at "
    "once where a size cannot hold that many)",
}
"""What each keyword argument of :class:`GridParallelEnv` means (the build fails on one
without an entry here, so a new argument cannot go undocumented)."""


def _write(path: Path, content: str | bytes) -> None:
    data = content.encode() if isinstance(content, str) else content
    if path.exists() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def _box(space: Any) -> str:
    low, high = np.unique(space.low), np.unique(space.high)
    bounds = (
        f"[{low[0]}, {high[0]}]"
        if len(low) == 1 and len(high) == 1
        else f"[{low.min()}..{low.max()}, {high.min()}..{high.max()}]"
    )
    return f"`Box{bounds}`, shape `{tuple(space.shape)}`, `{space.dtype}`"


def _picture(spec: registry.EnvSpec) -> np.ndarray:
    if len(spec.layouts) > 1:
        return mosaic([layout_rgb(layout, 12) for layout in spec.layouts[:MOSAIC_COUNT]], 10)
    return layout_rgb(spec.layouts[0])


def _arguments(name: str, spec: registry.EnvSpec, family: bool) -> list[str]:
    params = inspect.signature(GridParallelEnv.__init__).parameters
    maze = set(registry.MAZE_OPTIONS)
    defaults: dict[str, Any] = {
        "n_agents": spec.n_agents,
        "max_steps": spec.max_steps,
    }
    if family:
        defaults.update(registry.entry(name)["mazes"])
        defaults["max_steps"] = "100 · ⌈size² / 200⌉"
    lines = ["| argument | meaning | default here |", "|---|---|---|"]
    for arg, param in params.items():
        if arg in ("self", "env") or (arg in maze and not family):
            continue
        if arg not in ARGUMENTS:
            raise RuntimeError(f"GridParallelEnv argument {arg!r} has no entry in ARGUMENTS")
        default = defaults.get(arg, param.default)
        shown = default if isinstance(default, str) and "·" in default else repr(default)
        if arg == "observation" and default is None:
            shown = "None` (Full: the grid itself)`"
        lines.append(f"| `{arg}` | {ARGUMENTS[arg]} | `{shown}` |")
    return lines


def _observation_rows(name: str) -> list[str]:
    rows = ["| observation | space |", "|---|---|"]
    for obs in OBSERVATIONS:
        env = crop_marl.parallel_env(name, observation=obs)
        space = env.observation_space(env.possible_agents[0])
        rows.append(f"| [{obs}](../observations/{obs}.md) | {_box(space)} |")
    env = crop_marl.parallel_env(name)
    rows.append(f"| `state()` (all agents) | {_box(env.state_space)} |")
    return rows


def env_page(name: str, images: Path) -> str:
    entry = registry.entry(name)
    family = "mazes" in entry
    spec = registry.get_spec(name)
    rows, cols = spec.layouts[0].shape
    _write(images / f"env_{name}.png", _png(_picture(spec)))
    if spec.fresh is not None:
        optimal = "depends on the maze drawn"
    elif spec.is_pool:
        optimal = f"{spec.optimal_return:g} (mean over the pool's draws)"
    else:
        optimal = f"{spec.optimal_return:g}" + (" (agent_0)" if spec.n_agents > 1 else "")
    layouts = "1"
    if spec.is_pool:
        layouts = f"{len(spec.layouts)} ({len(set(spec.layouts))} distinct), one drawn each reset"
    evaluated = ", ".join(f"[{e}]({e}.md)" for e in spec.evaluate_on) or "—"
    protocol = spec.protocol
    how = "greedy" if protocol.deterministic else "sampled"
    gym_id = f"`crop_marl/{name}-v0`" if spec.n_agents == 1 else "— (several agents)"
    agents = ", ".join(f"`agent_{i}`" for i in range(spec.n_agents))
    caption = (
        f"The first {min(MOSAIC_COUNT, len(spec.layouts))} of its {len(spec.layouts)} layouts"
        if len(spec.layouts) > 1
        else "The layout, the agents at their start cells"
    )
    text = [
        f"# {name}",
        "",
        f"![{name}](../_generated/env_{name}.png)",
        "",
        f"*{caption}.*",
        "",
        "| | |",
        "|---|---|",
        f"| the paper's name | {spec.paper or '— (beyond the paper)'} |",
        f"| agents | {spec.n_agents}: {agents} |",
        f"| size | {rows} × {cols} |",
        f"| layouts | {layouts} |",
        f"| optimal return | {optimal} |",
        f"| step limit | {spec.max_steps if not family else '100 · ⌈size² / 200⌉'} |",
        f"| evaluated on | {evaluated} |",
        f"| evaluation | {protocol.episodes} {how} episode{'s' * (protocol.episodes != 1)} |",
        f"| Gymnasium id | {gym_id} |",
        f"| PettingZoo name | `{env_id_name(name)}` |",
        "",
        "```python",
        "import crop_marl",
        f'env = crop_marl.parallel_env("{name}", observation="radius")  # PettingZoo Parallel',
        f'aec = crop_marl.env("{name}")  # PettingZoo AEC',
    ]
    if spec.n_agents == 1:
        text += ["import gymnasium", f'gym_env = gymnasium.make("crop_marl/{name}-v0")']
    text += [
        "```",
        "",
        "## Rewards",
        "",
        f"{STEP_REWARD:g} a step for every acting agent; {GOAL_REWARD:+g} on entering a goal and "
        f"{HOLE_REWARD:+g} on entering a hole, either ending that agent; everyone still on the "
        f"grid is truncated at the step limit. The whole rules: [Rules](../rules.md).",
        "",
        "## Keyword arguments",
        "",
        *_arguments(name, spec, family),
        "",
        "## Reset options",
        "",
        "| option | meaning |",
        "|---|---|",
    ]
    if spec.is_pool and spec.fresh is None:
        text.append(
            f"| `layout_index` | which layout of the pool, 0 … {len(spec.layouts) - 1} (default: "
            "drawn from the env's generator); the reset infos hold the one drawn |"
        )
    text += [
        "| `starts` | (n_agents, 2) start cells, overriding the default and `random_start` |",
        "",
        "Other keys are ignored, as PettingZoo's API test expects, except one that looks like a "
        "misspelling of these (`layuot_index`), which is refused.",
        "",
        "## Observation spaces",
        "",
        "Each agent's space, with each observation's default parameters:",
        "",
        *_observation_rows(name),
        "",
        f"Actions: `Discrete(4)`, `action_meanings` `{GridParallelEnv.action_meanings}`.",
        "",
    ]
    if family:
        text += _family_section(name, images)
    return "\n".join(text)


def _family_section(name: str, images: Path) -> list[str]:
    text = [
        "## The family",
        "",
        f"`{name}` is a family in the manner of Procgen's `num_levels` / `start_level`: its "
        "keyword arguments draw a pool (`pool_size`, `pool_seed`) of mazes of an odd `size` "
        "from 5 to 101 (the largest layout side) from a generator; `pool_size=0` draws a fresh "
        "maze at every reset from the env's seeded generator. Its step limit follows the size:",
        "",
        "| size | step limit |",
        "|---|---|",
    ]
    for size in MAZE_SIZES:
        text.append(f"| {size} | {registry.maze_max_steps(size)} |")
    sizes = ", ".join(f"{s} × {s}" for s in MAZE_SIZES)
    text += ["", f"One maze of each size, {sizes} (`dfs`, `pool_seed=0`):", ""]
    for size in MAZE_SIZES:
        spec = registry.get_spec(name, size=size, pool_size=1)
        _write(images / f"family_{name}_{size}.png", _png(layout_rgb(spec.layouts[0], 8)))
        text.append(f"![{size}×{size}](../_generated/family_{name}_{size}.png)")
    text += ["", "The first five mazes of each generator at 15 × 15:", ""]
    for generator in ("paper", "dfs", "wilson"):
        spec = registry.get_spec(name, size=15, pool_size=5, generator=generator)
        image = mosaic([layout_rgb(layout, 8) for layout in spec.layouts], 5)
        _write(images / f"family_{name}_{generator}.png", _png(image))
        text += [
            f"`{generator}`:",
            "",
            f"![{generator}](../_generated/family_{name}_{generator}.png)",
            "",
        ]
    text += [
        "```python",
        f'env = crop_marl.parallel_env("{name}", size=21, pool_size=500, pool_seed=7, '
        'generator="wilson")',
        f'env = gymnasium.make("crop_marl/{name}-v0", size=9, pool_size=0)  # new maze a reset',
        "```",
        "",
    ]
    return text


def envs_index(names: list[str]) -> str:
    text = [
        "# Environments",
        "",
        "Every environment registered in `envs/registry.toml`, one page each (this index and the "
        "pages are generated from the registry at every build; `crop-marl envs` prints the same "
        "table). The rules they share: [Rules](../rules.md).",
        "",
        "| name | paper | agents | size | optimal return | step limit | evaluated on |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        spec = registry.get_spec(name)
        rows, cols = spec.layouts[0].shape
        optimal = f"{spec.optimal_return:g}" if spec.fresh is None else "—"
        family = "mazes" in registry.entry(name)
        limit = "follows size" if family else str(spec.max_steps)
        evaluated = ", ".join(spec.evaluate_on) or "—"
        text.append(
            f"| [{name}]({name}.md) | {spec.paper or '—'} | {spec.n_agents} | {rows} × {cols} "
            f"| {optimal} | {limit} | {evaluated} |"
        )
    text += ["", "```{toctree}", ":hidden:", "", *names, "```", ""]
    return "\n".join(text)


def _doc(cls: type) -> str:
    return inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0].replace("\n", " ")


def observation_page(obs: str, images: Path) -> str:
    cls = OBSERVATIONS[obs]
    pictures = []
    for name, starts in (("HoleyGrid", [[3, 4]]), ("HoleyGrid_2a", [[3, 2], [3, 6]])):
        env = crop_marl.parallel_env(name, observation=obs)
        env.reset(seed=0, options={"starts": starts})
        image = coverage_rgb(env.core.world, env.core.observation)
        _write(images / f"obs_{obs}_{name}.png", _png(image))
        pictures.append(f"![{obs} on {name}](../_generated/obs_{obs}_{name}.png)")
    text = [
        f"# {cls.__name__}",
        "",
        _doc(cls),
        "",
        *pictures,
        "",
        "*The cells it reads (tinted), for one agent at the centre of HoleyGrid and for two "
        "agents on HoleyGrid_2a, each in its colour.*",
        "",
        f'`observation="{obs}"`, or with parameters `{{"type": "{obs}", ...}}`; on the command '
        f"line `--observation {obs}:name=value`. API: {{class}}`crop_marl.{cls.__name__}`.",
        "",
        "## Parameters",
        "",
    ]
    if cls.params:
        text += ["| parameter | takes |", "|---|---|"]
        text += [f"| `{p}` | {what} |" for p, what in cls.params.items()]
    else:
        text.append("None.")
    text += ["", "## Shapes", "", "| env | space |", "|---|---|"]
    for name in SHAPE_ENVS:
        env = crop_marl.parallel_env(name, observation=obs)
        text.append(f"| [{name}](../envs/{name}.md) | {_box(env.observation_space('agent_0'))} |")
    text.append("")
    if cls is Object:
        codes = ", ".join(f"{c} {n}" for c, n in CODE_NAMES.items())
        text += [
            "Each row is the (row, col) offset from the agent to one of the η nearest cells of a "
            "type, types in the order of `objects` (default: the types the env holds, in code "
            f"order; codes: {codes}); a type the layout lacks gives (0, 0) rows.",
            "",
            "## Ties",
            "",
            f"Cells at equal distance are ordered by `ties`, one of {', '.join(TIE_RULES)}. "
            + inspect.cleandoc(_tie_doc()),
            "",
        ]
    return "\n".join(text)


def _tie_doc() -> str:
    import crop_marl.gridworld.crop as crop

    source = Path(crop.__file__).read_text()
    start = source.index('TIE_RULES = ("reading"')
    doc = source[source.index('"""', start) + 3 :]
    return doc[: doc.index('"""')].replace(":mod:`.legacy_argsort`", "`legacy_argsort`")


def observations_index() -> str:
    text = [
        "# Observations",
        "",
        "What an agent observes, applied to its own *full observation* (the grid of cell codes "
        "with itself as 2 and any other agent as 5). The CROPs (Radius, Action, Object) are the "
        "paper's; Full and RAD are its baselines. Compose types with a list or `+` "
        '(`"radius+object"`: one flat vector).',
        "",
        "| observation | what it is |",
        "|---|---|",
    ]
    text += [f"| [{obs}]({obs}.md) | {_doc(cls)} |" for obs, cls in OBSERVATIONS.items()]
    text += ["", "```{toctree}", ":hidden:", "", *OBSERVATIONS, "```", ""]
    return "\n".join(text)


def cli_page() -> str:
    """The command line's reference: every subcommand's ``--help``, from the parser itself."""
    import argparse

    from crop_marl.cli import build_parser

    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal: the same on every machine
    parser = build_parser()
    parser.prog = "crop-marl"
    text = [
        "# Command line",
        "",
        "`crop-marl` (also `python -m crop_marl`); this page is each command's `--help`, "
        "generated from the argument parser at every build. Commands that train or load a "
        "model need the `train` extra and say so in one line when it is missing.",
        "",
        "```text",
        parser.format_help().rstrip(),
        "```",
        "",
    ]
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for action in actions:
        helps = {c.dest: c.help for c in action._choices_actions}
        for command, sub in action.choices.items():
            sub.prog = f"crop-marl {command}"
            text += [f"## crop-marl {command}", "", helps.get(command) or "", ""]
            text += ["```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(text)


def environment_reference() -> str:
    """The Parallel env module's docstring (Markdown): its arguments, spaces, rules, infos."""
    import crop_marl.gridworld.parallel_env as module

    return inspect.cleandoc(module.__doc__ or "") + "\n"


def generate(srcdir: Path) -> None:
    images = srcdir / "_generated"
    names = registry.names()
    for name in names:
        _write(srcdir / "envs" / f"{name}.md", env_page(name, images))
    _write(srcdir / "envs" / "index.md", envs_index(names))
    for obs in OBSERVATIONS:
        _write(srcdir / "observations" / f"{obs}.md", observation_page(obs, images))
    _write(srcdir / "observations" / "index.md", observations_index())
    _write(srcdir / "cli.md", cli_page())
    _write(srcdir / "reference.md", environment_reference())


def _on_builder_inited(app: Any) -> None:
    generate(Path(app.srcdir))


def setup(app: Any) -> dict[str, Any]:
    app.connect("builder-inited", _on_builder_inited)
    return {"version": "1", "parallel_read_safe": True}
