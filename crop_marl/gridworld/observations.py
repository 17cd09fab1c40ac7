"""Observation types by name: :func:`make_observation` builds any type (or a composition of
several, :class:`Composed`) from a name, a dict of parameters, an instance or a list;
:func:`parse_observation_arg` reads the command-line form; :func:`observation_params` gives a
type back as the data that builds it. Above the modules that define the types (:mod:`.crop`,
:mod:`.augment`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np
from gymnasium.spaces import Box

from .augment import Rad
from .crop import Action, Full, Object, Radius
from .grid import CODE_NAMES
from .observation_type import OBS_DTYPE, ObservationType


@dataclass(frozen=True)
class Composed(ObservationType):
    """Several types concatenated into one flat vector, in the order given."""

    parts: tuple[ObservationType, ...] = field(default=())
    name: ClassVar[str] = "composed"
    params: ClassVar[dict[str, str]] = {}

    def __post_init__(self) -> None:
        if len(self.parts) < 1:
            raise ValueError("a composition needs at least one observation type")

    @property
    def size_independent(self) -> bool:  # type: ignore[override]
        return all(p.size_independent for p in self.parts)

    @property
    def stochastic(self) -> bool:  # type: ignore[override]
        return any(p.stochastic for p in self.parts)

    def for_env(self, features):
        return Composed(tuple(p.for_env(features) for p in self.parts))

    def space(self, full: Box, agent: Any = None) -> Box:
        spaces = [p.space(full) for p in self.parts]
        low = np.concatenate([s.low.ravel() for s in spaces])
        high = np.concatenate([s.high.ravel() for s in spaces])
        return Box(low, high, dtype=OBS_DTYPE)

    def observe(self, full_obs, pos, rng):
        return np.concatenate([p.observe(full_obs, pos, rng).ravel() for p in self.parts])

    def describe(self) -> str:
        return "+".join(p.describe() for p in self.parts)


def _types() -> dict[str, type[ObservationType]]:
    return {t.name: t for t in (Full, Radius, Action, Object, Rad)}


ALIASES = {"fo": "full", "r": "radius", "a": "action", "o": "object", "r-crop": "radius"}


def valid_observations() -> str:
    """One line per type with its parameters, for error messages and help."""
    lines = []
    for name, cls in _types().items():
        params = ", ".join(f"{k}: {v}" for k, v in cls.params.items()) or "no parameters"
        lines.append(f"  {name} ({params})")
    return "\n".join(lines)


ObservationSpec = str | dict[str, Any] | ObservationType | Sequence[Any] | None


def make_observation(spec: ObservationSpec) -> ObservationType:
    """Any observation type from a name, a dict, an instance or a list (composition).

    Examples:
        >>> make_observation("radius")
        Radius(rho=(2, 2))
        >>> make_observation({"type": "object", "eta": 2}).eta
        2
        >>> make_observation("radius+action").describe()
        'radius(rho=2,2)+action'

    Raises:
        ValueError: an unknown type or parameter, or a bad parameter value; the message lists
            the valid types and their parameters.
    """
    if spec is None:
        return Full()
    if isinstance(spec, ObservationType):
        return spec
    if isinstance(spec, str) and "+" in spec:
        spec = spec.split("+")
    if isinstance(spec, (list, tuple)):
        return Composed(tuple(make_observation(s) for s in spec))
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(
            f"observation must be a name, a dict with 'type', or a list, got {spec!r}; "
            f"valid types:\n{valid_observations()}"
        )
    params = dict(spec)
    name = str(params.pop("type")).strip().lower()
    name = ALIASES.get(name, name)
    types = _types()
    if name not in types:
        raise ValueError(f"unknown observation type {name!r}; valid types:\n{valid_observations()}")
    cls = types[name]
    unknown = set(params) - set(cls.params)
    if unknown:
        raise ValueError(
            f"observation {name!r} has no parameter {sorted(unknown)}; valid types:\n"
            f"{valid_observations()}"
        )
    if "moves" in params and isinstance(params["moves"], list):
        params["moves"] = tuple(tuple(m) if isinstance(m, list) else m for m in params["moves"])
    if "rho" in params and isinstance(params["rho"], list):
        params["rho"] = tuple(params["rho"])
    if "objects" in params and isinstance(params["objects"], list):
        params["objects"] = tuple(params["objects"])
    try:
        return cls(**params)
    except ValueError as err:  # a bad parameter value: say what is valid, as for a bad name
        raise ValueError(f"{err}; valid types:\n{valid_observations()}") from None


def parse_observation_arg(text: str) -> ObservationSpec:
    """The CLI form: ``radius``, ``radius:rho=3``, ``object:eta=2``, ``radius+action``,
    ``rad:crop=0.9;augment=false``.

    Values are integers, decimals, ``true``/``false``, or comma-separated lists of them or names.
    """
    parts = []
    for part in text.split("+"):
        name, _, args = part.partition(":")
        spec: dict[str, Any] = {"type": name}
        for item in filter(None, args.split(";")):
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"observation parameter {item!r} is not key=value (in {text!r})")
            spec[key.strip()] = _parse_value(key.strip(), value.strip())
        parts.append(spec)
    return parts[0] if len(parts) == 1 else parts


def _parse_value(key: str, value: str) -> Any:
    if key == "moves":
        nums = [int(v) for v in value.replace("(", "").replace(")", "").split(",")]
        if len(nums) % 2:
            raise ValueError(f"moves needs pairs of integers, got {value!r}")
        return [(nums[i], nums[i + 1]) for i in range(0, len(nums), 2)]
    parsed = [_parse_scalar(v.strip()) for v in value.split(",")]
    if key == "objects":
        return parsed
    return parsed[0] if len(parsed) == 1 else parsed


def _parse_scalar(text: str) -> Any:
    """``3`` → 3, ``0.9`` → 0.9, ``true``/``false`` → bool; anything else stays a string."""
    if text.lstrip("-").isdigit():
        return int(text)
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return float(text)
    except ValueError:
        return text


def observation_params(obs: ObservationType) -> dict[str, Any] | list[Any]:
    """An observation type as JSON-ready data that :func:`make_observation` turns back into it.

    ``{"type": name, <parameter>: value, ...}`` with every parameter (defaults included, Object's
    types by name); a composition is the list of its parts. Runs record it (config.json) so that
    reports read the parameters instead of parsing :meth:`ObservationType.describe`.

    Example:
        >>> observation_params(make_observation("object:eta=2").for_env(frozenset({0, 1, 3})))
        {'type': 'object', 'eta': 2, 'objects': ['wall', 'field', 'goal']}
    """
    if isinstance(obs, Composed):
        return [observation_params(p) for p in obs.parts]
    params: dict[str, Any] = {"type": obs.name}
    for f in fields(obs):  # type: ignore[arg-type]
        if not f.init:  # a cache (RAD's plans), not a parameter
            continue
        value = getattr(obs, f.name)
        if isinstance(obs, Object) and f.name == "objects" and value is not None:
            value = [CODE_NAMES[c] for c in value]
        params[f.name] = _plain(value)
    return params


def _plain(value: Any) -> Any:
    """Tuples (and numpy scalars) as JSON holds them: lists and Python numbers."""
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
