"""What the batched trainer can train, decided without torch: the hyperparameters it implements,
as plain numbers, booleans or schedules. :meth:`crop_marl.rl.config.RunConfig.check_fields`
refuses the rest before anything runs."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from . import schedules

if TYPE_CHECKING:
    from .config import RunConfig

# hyperparams the batched trainer supports: key → what values (None: any value SB3 accepts)
_NUMBER = "a number"
_SCHEDULE = "a number or a schedule"
_SUPPORTED: dict[str, dict[str, str | None]] = {
    "common": {
        "learning_rate": _SCHEDULE,
        "n_steps": "an integer",
        "gamma": _NUMBER,
        "gae_lambda": _NUMBER,
        "ent_coef": _SCHEDULE,
        "vf_coef": _NUMBER,
        "max_grad_norm": _NUMBER,
        "normalize_advantage": "true or false",
        "stats_window_size": "an integer",
        "tensorboard_log": None,  # a run sets its own logger, so SB3 ignores it on both paths
        "sde_sample_freq": None,  # only read with use_sde
    },
    "ppo": {"batch_size": "an integer", "n_epochs": "an integer", "clip_range": _NUMBER},
    "a2c": {"rms_prop_eps": _NUMBER, "use_rms_prop": "true or false"},
}
# keys accepted only at SB3's default (a feature the batched trainer does not implement)
_DEFAULT_ONLY: dict[str, tuple[Any, ...]] = {
    "use_sde": (False,),
    "policy_kwargs": (None, {}),
    "rollout_buffer_class": (None,),
    "rollout_buffer_kwargs": (None, {}),
    "clip_range_vf": (None,),
    "target_kl": (None,),
}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def unsupported(config: RunConfig) -> str | None:
    """Why the batched trainer cannot train ``config`` (None: it can).

    It trains SB3's ``MlpPolicy`` with PPO or A2C on a ``Discrete`` action space, with the
    hyperparams in ``_SUPPORTED`` given as plain numbers/booleans (``learning_rate`` and
    ``ent_coef`` also as :mod:`crop_marl.rl.schedules`); SB3 features it does not implement (gSDE,
    value clipping, ``target_kl``, custom policies or buffers) are refused.
    """
    allowed = {**_SUPPORTED["common"], **_SUPPORTED.get(config.algo, {})}
    for key, value in sorted(config.hyperparams.items()):
        if key in _DEFAULT_ONLY:
            if value not in _DEFAULT_ONLY[key]:
                return (
                    f"hyperparam {key}={value!r} is not supported (only SB3's default "
                    f"{_DEFAULT_ONLY[key][0]!r}); train this run with trainer 'sb3'"
                )
            continue
        if key not in allowed:
            known = ", ".join(sorted([*allowed, *_DEFAULT_ONLY]))
            return (
                f"hyperparam {key!r} is not supported for {config.algo.upper()} "
                f"(supported: {known}); train this run with trainer 'sb3'"
            )
        kind = allowed[key]
        ok = (
            kind is None
            or (kind in (_NUMBER, _SCHEDULE) and _is_number(value))
            or (kind == _SCHEDULE and schedules.is_schedule(value))
            or (kind == "an integer" and isinstance(value, int) and not isinstance(value, bool))
            or (kind == "true or false" and isinstance(value, bool))
        )
        if not ok:
            return f"hyperparam {key} must be {kind} for the batched trainer, got {value!r}"
    return None
