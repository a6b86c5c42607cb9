"""The training configuration: one typed dataclass, read from flags and YAML, saved beside each run."""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Optional, get_args, get_origin, get_type_hints

import yaml

DataKind = Literal["synthetic", "scared", "hamlyn", "c3vd", "video", "folder"]
TRAIN_DATA: tuple[str, ...] = ("synthetic", "scared", "video", "folder")
#: Patch size of the DINOv2 ViT, and the factor the decoder pyramid needs (4 scales, ResNet strides).
PATCH, PYRAMID = 14, 32


@dataclass
class TrainConfig:
    """Everything a training run needs. Defaults are the paper's (SCARED at 256×320, ViT-B, 20 epochs).

    ``python -m endodac_recipe.train`` with no arguments uses :func:`quickstart_config` instead: the
    built-in synthetic data, a small ViT-S DepthNet at a small resolution, a few minutes on a CPU.
    """

    output_dir: str = field(default="", metadata={"help": "Run directory (default: runs/endodac-<time>)."})
    data: DataKind = field(default="scared", metadata={"help": "Training data: synthetic, scared, video, folder."})
    data_path: str = field(default="", metadata={"help": "Data root / video / frame folder (synthetic: generated if missing)."})
    split: str = field(default="train", metadata={"help": "Split file name (synthetic/scared)."})
    eval_data: str = field(default="", metadata={"help": "Data to evaluate on after training (default: same as --data)."})
    eval_data_path: str = field(default="", metadata={"help": "Path of --eval-data (default: --data-path)."})
    synthetic_frames: int = field(default=0, metadata={"help": "Total synthetic frames when generated (0: the generator default)."})
    backbone: Literal["vits", "vitb", "vitl"] = field(default="vitb", metadata={"help": "DINOv2 ViT size."})
    version: Literal["v1", "v2"] = field(default="v1", metadata={"help": "Depth Anything version (which blocks feed the head)."})
    weights: str = field(default="", metadata={"help": "Local Depth Anything file/folder (.pth, safetensors, HF folder); empty: random init."})
    pose_weights: str = field(default="", metadata={"help": "Local ImageNet ResNet-18 state dict for the pose and lighting encoders."})
    height: int = field(default=256, metadata={"help": "Input height (multiple of 32)."})
    width: int = field(default=320, metadata={"help": "Input width (multiple of 32)."})
    vit_height: int = field(default=0, metadata={"help": "ViT input height, multiple of 14 (0: 7/8 of --height, 224 for 256)."})
    vit_width: int = field(default=0, metadata={"help": "ViT input width, multiple of 14 (0: 7/8 of --width, 280 for 320)."})
    epochs: int = field(default=20, metadata={"help": "Epochs (the paper: 20)."})
    max_steps: int = field(default=0, metadata={"help": "Stop after this many optimiser steps (0: run all epochs)."})
    batch_size: int = field(default=8, metadata={"help": "Global batch size (split across processes)."})
    num_workers: int = field(default=2, metadata={"help": "DataLoader workers per process."})
    lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate of DepthNet + Pose-Intrinsics + appearance flow."})
    flow_lr: float = field(default=1e-4, metadata={"help": "AdamW learning rate of the optical-flow network."})
    weight_decay: float = field(default=0.01, metadata={"help": "AdamW weight decay."})
    lr_step_epochs: int = field(default=10, metadata={"help": "Step decay: multiply the learning rates by --lr-gamma every N epochs."})
    lr_gamma: float = field(default=0.1, metadata={"help": "Step decay factor."})
    warmup_steps: int = field(default=5000, metadata={"help": "DV-LoRA warm-up steps (A, B train), then u, v train (the paper: 5000)."})
    rank: int = field(default=4, metadata={"help": "DV-LoRA / LoRA rank."})
    conv_neck: bool = field(default=True, metadata={"help": "ConvNeck blocks after blocks 3, 6, 9, 12 (on/off)."})
    intrinsics: Literal["learn", "given"] = field(default="learn", metadata={"help": "Learn K with the intrinsics head, or use the data's K."})
    camera_intrinsics: Optional[list[float]] = field(default=None, metadata={"help": "Normalised fx fy cx cy for video/folder data."})
    lighting: bool = field(default=True, metadata={"help": "AF-SfMLearner optical-flow + appearance-flow modules (on/off)."})
    adapter: Literal["dvlora", "lora", "full"] = field(default="dvlora", metadata={"help": "dvlora, lora (u, v fixed at 1), or full fine-tuning."})
    disparity_smoothness: float = field(default=1e-3, metadata={"help": "Edge-aware smoothness weight (EndoDAC 1e-3)."})
    min_depth: float = field(default=0.1, metadata={"help": "Depth range of the disparity parameterisation (model units; depth is up to scale)."})
    max_depth: float = field(default=150.0, metadata={"help": "Depth range of the disparity parameterisation (model units; depth is up to scale)."})
    frame_ids: list[int] = field(default_factory=lambda: [0, -1, 1], metadata={"help": "Target first, then neighbours."})
    seed: int = field(default=314, metadata={"help": "Random seed (the reference's 314)."})
    mixed_precision: Literal["no", "bf16", "fp16"] = field(default="no", metadata={"help": "accelerate mixed precision."})
    checkpoint_every: int = field(default=500, metadata={"help": "Write a checkpoint every N steps (and at every epoch end)."})
    log_every: int = field(default=50, metadata={"help": "TensorBoard scalars every N steps (images every 4N)."})
    skip_bad: bool = field(default=False, metadata={"help": "Skip unreadable samples with a warning instead of stopping."})
    evaluate: bool = field(default=True, metadata={"help": "Evaluate after training (on/off)."})
    export: bool = field(default=True, metadata={"help": "Export the adapter after training (on/off)."})
    resume: bool = field(default=False, metadata={"help": "Continue the run in --output-dir from its last checkpoint."})

    def __post_init__(self) -> None:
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
        if self.batch_size <= 0 or self.epochs <= 0 or self.max_steps < 0:
            raise ValueError("--batch-size and --epochs must be positive, --max-steps >= 0.")
        if not self.output_dir:
            self.output_dir = str(Path("runs") / f"endodac-{_dt.datetime.now():%Y%m%d-%H%M%S}")

    # ---------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save_yaml(self, path: Path | str) -> None:
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown training option(s) {unknown}; see python -m endodac_recipe.train --help.")
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: Path | str) -> "TrainConfig":
        values = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a training config must be a YAML mapping of option: value.")
        return cls.from_dict(values)

    @property
    def run_dir(self) -> Path:
        return Path(self.output_dir)


