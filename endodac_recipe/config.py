"""The training configuration: one typed dataclass, read from flags and YAML, saved beside each run."""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Optional, get_args, get_origin, get_type_hints

import yaml

from endodac_recipe.config_values import (
    OPTION_GROUPS,
    OptionTypeError,
    checked_option,
    flatten_options,
    read_options,
)
from endodac_recipe.data_kinds import TRAIN_KINDS

DataKind = Literal["synthetic", "scared", "hamlyn", "c3vd", "video", "folder"]
#: The kinds ``--data`` may train on (the registry: :mod:`endodac_recipe.data_kinds`).
TRAIN_DATA: tuple[str, ...] = TRAIN_KINDS
#: Patch size of the DINOv2 ViT, and the factor the decoder pyramid needs (4 scales, ResNet strides).
PATCH, PYRAMID = 14, 32
#: What the training summary and every depth report say of a run without --weights.
RANDOM_WEIGHTS_NOTE = (
    "The DepthNet started from random weights (no --weights), not from a pretrained Depth Anything model, so "
    "its depth is only as good as these few training steps made it: compare it with the constant depth floor."
)


@dataclass
class TrainConfig:
    """Everything a training run needs. Defaults are the paper's (SCARED at 256×320, ViT-B, 20 epochs).

    ``python -m endodac_recipe.train`` with no arguments uses :func:`quickstart_config` instead: the
    built-in synthetic data, a small ViT-S DepthNet at a small resolution, a few minutes on a CPU.
    """

    output_dir: str = field(default="", metadata={"help": "Run directory (default: runs/endodac-<time>)."})
    data: DataKind = field(default="scared", metadata={"help": "Training data: synthetic, scared, video, folder."})
    data_path: str = field(
        default="", metadata={"help": "Data root / video / frame folder (synthetic: generated if missing)."}
    )
    split: str = field(default="train", metadata={"help": "Split file name (synthetic/scared)."})
    eval_data: str = field(
        default="", metadata={"help": "Data to evaluate on after training (default: same as --data)."}
    )
    eval_data_path: str = field(default="", metadata={"help": "Path of --eval-data (default: --data-path)."})
    synthetic_frames: int = field(
        default=0, metadata={"help": "Total synthetic frames when generated (0: the generator default)."}
    )
    backbone: Literal["vits", "vitb", "vitl"] = field(default="vitb", metadata={"help": "DINOv2 ViT size."})
    version: Literal["v1", "v2"] = field(
        default="v1", metadata={"help": "Depth Anything version (which blocks feed the head)."}
    )
    weights: str = field(
        default="",
        metadata={"help": "Local Depth Anything file/folder (.pth, safetensors, HF folder); empty: random init."},
    )
    pose_weights: str = field(
        default="", metadata={"help": "Local ImageNet ResNet-18 state dict for the pose and lighting encoders."}
    )
    height: int = field(default=256, metadata={"help": "Input height (multiple of 32)."})
    width: int = field(default=320, metadata={"help": "Input width (multiple of 32)."})
    vit_height: int = field(
        default=0, metadata={"help": "ViT input height, multiple of 14 (0: 7/8 of --height, 224 for 256)."}
    )
    vit_width: int = field(
        default=0, metadata={"help": "ViT input width, multiple of 14 (0: 7/8 of --width, 280 for 320)."}
    )
    epochs: int = field(default=20, metadata={"help": "Epochs (the paper: 20)."})
    max_steps: int = field(default=0, metadata={"help": "Stop after this many optimiser steps (0: run all epochs)."})
    batch_size: int = field(default=8, metadata={"help": "Global batch size (split across processes)."})
    num_workers: int = field(default=2, metadata={"help": "DataLoader workers per process."})
    lr: float = field(
        default=1e-4, metadata={"help": "AdamW learning rate of DepthNet + Pose-Intrinsics + appearance flow."}
    )
    flow_lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate of the optical-flow network."})
    weight_decay: float = field(default=0.01, metadata={"help": "AdamW weight decay."})
    lr_step_epochs: int = field(
        default=10, metadata={"help": "Step decay: multiply the learning rates by --lr-gamma every N epochs."}
    )
    lr_gamma: float = field(default=0.1, metadata={"help": "Step decay factor."})
    warmup_steps: int = field(
        default=5000, metadata={"help": "DV-LoRA warm-up steps (A, B train), then u, v train (the paper: 5000)."}
    )
    rank: int = field(default=4, metadata={"help": "DV-LoRA / LoRA rank."})
    conv_neck: bool = field(default=True, metadata={"help": "ConvNeck blocks after blocks 3, 6, 9, 12 (on/off)."})
    intrinsics: Literal["learn", "given"] = field(
        default="learn", metadata={"help": "Learn K with the intrinsics head, or use the data's K."}
    )
    camera_intrinsics: Optional[list[float]] = field(
        default=None, metadata={"help": "Normalised fx fy cx cy for video/folder data."}
    )
    lighting: bool = field(
        default=True, metadata={"help": "AF-SfMLearner optical-flow + appearance-flow modules (on/off)."}
    )
    adapter: Literal["dvlora", "lora", "full"] = field(
        default="dvlora", metadata={"help": "dvlora, lora (u, v fixed at 1), or full fine-tuning."}
    )
    disparity_smoothness: float = field(default=1e-3, metadata={"help": "Edge-aware smoothness weight (EndoDAC 1e-3)."})
    min_depth: float = field(
        default=0.1,
        metadata={"help": "Depth range of the disparity parameterisation (model units; depth is up to scale)."},
    )
    max_depth: float = field(
        default=150.0,
        metadata={"help": "Depth range of the disparity parameterisation (model units; depth is up to scale)."},
    )
    frame_ids: list[int] = field(
        default_factory=lambda: [0, -1, 1], metadata={"help": "Target first, then neighbours."}
    )
    seed: int = field(default=314, metadata={"help": "Random seed (the reference's 314)."})
    mixed_precision: Literal["no", "bf16", "fp16"] = field(
        default="no", metadata={"help": "accelerate mixed precision."}
    )
    checkpoint_every: int = field(
        default=500, metadata={"help": "Write a checkpoint every N steps (and at every epoch end)."}
    )
    log_every: int = field(default=50, metadata={"help": "TensorBoard scalars every N steps (images every 4N)."})
    skip_bad: bool = field(
        default=False, metadata={"help": "Skip unreadable samples with a warning instead of stopping."}
    )
    evaluate: bool = field(default=True, metadata={"help": "Evaluate after training (on/off)."})
    export: bool = field(default=True, metadata={"help": "Export the adapter after training (on/off)."})
    resume: bool = field(default=False, metadata={"help": "Continue the run in --output-dir from its last checkpoint."})

    def __post_init__(self) -> None:
        hints = get_type_hints(type(self))
        for f in fields(self):
            setattr(self, f.name, checked_option(f.name, hints[f.name], getattr(self, f.name)))
        if self.data not in TRAIN_DATA:
            raise ValueError(f"--data {self.data} cannot be trained on; choose one of {', '.join(TRAIN_DATA)}.")
        for name in ("height", "width"):
            value = getattr(self, name)
            if value <= 0 or value % PYRAMID:
                raise ValueError(
                    f"--{name} {value} must be a positive multiple of {PYRAMID} (the four-scale pyramid and the "
                    f"ResNet encoders need it); e.g. {max(PYRAMID, round(value / PYRAMID) * PYRAMID)}."
                )
        if not self.vit_height:
            self.vit_height = max(PATCH, round(self.height * 7 / 8 / PATCH) * PATCH)
        if not self.vit_width:
            self.vit_width = max(PATCH, round(self.width * 7 / 8 / PATCH) * PATCH)
        for name in ("vit_height", "vit_width"):
            value = getattr(self, name)
            if value % PATCH:
                raise ValueError(
                    f"--{name.replace('_', '-')} {value} must be a multiple of the ViT patch size {PATCH}; "
                    f"e.g. {max(PATCH, round(value / PATCH) * PATCH)}."
                )
        if self.frame_ids[:1] != [0] or len(self.frame_ids) < 2:
            raise ValueError(f"--frame-ids must start with 0 and name at least one neighbour, got {self.frame_ids}.")
        if self.camera_intrinsics is not None and len(self.camera_intrinsics) != 4:
            raise ValueError("--camera-intrinsics takes four numbers: fx fy cx cy (normalised by width/height).")
        for name, low in _COUNTS.items():
            value = getattr(self, name)
            if value < low:
                raise ValueError(f"{_flag(name)} {value} must be {'at least 1' if low else '0 or more'}.")
        for name in ("lr", "flow_lr", "lr_gamma", "min_depth", "max_depth"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{_flag(name)} {value} must be a positive number.")
        if not self.weight_decay >= 0:
            raise ValueError(f"--weight-decay {self.weight_decay} must be 0 or more.")
        if self.min_depth >= self.max_depth:
            raise ValueError(f"--min-depth {self.min_depth} must be below --max-depth {self.max_depth}.")
        if not self.output_dir:
            self.output_dir = str(Path("runs") / f"endodac-{_dt.datetime.now():%Y%m%d-%H%M%S}")

    # ---------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save_yaml(self, path: Path | str) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    def grouped(self) -> dict[str, dict[str, Any]]:
        """The options by group (:data:`OPTION_GROUPS`): ``{"data": {...}, "model": {...}, ...}``."""
        flat = self.to_dict()
        return {group: {name: flat[name] for name in names} for group, names in OPTION_GROUPS.items()}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        """From options flat (``backbone: vits``), by group (``model: {backbone: vits}``) or dotted.

        Dotted keys name the group: ``model.backbone: vits``.
        """
        values = flatten_options(values)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown training option(s) {unknown}; see python -m endodac_recipe.train --help.")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: Path | str) -> "TrainConfig":
        try:
            return cls.from_dict(read_options(path))
        except OptionTypeError as error:
            raise OptionTypeError(f"{path}: {error}") from None

    @property
    def run_dir(self) -> Path:
        return Path(self.output_dir)


#: Integer options and their smallest allowed value.
_COUNTS: dict[str, int] = {
    "batch_size": 1,
    "epochs": 1,
    "lr_step_epochs": 1,
    "checkpoint_every": 1,
    "log_every": 1,
    "rank": 1,
    "max_steps": 0,
    "warmup_steps": 0,
    "num_workers": 0,
    "synthetic_frames": 0,
    "vit_height": 0,
    "vit_width": 0,
}
#: Where a run's options start before YAML and flags override them (``--preset``). The dataclass defaults are
#: the paper's; the quickstart is synthetic endoscopy, ViT-S, 128×160, a few minutes on 2 CPU cores.
PRESETS: dict[str, dict[str, Any]] = {
    "quickstart": dict(
        data="synthetic",
        backbone="vits",
        height=128,
        width=160,
        max_steps=60,
        warmup_steps=40,
        batch_size=4,
        num_workers=1,
        lr=2e-4,
        flow_lr=2e-4,
        checkpoint_every=1000,
        log_every=10,
    ),
    "paper": {},
}
#: What each preset is, in the line ``train`` prints.
PRESET_SUMMARIES: dict[str, str] = {
    "quickstart": "built-in synthetic endoscopy, ViT-S DepthNet at 128×160, 60 steps (a few minutes on a CPU)",
    "paper": "the paper's settings: ViT-B at 256×320, batch 8, 20 epochs, lr 1e-4, DV-LoRA warm-up 5000 steps",
}


def quickstart_config(**overrides: Any) -> TrainConfig:
    """The built-in default job (``--preset quickstart``): synthetic endoscopy, ViT-S, 128×160, 60 steps."""
    return TrainConfig(**{**PRESETS["quickstart"], **overrides})


# ------------------------------------------------------------------------------- command line
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`TrainConfig` field; defaults stay unset so YAML and presets can fill them."""
    hints = get_type_hints(TrainConfig)
    by_name = {f.name: f for f in fields(TrainConfig)}
    for title, names in OPTION_GROUPS.items():
        group = parser.add_argument_group(f"{title} options")
        for name in names:
            _add_option(group, by_name[name], hints[name])
    # `--resume` as a plain switch too (`--resume` alone means on).
    for action in parser._actions:
        if action.dest == "resume":
            action.nargs = "?"
            action.const = "on"


def _add_option(parser: argparse._ActionsContainer, f: dataclasses.Field, kind: Any) -> None:
    """The flag of one option: on / off for booleans, choices for literals, typed values otherwise."""
    help_text = f.metadata.get("help", "")
    origin = get_origin(kind)
    if kind is bool:
        parser.add_argument(_flag(f.name), choices=["on", "off"], default=None, help=help_text + " (on/off)")
    elif origin is Literal:
        parser.add_argument(_flag(f.name), choices=list(get_args(kind)), default=None, help=help_text)
    elif f.name in ("frame_ids",):
        parser.add_argument(_flag(f.name), type=int, nargs="+", default=None, help=help_text)
    elif f.name == "camera_intrinsics":
        parser.add_argument(
            _flag(f.name), type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"), help=help_text
        )
    elif kind is int:
        parser.add_argument(_flag(f.name), type=int, default=None, help=help_text)
    elif kind is float:
        parser.add_argument(_flag(f.name), type=float, default=None, help=help_text)
    else:
        parser.add_argument(_flag(f.name), type=str, default=None, help=help_text)


def config_from_arguments(args: argparse.Namespace) -> TrainConfig:
    """The run's configuration from the parsed flags (see :func:`resolve_arguments`)."""
    return resolve_arguments(args)[0]


def resolve_arguments(args: argparse.Namespace) -> tuple[TrainConfig, str]:
    """Resolve the options: a preset, then ``--config`` YAML, then flags; returns the config and where it started.

    The preset is ``--preset``, else ``paper`` with ``--config``, else ``quickstart`` for synthetic data (the
    no-argument run) and ``paper`` for any other data. ``--resume`` of a run folder without ``--config``
    starts from the run's own ``config.yaml`` instead (returned as ``"resume"``).
    """
    hints = get_type_hints(TrainConfig)
    given: dict[str, Any] = {}
    for f in fields(TrainConfig):
        value = getattr(args, f.name, None)
        if value is None:
            continue
        # Only boolean options take on / off: `--output-dir off` is a folder named off.
        given[f.name] = (value == "on") if hints[f.name] is bool else value
    config_file, preset = getattr(args, "config", None), getattr(args, "preset", None)
    if not config_file and given.get("resume") and given.get("output_dir"):
        saved = Path(given["output_dir"]) / "config.yaml"
        if saved.is_file():
            if preset:
                raise ValueError(f"--preset {preset} with --resume: a resumed run keeps its own options ({saved}).")
            return TrainConfig.from_dict({**flatten_options(read_options(saved)), **given}), "resume"
    if preset is None:
        preset = "paper" if config_file or given.get("data", "synthetic") != "synthetic" else "quickstart"
    values = dict(PRESETS[preset])
    if config_file:
        try:
            return TrainConfig.from_dict({**values, **flatten_options(read_options(config_file)), **given}), preset
        except OptionTypeError as error:
            raise OptionTypeError(f"{config_file}: {error}") from None
    return TrainConfig.from_dict({**values, **given}), preset
