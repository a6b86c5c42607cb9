"""The pipeline beside the commands: train a run, then evaluate it and export its adapter.

- :mod:`~endodac_recipe.pipeline.end_to_end`: :func:`train_evaluate_export`, what ``endodac train`` runs.

It composes the stages below it (:mod:`endodac_recipe.training`, :mod:`endodac_recipe.evaluation`,
:mod:`endodac_recipe.artifacts`); nothing below it imports training.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from endodac_recipe.front_doors import front_door

#: The names other packages use, by the module that holds them.
_MODULES: dict[str, tuple[str, ...]] = {"end_to_end": ("UNRECORDED_PRESET", "train_evaluate_export")}
if TYPE_CHECKING:  # type checkers and the API pages read the modules themselves
    from .end_to_end import *  # noqa: F403

__getattr__, __dir__, __all__ = front_door(__name__, _MODULES, globals())
