"""The environment layer: layouts, generators, the registry, the engine, observations, the views.

Needs only numpy, gymnasium and pettingzoo. Its name is ``crop_marl.gridworld``; ``crop_marl.env``
is a different thing, PettingZoo's AEC factory (:func:`crop_marl.gridworld.parallel_env.env`).
"""