def quickstart_config(**overrides: Any) -> TrainConfig:
    """The built-in default job: synthetic endoscopy, ViT-S, 128×160, a few minutes on 2 CPU cores."""
    values: dict[str, Any] = dict(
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
    )
    values.update(overrides)
    return TrainConfig(**values)


# ------------------------------------------------------------------------------- command line
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`TrainConfig` field; defaults stay unset so YAML and presets can fill them."""
    hints = get_type_hints(TrainConfig)
    for f in fields(TrainConfig):
        kind = hints[f.name]
        help_text = f.metadata.get("help", "")
        origin = get_origin(kind)
        if kind is bool:
            parser.add_argument(_flag(f.name), choices=["on", "off"], default=None, help=help_text + " (on/off)")
        elif origin is Literal:
            parser.add_argument(_flag(f.name), choices=list(get_args(kind)), default=None, help=help_text)
        elif f.name in ("frame_ids",):
            parser.add_argument(_flag(f.name), type=int, nargs="+", default=None, help=help_text)
        elif f.name == "camera_intrinsics":
            parser.add_argument(_flag(f.name), type=float, nargs=4, default=None, metavar=("FX", "FY", "CX", "CY"), help=help_text)
        elif kind is int:
            parser.add_argument(_flag(f.name), type=int, default=None, help=help_text)
        elif kind is float:
            parser.add_argument(_flag(f.name), type=float, default=None, help=help_text)
        else:
            parser.add_argument(_flag(f.name), type=str, default=None, help=help_text)
    # `--resume` as a plain switch too (`--resume` alone means on).
    for action in parser._actions:
        if action.dest == "resume":
            action.nargs = "?"
            action.const = "on"


def config_from_arguments(args: argparse.Namespace) -> TrainConfig:
    """Resolve: the quickstart preset (no --config, synthetic data) or defaults, then YAML, then flags."""
    given: dict[str, Any] = {}
    for f in fields(TrainConfig):
        value = getattr(args, f.name, None)
        if value is None:
            continue
        given[f.name] = (value == "on") if isinstance(value, str) and value in ("on", "off") else value
    if getattr(args, "config", None):
        values = yaml.safe_load(Path(args.config).read_text()) or {}
        if not isinstance(values, dict):
            raise ValueError(f"{args.config}: a training config must be a YAML mapping of option: value.")
        values.update(given)
        return TrainConfig.from_dict(values)
    if given.get("resume") and given.get("output_dir"):
        saved = Path(given["output_dir"]) / "config.yaml"
        if saved.is_file():
            values = yaml.safe_load(saved.read_text())
            values.update(given)
            return TrainConfig.from_dict(values)
    if given.get("data", "synthetic") == "synthetic":
        return quickstart_config(**given)
    return TrainConfig(**given)
