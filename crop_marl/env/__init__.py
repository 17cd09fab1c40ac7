"""The environment layer: layouts, generators, the registry, the engine, observations, the views.

Needs only numpy, gymnasium and pettingzoo. ``crop_marl.env`` the attribute is the AEC factory
(:func:`crop_marl.env.parallel_env.env`); import this layer's modules by their full name, e.g.
``from crop_marl.env.grid import parse_layout``.
"""
