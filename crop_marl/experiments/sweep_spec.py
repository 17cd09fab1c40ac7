"""Experiment specs: a small grid of runs — experiments × methods × seeds — read from TOML.

A spec file (see ``examples/specs/``)::

    name = "benchmark"              # optional; default: the file's stem
    description = "..."             # optional
    seeds = 8                       # seeds 0..7, or a list: [0, 3, 5]

    [defaults]                      # optional: RunConfig fields for every run
    n_envs = 4
    eval_every = 8192

    [[experiment]]                  # one per training env (and budget)
    env = "Mazes7"                  # training env: registered name or layout file
    name = "Mazes7"                 # optional; default: env. Runs go to OUT/<name>/<run_name>
    steps = 200_000
    stop = 40                       # optional: a number, "env" (the env's threshold) or false
    eval_envs = ["Maze7"]           # optional; default: the registry's evaluate_on
    methods = ["radius-ppo"]        # optional: a subset of the methods below, by name
    seeds = 32                      # optional: this experiment's own seeds (a count or a list)

    [[method]]
    observation = "radius"          # a name, an inline table {type = "object", eta = 2}, or a list
    algo = "ppo"                    # optional; default "ppo"
    name = "radius-ppo"             # optional; default: the run's method label (radius-ppo)
    hyperparams = { n_steps = 256 } # optional SB3 keyword overrides
    trainer = "batched"             # optional, any level: many runs per process (rl/batched.py)

Every run is a :class:`crop_marl.rl.train.RunConfig`: its defaults, then ``[defaults]``, then the
experiment's keys, then the method's (``hyperparams`` tables are merged key by key). Any RunConfig
field except ``seed`` may be set at any of the three levels, except that ``env`` belongs to an
experiment and ``observation``/``algo`` to a method. Every mistake is a :class:`SpecError` naming
the file, the table and the key, and what is allowed.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from ..gridworld.engine import STEP_LIMITS
from ..gridworld.registry import get_spec
from ..rl.checks import check_name, finite
from ..rl.choices import ALGO_CHOICES, CRITICS, DETERMINISTIC, EVAL_TIMINGS, TRAINERS
from ..rl.config import MAX_SEED, RunConfig

TOP_KEYS = frozenset({"name", "description", "seeds", "defaults", "experiment", "method"})
SHARED_KEYS = frozenset(
    f.name for f in fields(RunConfig) if f.name not in {"seed", "env", "observation", "algo"}
)
EXPERIMENT_KEYS = SHARED_KEYS | {"name", "env", "methods", "seeds"}
METHOD_KEYS = SHARED_KEYS | {"name", "observation", "algo"}

_POSITIVE_INT = (
    "steps",
    "n_envs",
    "eval_every",
    "eval_episodes",
    "threads",
    "n_agents",
    "max_steps",
)
_BOOL = ("random_start", "eval_deterministic", "rad_eval_augment", "fast_torch")
MAX_SEEDS = 1000
"""Seeds a spec may run (the paper: 8)."""


class SpecError(ValueError):
    """A spec file that cannot be run; the message names the file, the table and the key."""


@dataclass(frozen=True)
class PlannedRun:
    """One run of a sweep: its experiment folder and its full config."""

    experiment: str
    method: str
    config: RunConfig

    @property
    def key(self) -> str:
        """``experiment/run_name``, what ``--only`` patterns match."""
        return f"{self.experiment}/{self.config.run_name}"

    def run_dir(self, out: str | Path) -> Path:
        return Path(out) / self.experiment / self.config.run_name


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated spec (the result of :func:`load_spec`)."""

    name: str
    description: str
    seeds: tuple[int, ...]
    defaults: dict[str, Any]
    experiments: tuple[dict[str, Any], ...]
    methods: tuple[dict[str, Any], ...]
    source: str

    def runs(self, seeds: int | None = None, steps_scale: float = 1.0) -> list[PlannedRun]:
        """Every (experiment, method, seed) as a :class:`PlannedRun`, seed by seed, in spec order.

        Args:
            seeds: use seeds 0..seeds-1 instead of the spec's.
            steps_scale: multiply every run's step budget (rounded; a budget below one
                rollout is refused); evaluation spacing and early stopping are unchanged.

        Raises:
            SpecError: a bad ``seeds``/``steps_scale``, or a config RunConfig rejects.
        """
        if seeds is not None and (
            isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS
        ):
            raise SpecError(
                f"{self.source}: --seeds must be an integer in [1, {MAX_SEEDS}], got {seeds!r}"
            )
        if not (
            isinstance(steps_scale, (int, float)) and math.isfinite(steps_scale) and steps_scale > 0
        ):
            raise SpecError(f"{self.source}: --steps-scale must be > 0, got {steps_scale!r}")
        override = tuple(range(seeds)) if seeds is not None else None
        seed_lists = {e["name"]: override or e.get("seeds", self.seeds) for e in self.experiments}
        methods = {m["name"]: m for m in self.methods}
        runs = []
        # seed-major: a sweep stopped half-way holds every method with the same seeds
        for seed in sorted(set().union(*seed_lists.values())):
            for exp in self.experiments:
                if seed not in seed_lists[exp["name"]]:
                    continue
                for method_name in exp["methods"]:
                    method = methods[method_name]
                    config = _config(self.defaults, exp, method, seed)
                    config.steps = max(1, round(config.steps * steps_scale))
                    if steps_scale != 1:
                        try:
                            config.check_budget(config.n_agents or get_spec(config.env).n_agents)
                        except ValueError as err:
                            raise SpecError(
                                f"{self.source}: --steps-scale {steps_scale:g}: "
                                f"{exp['name']}/{config.run_name}: {err}"
                            ) from None
                    runs.append(PlannedRun(exp["name"], method_name, config))
        return runs

    def resolved(self, runs: list[PlannedRun], **options: Any) -> dict[str, Any]:
        """The spec as run: its tables, the options given and every run's full config."""
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "seeds": list(self.seeds),
            "defaults": self.defaults,
            "experiments": list(self.experiments),
            "methods": list(self.methods),
            "options": options,
            "runs": [
                {
                    "experiment": r.experiment,
                    "method": r.method,
                    "run_name": r.config.run_name,
                    "config": r.config.to_json(),
                }
                for r in runs
            ],
        }


