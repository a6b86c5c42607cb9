"""The synthetic foundation: a Depth Anything-format DepthNet and ResNet encoders trained on a source domain.

- :mod:`~endodac_recipe.foundation.build`: :func:`~endodac_recipe.foundation.build.build_foundation` and its
  zero-shot scores (what ``python -m endodac_recipe.prepare foundation`` and ``benchmarks/paper_tables.py`` run).

Its options are :class:`endodac_recipe.foundation.options.FoundationConfig`.
"""
