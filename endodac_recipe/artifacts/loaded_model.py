"""The handle every consumer of a trained model uses: evaluation, inference, export and ONNX deployment.

A :class:`LoadedModel` comes from an export folder (:func:`endodac_recipe.artifacts.load_export`), a run folder
(:func:`endodac_recipe.artifacts.load_model`) or the networks of a run still in memory (:func:`model_of_run`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import peft
from torch import nn

from endodac_recipe.artifacts.intrinsics import run_intrinsics
from endodac_recipe.config import TrainConfig
from endodac_recipe.models.pose_intrinsics import PoseIntrinsicsNet


class ExportError(ValueError):
    """An export folder is incomplete or does not fit the model it is loaded into."""


@dataclass
class LoadedModel:
    """A DepthNet (+ Pose-Intrinsics net) ready for inference.

    Attributes:
        depth: a ``peft.PeftModel`` (adapters), or a plain :class:`DepthNet` (merged / full); called as
            ``depth(images, mode="multiscale")``.
        pose: the Pose-Intrinsics net, or None (a merged-only export).
        input_size: (H, W) the run trained at; frames are resized to it.
        min_depth, max_depth: the disparity parameterisation (model units).
        intrinsics: learned normalised (fx, fy, cx, cy), or None.
        adapter: the active adapter name; adapters: all names available.
        source: where it was loaded from.
        random_weights: the DepthNet started from a random network, not from pre-trained weights (reports say so).
    """

    depth: nn.Module
    pose: Optional[PoseIntrinsicsNet]
    input_size: tuple[int, int]
    min_depth: float
    max_depth: float
    intrinsics: Optional[tuple[float, float, float, float]]
    adapter: str
    adapters: list[str]
    source: Path
    random_weights: bool = False
    _switch: Optional[Callable[[str], "LoadedModel"]] = field(default=None, repr=False)

    def set_adapter(self, name: str) -> None:
        """Make ``name`` active: its DV-LoRA adapter, its Pose-Intrinsics net, intrinsics and input size."""
        if name not in self.adapters:
            raise ExportError(f"no adapter {name!r} in {self.source}; available: {', '.join(self.adapters)}.")
        if name == self.adapter:
            return
        if not isinstance(self.depth, peft.PeftModel) or self._switch is None:
            raise ExportError(f"{self.source} holds a merged model for {self.adapter!r} only.")
        self.depth.set_adapter(name)
        other = self._switch(name)
        self.pose, self.intrinsics, self.input_size = other.pose, other.intrinsics, other.input_size
        self.min_depth, self.max_depth = other.min_depth, other.max_depth
        self.adapter = name


def model_of_run(system: nn.Module, config: TrainConfig, run_dir: Path) -> LoadedModel:
    """A :class:`LoadedModel` over a run's networks already in memory (e.g. right after training)."""
    # From the networks themselves: the run folder's metrics.json may be an earlier (resumed) run's.
    intrinsics = run_intrinsics(system.pose, config)
    return LoadedModel(
        depth=system.depth.eval(),
        pose=system.pose.eval(),
        input_size=(config.data.height, config.data.width),
        min_depth=config.model.min_depth,
        max_depth=config.model.max_depth,
        intrinsics=tuple(intrinsics) if intrinsics else None,
        adapter="default",
        adapters=["default"],
        source=Path(run_dir),
        random_weights=not config.model.weights,
    )