def bundled_specs_dir() -> Path:
    """The experiment specs shipped with the package (in the wheel), else the repository's."""
    package = Path(__file__).parent.parent  # crop_marl/ (this file is crop_marl/experiments/…)
    packaged = package / "specs"
    return packaged if packaged.is_dir() else package.parent / "examples" / "specs"


def bundled_specs() -> list[str]:
    """The names of the bundled specs (``paper``, ``tiny``, …), sorted."""
    return sorted(p.stem for p in bundled_specs_dir().glob("*.toml"))


def resolve_spec(spec: str | Path) -> Path:
    """A spec file: ``spec`` itself when it is a file, else the bundled spec of that name.

    Raises:
        SpecError: a path that is no file, or a name that is no bundled spec (the message
            lists them).
    """
    path = Path(spec)
    if path.is_file():
        return path
    if path.name != str(spec) or path.suffix:  # a path, not a name
        raise SpecError(f"spec file {str(path)!r} does not exist")
    bundled = bundled_specs_dir() / f"{path.name}.toml"
    if bundled.is_file():
        return bundled
    raise SpecError(
        f"spec {str(spec)!r} is neither a file nor a bundled spec "
        f"(bundled: {', '.join(bundled_specs())})"
    )


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file, or a bundled spec given by name (``"paper"``).

    Raises:
        SpecError: no such file or bundled spec, not TOML, or it breaks the schema (see the
            module docstring).
    """
    path = resolve_spec(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SpecError(f"{path}: not valid TOML: {err}") from None
    return parse_spec(data, source=str(path))


def parse_spec(data: dict[str, Any], source: str = "<spec>") -> SweepSpec:
    """Validate a spec given as a dict (what the TOML file holds); see :func:`load_spec`."""
    _keys(data, TOP_KEYS, source, "the top level")
    name = data.get("name", Path(source).stem)
    _check(isinstance(name, str) and name, source, "name", name, "a non-empty string")
    description = data.get("description", "")
    _check(isinstance(description, str), source, "description", description, "a string")
    seeds = _seeds(data.get("seeds", 1), source)

    defaults = data.get("defaults", {})
    _check(isinstance(defaults, dict), source, "defaults", defaults, "a table")
    _keys(defaults, SHARED_KEYS, source, "[defaults]")
    _fields(defaults, source, "[defaults]")

    raw_methods = data.get("method")
    _check(
        isinstance(raw_methods, list)
        and raw_methods
        and all(isinstance(m, dict) for m in raw_methods),
        source,
        "method",
        raw_methods,
        "at least one [[method]] table",
    )
    methods = [_method(m, i, source) for i, m in enumerate(raw_methods)]
    names = [m["name"] for m in methods]
    for n in names:
        if names.count(n) > 1:
            raise SpecError(
                f"{source}: two [[method]] tables are named {n!r}; give one of them another 'name'"
            )

    raw_exps = data.get("experiment")
    _check(
        isinstance(raw_exps, list) and raw_exps and all(isinstance(e, dict) for e in raw_exps),
        source,
        "experiment",
        raw_exps,
        "at least one [[experiment]] table",
    )
    experiments = [_experiment(e, i, names, source) for i, e in enumerate(raw_exps)]
    exp_names = [e["name"] for e in experiments]
    for n in exp_names:
        if exp_names.count(n) > 1:
            raise SpecError(
                f"{source}: two [[experiment]] tables are named {n!r} (the name defaults to the "
                "env); give one of them another 'name'"
            )

    spec = SweepSpec(name, description, seeds, defaults, tuple(experiments), tuple(methods), source)
    _validate_runs(spec)
    return spec


def _where(source: str, table: str, key: str | None = None) -> str:
    return f"{source}: {table}" + (f", key {key!r}" if key else "")


def _check(
    ok: Any, source: str, key: str, value: Any, allowed: str, table: str = "the top level"
) -> None:
    if not ok:
        raise SpecError(f"{_where(source, table, key)}: expected {allowed}, got {value!r}")


def _keys(table: dict[str, Any], allowed: frozenset[str], source: str, where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise SpecError(
            f"{source}: {where}: unknown key {unknown[0]!r}; allowed: {', '.join(sorted(allowed))}"
        )


def _seeds(value: Any, source: str, table: str = "the top level") -> tuple[int, ...]:
    if _is_int(value) and 1 <= value <= MAX_SEEDS:
        return tuple(range(value))
    listed = (
        isinstance(value, list)
        and 0 < len(value) <= MAX_SEEDS
        and all(_is_int(v) and 0 <= v <= MAX_SEED for v in value)
    )
    if listed and len(set(value)) == len(value):
        return tuple(value)
    raise SpecError(
        f"{_where(source, table, 'seeds')}: expected a count >= 1 (seeds 0..N-1, at most "
        f"{MAX_SEEDS}) or a list of at most {MAX_SEEDS} distinct integers in [0, {MAX_SEED}], "
        f"got {value!r}"
    )


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# key -> (accepts the value, what is allowed): the checks RunConfig.validate does not make
_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    **{k: (lambda v: _is_int(v) and v >= 1, "a positive integer") for k in _POSITIVE_INT},
    **{k: (lambda v: isinstance(v, bool), "true or false") for k in _BOOL},
    "stop": (
        lambda v: finite(v) or (isinstance(v, (str, bool)) and v in ("env", False)),
        'a return to stop at (a finite number), "env" (the env\'s threshold) or false (no stop)',
    ),
    "eval_envs": (
        lambda v: isinstance(v, list) and all(isinstance(x, (str, dict)) for x in v),
        'a list of env names (e.g. ["Maze7", "HoleyGrid:n_agents=4"])',
    ),
    "hyperparams": (lambda v: isinstance(v, dict), "a table of SB3 keyword arguments"),
    "algo": (lambda v: v in ALGO_CHOICES, f"one of {', '.join(ALGO_CHOICES)}"),
    "critic": (lambda v: v in CRITICS, f"one of {', '.join(CRITICS)}"),
    "shared_parameters": (lambda v: isinstance(v, bool), "true or false"),
    "step_limit": (lambda v: v in STEP_LIMITS, f"one of {', '.join(STEP_LIMITS)}"),
    "eval_timing": (lambda v: v in EVAL_TIMINGS, f"one of {', '.join(EVAL_TIMINGS)}"),
    "trainer": (lambda v: v in TRAINERS, f"one of {', '.join(TRAINERS)}"),
    "deterministic": (lambda v: v in DETERMINISTIC, f"one of {', '.join(DETERMINISTIC)}"),
    "env": (lambda v: isinstance(v, str) and bool(v), "a registered env name or a layout file"),
}


def _fields(table: dict[str, Any], source: str, where: str) -> None:
    for key, value in table.items():
        if key == "name":  # a folder (experiments) or part of one's key: say what is wrong
            try:
                check_name(value, "the name")
            except ValueError as err:
                raise SpecError(f"{_where(source, where, key)}: {err}") from None
        elif key in _CHECKS:
            ok, allowed = _CHECKS[key]
            if not ok(value):
                raise SpecError(f"{_where(source, where, key)}: expected {allowed}, got {value!r}")


def _method(table: dict[str, Any], index: int, source: str) -> dict[str, Any]:
    where = f"[[method]] #{index + 1}"
    _keys(table, METHOD_KEYS, source, where)
    if "observation" not in table:
        raise SpecError(f"{source}: {where}: missing key 'observation' (e.g. \"radius\")")
    _fields(table, source, where)
    out = {"algo": "ppo", **table}
    try:
        learning = {k: out[k] for k in ("critic", "shared_parameters") if k in out}
        label = RunConfig(observation=out["observation"], algo=out["algo"], **learning).method
    except ValueError as err:
        raise SpecError(f"{_where(source, where, 'observation')}: {err}") from None
    out.setdefault("name", label)
    return out


def _experiment(
    table: dict[str, Any], index: int, methods: list[str], source: str
) -> dict[str, Any]:
    where = f"[[experiment]] #{index + 1}"
    _keys(table, EXPERIMENT_KEYS, source, where)
    if "env" not in table:
        raise SpecError(f"{source}: {where}: missing key 'env' (e.g. \"HoleyGrid\")")
    _fields(table, source, where)
    out = dict(table)
    if "name" not in out:
        try:
            out["name"] = check_name(Path(out["env"]).stem, "the experiment's folder")
        except ValueError as err:
            raise SpecError(
                f"{_where(source, where, 'env')}: {err} (it defaults to the env's file name); "
                "give the [[experiment]] a 'name'"
            ) from None
    if "seeds" in out:  # this experiment's own seeds instead of the spec's
        out["seeds"] = _seeds(out["seeds"], source, where)
    chosen = out.setdefault("methods", list(methods))
    if not isinstance(chosen, list) or not chosen or not all(isinstance(m, str) for m in chosen):
        raise SpecError(
            f"{_where(source, where, 'methods')}: expected a non-empty list of method names"
        )
    for m in chosen:
        if m not in methods:
            raise SpecError(
                f"{_where(source, where, 'methods')}: no [[method]] named {m!r}; the methods are "
                f"{', '.join(methods)}"
            )
    return out


def _config(
    defaults: dict[str, Any], exp: dict[str, Any], method: dict[str, Any], seed: int
) -> RunConfig:
    values: dict[str, Any] = {}
    hyper: dict[str, Any] = {}
    for table in (defaults, exp, method):
        for key, value in table.items():
            if key == "hyperparams":
                hyper.update(value)
            elif key in SHARED_KEYS or key in ("env", "observation", "algo"):
                values[key] = value
    values["hyperparams"] = hyper
    if values.get("stop") is False:
        values["stop"] = None
    elif values.get("stop") == "env":
        values["stop"] = get_spec(values["env"]).threshold
    elif values.get("stop") is not None:
        values["stop"] = float(values["stop"])
    return RunConfig(seed=seed, **values)


def _validate_runs(spec: SweepSpec) -> None:
    """Every run's config is valid and every run directory name is unique."""
    seen: dict[str, str] = {}
    methods = {m["name"]: m for m in spec.methods}
    for exp in spec.experiments:
        for method_name in exp["methods"]:
            where = f"[[experiment]] {exp['name']!r} × [[method]] {method_name!r}"
            try:
                config = _config(spec.defaults, exp, methods[method_name], spec.seeds[0])
                config.validate()
            except ValueError as err:
                raise SpecError(f"{spec.source}: {where}: {err}") from None
            key = f"{exp['name']}/{config.run_name}"
            if key in seen:
                raise SpecError(
                    f"{spec.source}: {where}: gives the same run directory {key!r} as "
                    f"[[method]] {seen[key]!r} (run names only carry the observation type and "
                    "algo); "
                    "put one of them in an [[experiment]] of its own with another 'name'"
                )
            seen[key] = method_name


def json_roundtrip(value: Any) -> Any:
    """``value`` as config.json stores it (tuples become lists), for comparing configs."""
    return json.loads(json.dumps(value, default=str))
