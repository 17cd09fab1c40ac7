"""Imported by a sweep's forkserver (:func:`crop_marl.experiments.sweep_local.context`): numba's
compiler set up and the update loops of :mod:`crop_marl.rl.fused` loaded there once, so that the
batch workers forked from it start with both (about 1.3 s a batch otherwise)."""

from . import fused

fused.load()
