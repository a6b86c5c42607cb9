"""A trained model on disk: writing it (an export folder, ONNX) and loading it back (from a run or an export).

Writing:

- :mod:`~endodac_recipe.artifacts.writer`: :func:`export_run`, a run's export folder;
- :mod:`~endodac_recipe.artifacts.model_card`: the folder's ``README.md``;
- :mod:`~endodac_recipe.artifacts.onnx`: the merged DepthNet as ``depth_net.onnx`` (and running it with onnxruntime);
- :mod:`~endodac_recipe.artifacts.intrinsics`: the camera intrinsics a run's export stores.

Loading:

- :mod:`~endodac_recipe.artifacts.reader`: :func:`load_model` (a run or an export folder), :func:`load_export`;
- :mod:`~endodac_recipe.artifacts.onnx`: :func:`load_onnx_model`;
- :mod:`~endodac_recipe.artifacts.loaded_model`: :class:`LoadedModel`, what every loader returns and every consumer
  (evaluation, inference, export) takes.

Both sides share :mod:`~endodac_recipe.artifacts.layout`: the folder's layout, ``endodac_export.json`` and the
checked reads.
"""

from endodac_recipe.artifacts.layout import EXPORT_FORMAT, EXPORT_JSON
from endodac_recipe.artifacts.loaded_model import ExportError, LoadedModel, model_of_run
from endodac_recipe.artifacts.onnx import MissingExtraError, export_onnx, load_onnx_model
from endodac_recipe.artifacts.reader import load_export, load_merged_depth_net, load_model
from endodac_recipe.artifacts.writer import export_run, print_sizes

__all__ = [
    "EXPORT_FORMAT",
    "EXPORT_JSON",
    "ExportError",
    "LoadedModel",
    "MissingExtraError",
    "export_onnx",
    "export_run",
    "load_onnx_model",
    "load_export",
    "load_merged_depth_net",
    "load_model",
    "model_of_run",
    "print_sizes",
]
