"""A training run's folder: its layout, what a finished run holds, and loading the run back.

The folder of a run::

    config.yaml                      the resolved configuration
    checkpoints/last.pt              the last checkpoint (:mod:`endodac_recipe.training.checkpoint`)
    base/depth_net.safetensors       the frozen DepthNet when it started from random weights
    run_description.json             the model's input and output, its networks, its data and the camera
                                     intrinsics it warps with (:class:`~endodac_recipe.run_folder.RunDescription`)
    tensorboard/                     logs
    metrics.json, metrics.md         evaluation (:mod:`endodac_recipe.evaluation`)
    training_summary.json            steps, losses, time; how the DepthNet started; the preset and the starts
    export/                          the adapter export (:mod:`endodac_recipe.artifacts`)

Training writes it (:mod:`endodac_recipe.training`); evaluation, the export and inference read it. Within one
process results travel as objects (:class:`TrainedRun`, the evaluation report); these files are for the next
process (``evaluate``, ``export``, ``infer``, a resumed run). A folder written before ``run_description.json``
existed still loads: its description is read from ``config.yaml`` and its intrinsics measured again.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from endodac_recipe.atomic_files import load_checkpoint
from endodac_recipe.config import DataOptions, ModelOptions, TrainConfig
from endodac_recipe.run_folder.description import RunDescription

CHECKPOINT_FORMAT = "endodac-train-checkpoint/1"


def read_training_checkpoint(path: Path) -> dict[str, Any]:
    """The content of a training checkpoint; a file of another kind is a ValueError naming it."""
    state = load_checkpoint(path)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an EndoDAC training checkpoint.")
    return state


def copy_checkpoint_tensors(module: nn.Module, state: dict[str, torch.Tensor], expected: set[str]) -> None:
    """Copy the checkpoint tensors ``expected`` (keys of ``module.state_dict()``) into ``module``; a missing or
    unexpected key, or another shape, is a ValueError naming them."""
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(
            f"checkpoint does not match this run's networks: {len(missing)} missing (e.g. {missing[:3]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}); was it written with other options?"
        )
    own = module.state_dict()
    for key, value in state.items():
        if own[key].shape != value.shape:
            raise ValueError(
                f"checkpoint tensor {key} has shape {tuple(value.shape)}, the run has {tuple(own[key].shape)}."
            )
        own[key].copy_(value)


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
    def description(self) -> Path:
        """The run's :class:`~endodac_recipe.run_folder.RunDescription` (JSON), written when training ends."""
        return self.root / "run_description.json"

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

    def read_data_options(self) -> DataOptions:
        """The run's data options (what it trained on and is evaluated on by default)."""
        return self.read_config().data

    def evaluation_text(self) -> Optional[str]:
        """The run's evaluation as the model card shows it: ``metrics.md``, else ``metrics.json`` as JSON."""
        if not self.metrics_json.is_file():
            return None
        if self.metrics_markdown.is_file():
            return self.metrics_markdown.read_text()
        return "```json\n" + json.dumps(json.loads(self.metrics_json.read_text()), indent=2) + "\n```"

    def load_base_depth_net(self, model_options: ModelOptions, seed: int) -> nn.Module:
        """The run's frozen DepthNet: the saved random base if there is one, else ``model_options.weights``."""
        from endodac_recipe.models import build_base_depth_net

        if self.base_weights.is_file():
            from safetensors.torch import load_file

            net = build_base_depth_net(dataclasses.replace(model_options, weights=""), seed)
            net.load_state_dict(load_file(self.base_weights), strict=True)
            return net
        if not model_options.weights:
            raise FileNotFoundError(f"{self.base_weights} is missing and the run names no --weights file.")
        return build_base_depth_net(model_options, seed)

    def load(self, checkpoint: Optional[Path] = None) -> tuple[TrainedRun, dict[str, Any]]:
        """The run's trained DepthNet and Pose-Intrinsics net from its config, base weights and (last) checkpoint,
        on the CPU, in eval mode, with its description. Returns the trained run and the checkpoint's content.
        """
        import dvlora
        from endodac_recipe.models import adapt_depth_net, build_pose_net

        config = self.read_config()
        state = read_training_checkpoint(checkpoint or self.checkpoint)
        model_options, optimisation = config.model, config.optimisation
        base = self.load_base_depth_net(model_options, optimisation.seed)
        with torch.random.fork_rng():  # as training built it (training.system.build_system)
            torch.manual_seed(optimisation.seed + 2)
            depth = adapt_depth_net(base, model_options, optimisation.warmup_steps)
        pose = build_pose_net(model_options)  # its encoder's weights are in the checkpoint
        trained = state["trained"]
        for name, net, keys in (
            ("depth", depth, {n for n, p in depth.named_parameters() if p.requires_grad}),
            ("pose", pose, set(pose.state_dict())),
        ):
            tensors = {k[len(name) + 1 :]: v for k, v in trained.items() if k.startswith(name + ".")}
            copy_checkpoint_tensors(net, tensors, keys)
        if state.get("phases"):
            dvlora.PhaseScheduler(depth, warmup_steps=optimisation.warmup_steps).load_state_dict(state["phases"])
        step = int(state["step"])
        description = self._read_description(step)
        if description is None:  # a run folder from before the description, or one whose training stopped early
            description = RunDescription.of_options(
                config.data, model_options, step=step, intrinsics=_measure_intrinsics(pose, config)
            )
        return TrainedRun(self, depth.eval(), pose.eval(), description, step, config.to_dict()), state

    def _read_description(self, step: int) -> Optional[RunDescription]:
        """The description training wrote, if it describes the networks of step ``step``."""
        if not self.description.is_file():
            return None
        description = RunDescription.read(self.description)
        return description if description.step == step else None


def _measure_intrinsics(pose: nn.Module, config: TrainConfig) -> Optional[tuple[float, float, float, float]]:
    """The intrinsics of a run whose folder does not record them, measured on its training data (None, with a
    warning, where that data cannot be read here)."""
    from endodac_recipe.data import resolve_data_path, training_samples
    from endodac_recipe.run_folder.intrinsics import average_intrinsics

    learn = config.model.intrinsics == "learn"
    try:
        dataset = training_samples(
            config.data,
            resolve_data_path(config.data),
            augment=False,
            seed=config.optimisation.seed,
            true_motion=config.model.motion == "ground-truth",
        )
        if not learn and not dataset.intrinsics_known:
            raise ValueError(f"--intrinsics given, but the {config.data.kind} data has no known intrinsics")
    except (FileNotFoundError, ValueError) as error:  # DataError is a ValueError
        warnings.warn(f"no learned intrinsics: the run's training data cannot be read here ({error})", stacklevel=3)
        return None
    return average_intrinsics(pose, dataset, learn=learn)


@dataclass
class TrainedRun:
    """A run's trained networks in memory with what describes them: what export and evaluation take.

    Attributes:
        folder: the run's folder.
        depth: the adapted DepthNet (a ``peft.PeftModel``, or the DepthNet itself when fully fine-tuned).
        pose: the Pose-Intrinsics net.
        description: the model's input and output, networks, data and intrinsics.
        step: optimiser steps taken.
        options: the run's resolved options by group (``config.yaml``'s content, for the model card).
    """

    folder: RunFolder
    depth: nn.Module
    pose: nn.Module
    description: RunDescription
    step: int
    options: dict[str, dict[str, Any]]
