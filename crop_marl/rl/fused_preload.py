"""Imported by a sweep's forkserver (:func:`crop_marl.experiments.sweep_local.context`): numba's
compiler set up and the compiled loops of :mod:`crop_marl.rl.fused` (the updates) and
:mod:`crop_marl.rl.fused_rollout` (the rollouts) loaded there once, so that the batch workers
forked from it start with all of them (about 1.3 s a batch otherwise)."""

from . import fused, fused_rollout

fused.load()
fused_rollout.load()
