"""The training options in four groups: data, model, optimisation and run, each a typed dataclass.

Each group holds its options with their ``help`` text and checks its own values (types, counts, sizes);
:class:`~endodac_recipe.config.TrainConfig` holds one of each and checks what spans groups. Flags and flat
YAML keys use the options' flat names (``--backbone``, ``backbone:``); :data:`OPTIONS` maps each flat name to
its group and attribute (``data`` -> ``("data", "kind")``), and flags, YAML and error messages all go through it.
Torch-free (``--help`` imports it).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Literal, Optional, get_type_hints

from endodac_recipe.config.data_kinds import TRAIN_KINDS
from endodac_recipe.config.values import checked_option

__all__ = [
    "GROUPS",
    "OPTIONS",
    "OPTION_GROUPS",
    "PATCH",
    "PYRAMID",
    "DataOptions",
    "ModelOptions",
    "OptimisationOptions",
    "RunOptions",
    "flag",
    "flatten_options",
    "option_field",
]

DataKindName = Literal["synthetic", "scared", "hamlyn", "c3vd", "video", "folder"]
#: Patch size of the DINOv2 ViT, and the factor the decoder pyramid needs (4 scales, ResNet strides).
PATCH, PYRAMID = 14, 32


def _option(
    default: Any = dataclasses.MISSING,
    text: str = "",
    *,
    factory: Any = dataclasses.MISSING,
    minimum: Optional[int] = None,
    positive: bool = False,
    name: Optional[str] = None,
) -> Any:
    """A group field: its ``--help`` text, the smallest value it takes or that it must be positive, and its
    flat option name where that is not the attribute's (``kind`` is ``--data``)."""
    metadata: dict[str, Any] = {"help": text}
    if minimum is not None:
        metadata["minimum"] = minimum
    if positive:
        metadata["positive"] = True
    if name is not None:
        metadata["option"] = name
    return field(default=default, default_factory=factory, metadata=metadata)


def flag(name: str) -> str:
    """The flag of flat option ``name``: ``--lr-step-epochs`` for ``lr_step_epochs``."""
    return "--" + name.replace("_", "-")


@dataclass
class _Group:
    """The checks every group makes: each value as its option's type, then its minimum or sign."""

    #: The group's name in YAML (``model:``, ``model.backbone``) and in ``--help``.
    GROUP: ClassVar[str]

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in fields(self):
            setattr(self, f.name, checked_option(_flat_name(f), hints[f.name], getattr(self, f.name)))
        for f in fields(self):
            value, low = getattr(self, f.name), f.metadata.get("minimum")
            if low is not None and not value >= low:
                raise ValueError(f"{flag(_flat_name(f))} {value} must be {f'at least {low}' if low else '0 or more'}.")
            if f.metadata.get("positive") and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{flag(_flat_name(f))} {value} must be a positive number.")
        self.check()

    def check(self) -> None:
        """What the group checks beyond each value's type and range."""


def _flat_name(f: dataclasses.Field) -> str:
    return f.metadata.get("option", f.name)


@dataclass
class DataOptions(_Group):
    """What data a run trains and evaluates on, how large its frames are and how it is read."""

    GROUP: ClassVar[str] = "data"
    kind: DataKindName = _option("scared", "Training data: synthetic, scared, video, folder.", name="data")
    data_path: str = _option("", "Data root / video / frame folder (synthetic: generated if missing).")
    split: str = _option("train", "Split file name (synthetic/scared).")
    eval_data: str = _option("", "Data to evaluate on after training (default: same as --data).")
    eval_data_path: str = _option("", "Path of --eval-data (default: --data-path).")
    synthetic_frames: int = _option(0, "Total synthetic frames when generated (0: the generator default).", minimum=0)
    height: int = _option(256, "Input height (multiple of 32).")
    width: int = _option(320, "Input width (multiple of 32).")
    frame_ids: list[int] = _option(factory=lambda: [0, -1, 1], text="Target first, then neighbours.")
    camera_intrinsics: Optional[list[float]] = _option(None, "Normalised fx fy cx cy for video/folder data.")
    skip_bad: bool = _option(False, "Skip unreadable samples with a warning instead of stopping.")
    num_workers: int = _option(2, "DataLoader workers per process.", minimum=0)

    def check(self) -> None:
        if self.kind not in TRAIN_KINDS:
            raise ValueError(f"--data {self.kind} cannot be trained on; choose one of {', '.join(TRAIN_KINDS)}.")
        for name in ("height", "width"):
            value = getattr(self, name)
            if value <= 0 or value % PYRAMID:
                raise ValueError(
                    f"--{name} {value} must be a positive multiple of {PYRAMID} (the four-scale pyramid and the "
                    f"ResNet encoders need it); e.g. {max(PYRAMID, round(value / PYRAMID) * PYRAMID)}."
                )
        if self.frame_ids[:1] != [0] or len(self.frame_ids) < 2:
            raise ValueError(f"--frame-ids must start with 0 and name at least one neighbour, got {self.frame_ids}.")
        if self.camera_intrinsics is not None and len(self.camera_intrinsics) != 4:
            raise ValueError("--camera-intrinsics takes four numbers: fx fy cx cy (normalised by width/height).")


