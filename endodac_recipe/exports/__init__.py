"""Export folders of trained runs: writing them, and loading a model from one (or from a run folder).

- :mod:`~endodac_recipe.exports.layout`: the folder's layout, ``endodac_export.json`` and the checked reads;
- :mod:`~endodac_recipe.exports.writer`: :func:`export_run`;
- :mod:`~endodac_recipe.exports.model_card`: the folder's ``README.md``;
- :mod:`~endodac_recipe.exports.reader`: :func:`load_model`, :func:`load_export`.

The loaded model itself is :class:`endodac_recipe.loaded_model.LoadedModel`.
"""

from endodac_recipe.exports.layout import EXPORT_FORMAT, EXPORT_JSON
from endodac_recipe.exports.reader import load_export, load_merged_depth_net, load_model
from endodac_recipe.exports.writer import export_run, print_sizes
from endodac_recipe.loaded_model import ExportError, LoadedModel, model_of_run

__all__ = [
    "EXPORT_FORMAT",
    "EXPORT_JSON",
    "ExportError",
    "LoadedModel",
    "export_run",
    "load_export",
    "load_merged_depth_net",
    "load_model",
    "model_of_run",
    "print_sizes",
]
