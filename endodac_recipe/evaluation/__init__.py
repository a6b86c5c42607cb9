"""Evaluating a trained model: the published protocols over the metrics.

- :mod:`~endodac_recipe.evaluation.evaluate`: depth, pose (5-frame ATE) and learned intrinsics of a model;
- :mod:`~endodac_recipe.metrics`: the metrics themselves, on arrays (no model, no torch).
"""