_DEPTH_RANGE = "Depth range of the disparity parameterisation (model units; depth is up to scale)."


@dataclass
class ModelOptions(_Group):
    """The networks: DepthNet backbone and its weights, the adapter, the intrinsics and lighting modules."""

    GROUP: ClassVar[str] = "model"
    backbone: Literal["vits", "vitb", "vitl"] = _option("vitb", "DINOv2 ViT size.")
    version: Literal["v1", "v2"] = _option("v1", "Depth Anything version (which blocks feed the head).")
    weights: str = _option("", "Local Depth Anything file/folder (.pth, safetensors, HF folder); empty: random init.")
    pose_weights: str = _option("", "Local ImageNet ResNet-18 state dict for the pose and lighting encoders.")
    vit_height: int = _option(0, "ViT input height, multiple of 14 (0: 7/8 of --height, 224 for 256).", minimum=0)
    vit_width: int = _option(0, "ViT input width, multiple of 14 (0: 7/8 of --width, 280 for 320).", minimum=0)
    adapter: Literal["dvlora", "lora", "convneck", "full"] = _option(
        "dvlora",
        "dvlora, lora (u, v fixed at 1), convneck (the ConvNeck blocks and decoders alone, no linear adapter), or "
        "full fine-tuning.",
    )
    rank: int = _option(4, "DV-LoRA / LoRA rank.", minimum=1)
    conv_neck: bool = _option(True, "ConvNeck blocks after blocks 3, 6, 9, 12 (on/off).")
    intrinsics: Literal["learn", "given"] = _option("learn", "Learn K with the intrinsics head, or use the data's K.")
    motion: Literal["learn", "ground-truth"] = _option(
        "learn",
        "Camera motion of the warp: learned by the Pose-Intrinsics net (EndoDAC), or the data's true relative poses "
        "(the oracle: depth learns with the exact motion; synthetic data with every frame's depth, --intrinsics "
        "given).",
    )
    lighting: bool = _option(True, "AF-SfMLearner optical-flow + appearance-flow modules (on/off).")
    min_depth: float = _option(0.1, _DEPTH_RANGE, positive=True)
    max_depth: float = _option(150.0, _DEPTH_RANGE, positive=True)
    disparity_smoothness: float = _option(1e-3, "Edge-aware smoothness weight (EndoDAC 1e-3).")
    ssim_weight: float = _option(0.85, "Weight of SSIM against L1 in the photometric error (EndoDAC 0.85).")
    reprojection: Literal["mean", "min"] = _option(
        "mean",
        "How the source frames' photometric errors combine at a pixel: their mean (EndoDAC) or their minimum "
        "(monodepth2); min needs --lighting off.",
    )
    auto_mask: bool = _option(
        False, "monodepth2's auto-masking: leave out pixels the unwarped source explains better; needs --lighting off."
    )
    multiscale_loss: Literal["upsampled", "downsampled"] = _option(
        "upsampled",
        "Where each decoder scale's photometric error is taken: upsampled (EndoDAC, monodepth2: the scale's depth "
        "upsampled to the frame) or downsampled (monodepth v1 / SfMLearner: the source downsampled to the scale and "
        "warped with its depth there; a wider basin for the pose on fine texture, benchmarks/README.md).",
    )
    decoder_init: Literal["random", "depth-anything"] = _option(
        "random",
        "Multi-scale decoders: random (EndoDAC) or Depth Anything's own head, its output calibrated into the "
        "sigmoid on the training frames (no labels).",
    )
    pose_input_order: Literal["source_target", "temporal"] = _option(
        "source_target",
        "Pose-net pairs: [source, target] as EndoDAC, or temporal [earlier, later] with inversion (monodepth2).",
    )
    pose_scale: float = _option(
        1e-3, "Factor on the pose decoder's output (EndoDAC 1e-3, monodepth2 1e-2).", positive=True
    )
    appearance_flow_init: Literal["default", "zero"] = _option(
        "default",
        "Appearance-flow heads: PyTorch's default init as EndoDAC (at step 0 |A| is about the inter-frame "
        "difference) or zero (A = 0: the refined target starts as the target).",
    )
    appearance_flow_loss: Literal["full", "registration"] = _option(
        "full",
        "What the appearance flow learns from: every loss term as EndoDAC (it may move the target towards the "
        "reconstruction), or only matching the registered source (the photometric term sees the refined target "
        "detached).",
    )
    principal_point: Literal["unbounded", "bounded"] = _option(
        "unbounded",
        "Learned principal point: unbounded (o + 0.5) x size as EndoDAC, or bounded sigmoid(4 o) x size, inside "
        "the image (the same near the centre).",
    )

    def check(self) -> None:
        for name in ("vit_height", "vit_width"):
            value = getattr(self, name)
            if value % PATCH:
                raise ValueError(
                    f"{flag(name)} {value} must be a multiple of the ViT patch size {PATCH}; "
                    f"e.g. {max(PATCH, round(value / PATCH) * PATCH)}."
                )
        if self.adapter == "convneck" and not self.conv_neck:
            raise ValueError("--adapter convneck trains the ConvNeck blocks alone: it needs --conv-neck on.")
        if self.min_depth >= self.max_depth:
            raise ValueError(f"--min-depth {self.min_depth} must be below --max-depth {self.max_depth}.")
        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ValueError(f"--ssim-weight {self.ssim_weight} must be in [0, 1].")
        if self.lighting and (self.reprojection != "mean" or self.auto_mask):
            raise ValueError(
                "--reprojection min and --auto-mask combine the photometric errors without the lighting modules' "
                "occlusion mask: give --lighting off with them."
            )


