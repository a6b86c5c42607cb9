"""A training run's folder: its resolved config, its checkpoint, metrics and export, and loading the run back.

The folder of a run::

    config.yaml                      the resolved configuration
    checkpoints/last.pt              the last checkpoint (:mod:`endodac_recipe.training.checkpoint`)
    base/depth_net.safetensors       the frozen DepthNet when it started from random weights
    tensorboard/                     logs
    metrics.json, metrics.md         evaluation (:mod:`endodac_recipe.evaluation.evaluate`)
    training_summary.json            steps, losses, time; how the DepthNet started
    export/                          the adapter export (:mod:`endodac_recipe.artifacts.writer`)

Within one process results travel as objects (:class:`TrainedRun`, the evaluation report); these files are
for the next process (``evaluate``, ``export``, ``infer``, a resumed run).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

from endodac_recipe.config import TrainConfig

if TYPE_CHECKING:  # the layout is torch-free; loading imports the networks
    from endodac_recipe.models import DepthNet
    from endodac_recipe.training.system import EndoDACSystem


@dataclass(frozen=True)
class RunFolder:
    """The folder of a training run and what is in it (see the module docstring)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoint(self) -> Path:
        return self.root / "checkpoints" / "last.pt"

    @property
    def base_weights(self) -> Path:
        return self.root / "base" / "depth_net.safetensors"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    @property
    def export(self) -> Path:
        return self.root / "export"

    @property
    def decoder_calibration(self) -> Path:
        """How ``--decoder-init depth-anything`` mapped the head into each decoder's sigmoid (JSON)."""
        return self.root / "decoder_calibration.json"

    @property
    def summary(self) -> Path:
        return self.root / "training_summary.json"

    @property
    def metrics_json(self) -> Path:
        return self.root / "metrics.json"

    @property
    def metrics_markdown(self) -> Path:
        return self.root / "metrics.md"

    def is_run(self) -> bool:
        """Whether the folder holds a training run (its ``config.yaml``)."""
        return self.config.is_file()

    def read_config(self) -> TrainConfig:
        """The run's resolved configuration, as a config that does not resume."""
        if not self.is_run():
            raise FileNotFoundError(f"{self.root} is not a training run: {self.config} is missing.")
        config = TrainConfig.from_yaml(self.config)
        config.run.resume = False
        return config

    def evaluation_text(self) -> Optional[str]:
        """The run's evaluation as the model card shows it: ``metrics.md``, else ``metrics.json`` as JSON."""
        if not self.metrics_json.is_file():
            return None
        if self.metrics_markdown.is_file():
            return self.metrics_markdown.read_text()
        return "```json\n" + json.dumps(json.loads(self.metrics_json.read_text()), indent=2) + "\n```"

    def load_base_depth_net(self, config: TrainConfig) -> DepthNet:
        """The run's frozen DepthNet: the saved random base if there is one, else ``config.weights``."""
        from endodac_recipe.training.system import build_base_depth_net

        if self.base_weights.is_file():
            from safetensors.torch import load_file

            net = build_base_depth_net(config.with_options(weights=""))
            net.load_state_dict(load_file(self.base_weights), strict=True)
            return net
        if not config.model.weights:
            raise FileNotFoundError(f"{self.base_weights} is missing and the run names no --weights file.")
        return build_base_depth_net(config)

    def load(self, checkpoint: Optional[Path] = None) -> tuple[TrainedRun, dict[str, Any]]:
        """Rebuild the run's networks from its config, base weights and (last) checkpoint, on the CPU, in eval mode.

        Returns the trained run and the checkpoint's content.
        """
        import dvlora
        from endodac_recipe.training.checkpoint import ever_trainable, load_trainable_state, read_training_checkpoint
        from endodac_recipe.training.system import build_system

        config = self.read_config()
        state = read_training_checkpoint(checkpoint or self.checkpoint)
        system = build_system(config, self.load_base_depth_net(config))
        load_trainable_state(system, state["trained"], set(ever_trainable(system)))
        if state.get("phases"):
            dvlora.PhaseScheduler(system.depth, warmup_steps=config.optimisation.warmup_steps).load_state_dict(
                state["phases"]
            )
        return TrainedRun(self, system.eval(), config, int(state["step"])), state


@dataclass
class TrainedRun:
    """A run's networks in memory with the config they were trained with: what export and evaluation take.

    Attributes:
        run: the run's folder.
        system: every network of the run (:class:`~endodac_recipe.training.system.EndoDACSystem`).
        config: the resolved configuration.
        step: optimiser steps taken.
    """

    run: RunFolder
    system: EndoDACSystem
    config: TrainConfig
    step: int


def load_trained_system(
    run_dir: Path | str, checkpoint: Optional[Path] = None
) -> tuple[EndoDACSystem, TrainConfig, dict[str, Any]]:
    """A run's networks (CPU, eval mode), its config and its checkpoint's content (see :meth:`RunFolder.load`)."""
    trained, state = RunFolder(Path(run_dir)).load(checkpoint)
    return trained.system, trained.config, state