@dataclass
class OptimisationOptions(_Group):
    """How long and how the networks train: epochs and steps, batch, learning rates, warm-up, seed."""

    GROUP: ClassVar[str] = "optimisation"
    epochs: int = _option(20, "Epochs (the paper: 20).", minimum=1)
    max_steps: int = _option(0, "Stop after this many optimiser steps (0: run all epochs).", minimum=0)
    batch_size: int = _option(8, "Global batch size (split across processes).", minimum=1)
    lr: float = _option(1e-4, "AdamW learning rate of DepthNet + Pose-Intrinsics + appearance flow.", positive=True)
    flow_lr: float = _option(1e-4, "AdamW learning rate of the optical-flow network.", positive=True)
    decoder_lr: float = _option(
        0.0,
        "AdamW learning rate of the four depth decoders conv_depth_1..4, a parameter group of their own "
        "(0: --lr, one group, as the paper). Warm-started decoders are calibrated: see docs/recipe.md.",
        minimum=0,
    )
    weight_decay: float = _option(0.01, "AdamW weight decay.", minimum=0)
    lr_step_epochs: int = _option(
        10, "Step decay: multiply the learning rates by --lr-gamma every N epochs.", minimum=1
    )
    lr_gamma: float = _option(0.1, "Step decay factor.", positive=True)
    warmup_steps: int = _option(
        5000, "DV-LoRA warm-up steps (A, B train), then u, v train (the paper: 5000).", minimum=0
    )
    depth_start: int = _option(
        0,
        "Step from which the DepthNet trains; before it the DepthNet is held (its forward runs without gradients, "
        "no adapter or decoder steps, the DV-LoRA phase schedule waits) while the Pose-Intrinsics net and the "
        "lighting modules learn the motion from its depth: a pose warm-up (0: from the first step, as the paper). "
        "The held steps count in --max-steps.",
        minimum=0,
    )
    appearance_flow_start: int = _option(
        0,
        "Step from which the appearance-flow network corrects the target; before it R = I_0 and the network does "
        "not train, so the optical flow learns to register first (0: from the first step, as the reference).",
        minimum=0,
    )
    seed: int = _option(314, "Random seed (the reference's 314).")
    mixed_precision: Literal["no", "bf16", "fp16"] = _option("no", "accelerate mixed precision.")


@dataclass
class RunOptions(_Group):
    """The run folder and what the run does: resume, checkpoints, logs, evaluation and export afterwards."""

    GROUP: ClassVar[str] = "run"
    output_dir: str = _option("", "Run directory (default: runs/endodac-<time>).")
    resume: bool = _option(False, "Continue the run in --output-dir from its last checkpoint.")
    checkpoint_every: int = _option(500, "Write a checkpoint every N steps (and at every epoch end).", minimum=1)
    log_every: int = _option(50, "TensorBoard scalars every N steps (images every 4N).", minimum=1)
    evaluate: bool = _option(True, "Evaluate after training (on/off).")
    export: bool = _option(True, "Export the adapter after training (on/off).")
    intrinsics_verdict: bool = _option(
        True,
        "With --intrinsics learn, state at the end of training how well the frames determine fx and fy: the "
        "learned rotation per frame and the focal lengths the frames cannot tell apart (on/off; its cost: "
        "benchmarks/README.md).",
    )

    def check(self) -> None:
        if not self.output_dir:
            self.output_dir = str(Path("runs") / f"endodac-{_dt.datetime.now():%Y%m%d-%H%M%S}")


#: The groups in the order ``--help`` and ``config.yaml`` show them.
GROUPS: dict[str, type[_Group]] = {
    cls.GROUP: cls for cls in (DataOptions, ModelOptions, OptimisationOptions, RunOptions)
}
#: The one table of options: flat name (flag, flat YAML key, name in errors) -> (group, attribute).
OPTIONS: dict[str, tuple[str, str]] = {
    _flat_name(f): (group, f.name) for group, cls in GROUPS.items() for f in fields(cls)
}
#: The flat option names of each group, in ``--help`` order.
OPTION_GROUPS: dict[str, tuple[str, ...]] = {
    group: tuple(name for name, (home, _) in OPTIONS.items() if home == group) for group in GROUPS
}


def option_field(name: str) -> dataclasses.Field:
    """The dataclass field of flat option ``name`` (its help text, its default)."""
    group, attribute = OPTIONS[name]
    return next(f for f in fields(GROUPS[group]) if f.name == attribute)


def flatten_options(values: dict[str, Any]) -> dict[str, Any]:
    """Options by group (a mapping under a group name, or ``group.option`` keys) as flat ``option: value``.

    Under a group an option goes by its flat name or its attribute (``data: {kind: video}`` or ``data: {data:
    video}``). ``data`` is both a group and an option: a mapping under it is the group, anything else the
    option. An option under a group it is not in, or given twice, is a ValueError naming it.
    """
    flat: dict[str, Any] = {}

    def put(group: str | None, name: str, value: Any) -> None:
        if group is not None:
            attributes = {attribute: option for option, (home, attribute) in OPTIONS.items() if home == group}
            name = attributes.get(name, name)
            if OPTIONS.get(name, (None,))[0] != group:
                home = OPTIONS[name][0] if name in OPTIONS else None
                where = f"it is in {home}" if home else "no group has it"
                raise ValueError(f"option {group}.{name}: {where}; see python -m endodac_recipe.train --help.")
        if name in flat:
            raise ValueError(f"option {name} is given twice (flat and by group); give it once.")
        flat[name] = value

    for key, value in values.items():
        group, dot, name = str(key).partition(".")
        if dot and group in GROUPS:
            put(group, name, value)
        elif key in GROUPS and isinstance(value, dict):
            for name, item in value.items():
                put(key, str(name), item)
        else:
            put(None, key, value)
    return flat
