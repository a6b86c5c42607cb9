"""The synthetic EndoDAC experiment, defined once for ``paper_tables.py``, ``testbed.py`` and the diagnostics.

What is here: the presets (the foundation, the target the tables train and score on, the step budget and the
schedule, each dated), the rows' training options (:data:`ROWS`, :data:`ADAPTED`), and training in pieces with the
target's validation depth after each (:func:`train_with_curve`). The scripts import it as ``experiment`` (they run
from ``benchmarks/``; the package itself is installed, or on ``PYTHONPATH``).

The target (:class:`TargetSpec`) is the ``"target"`` synthetic domain (a laparoscope turning about its port,
``endodac_recipe.data.synthetic.TARGET_MOTION``), rendered with every frame's depth so that the oracle can train on
it; its splits cycle through the four scene styles, so the validation and test splits hold every style.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from endodac_recipe.artifacts import model_of_run
from endodac_recipe.config import ADAPTED_STARTS, TrainConfig
from endodac_recipe.config import DECODER_LR_SHARE as RECIPE_DECODER_LR_SHARE
from endodac_recipe.config import PAPER_STARTS as RECIPE_PAPER_STARTS
from endodac_recipe.data import (
    ScaredDepthEvalDataset,
    SyntheticConfig,
    ensure_synthetic_dataset,
    frame_data_path,
    read_camera_pose,
    read_frame_calibration_K,
    relative_pose,
    sequence_layout,
    synthetic_domain,
    write_split_file,
)
from endodac_recipe.evaluation import evaluate_depth
from endodac_recipe.foundation import Foundation, FoundationConfig
from endodac_recipe.run_folder import RunFolder
from endodac_recipe.training import Trainer, TrainResult, train

__all__ = [
    "ADAPTED",
    "DECODER_LR_SHARE",
    "PRESETS",
    "ROWS",
    "Preset",
    "TargetSpec",
    "Triplets",
    "ensure_target",
    "frame_ids",
    "load_triplets",
    "row_config",
    "spaced_split",
    "resumed",
    "start_only",
    "target_config",
    "train_with_curve",
    "validation_point",
    "warmup_steps",
]

#: What the project changes from the reference for every row but the paper's own (measured in benchmarks/README.md,
#: "What changed since the 60-step table" (2026-12-21) and "Why the lighting modules collapsed the depth, and what
#: changed" (2026-12-22); listed in docs/fidelity.md): decoders from Depth Anything's head, temporal
#: pose pairs, pose output x 0.01, the appearance flow from zero heads trained only on the registration.
#: Since the cpu table (2026-12-24) they are the recipe's own defaults (``endodac_recipe.config.ADAPTED_STARTS``).
ADAPTED: dict[str, Any] = dict(ADAPTED_STARTS)
#: The adapted rows' decoders train at this share of the preset's learning rate (``--decoder-lr``; chosen on the
#: target's validation split: benchmarks/README.md, the section "... with the decoders at 1/100 of the lr (2026-12-22)"); the paper's row at the
#: preset's rate, one parameter group, as the paper.
DECODER_LR_SHARE = RECIPE_DECODER_LR_SHARE
#: EndoDAC as its paper and reference code set it up (random decoders, [source, target] pose pairs, pose output x
#: 0.001, the appearance flow from random heads and every loss term, one learning rate).
PAPER_STARTS: dict[str, Any] = dict(RECIPE_PAPER_STARTS)  # the recipe's option defaults
#: The trained rows and what each changes from the shared options, which start as :data:`ADAPTED` (``*_adapted``);
#: ``endodac_published`` is EndoDAC as published (:data:`PAPER_STARTS`).
ROWS: dict[str, dict[str, Any]] = {
    "endodac_adapted": {},
    "endodac_published": PAPER_STARTS,
    "full_adapted": dict(adapter="full"),
    "lora_adapted": dict(adapter="lora"),  # Table 2 (i): LoRA in place of DV-LoRA (u = v = 1, frozen)
    "dvlora_adapted": dict(conv_neck=False),  # Table 2 (ii): without the ConvNeck blocks
    "convneck_adapted": dict(adapter="convneck"),  # the ConvNeck blocks (and decoders) alone, no linear adapter
    "given_K_adapted": dict(intrinsics="given"),  # Table 3: the data's K instead of the learned one
    # depth trained with the exact motion and K of the data (no pose net, no lighting modules): what
    # self-supervision can reach on this target when the camera is known (testbed.py's precondition)
    "oracle": dict(motion="ground-truth", intrinsics="given", lighting=False),
    # diagnostics of the lighting modules: no lighting modules; the appearance flow as the reference trains it
    # (random heads, every loss term); the project's appearance flow held at zero for half the budget
    "no_lighting_adapted": dict(lighting=False),
    "af_reference_adapted": dict(appearance_flow_init="default", appearance_flow_loss="full"),
    "af_held_half_adapted": dict(appearance_flow_start="half"),
}
#: Where a row's ``appearance_flow_start`` is ``"half"``: the appearance flow is held at zero for this share of the
#: budget (the ``endodac_af_held_half`` diagnostic).
APPEARANCE_FLOW_START_SHARE = 0.5


@dataclass(frozen=True)
class TargetSpec:
    """The target data the tables train on and score: ``frames`` frames of ``domain`` in ``sequences`` sequences, the
    last ``test`` the test split, the ``val`` before them validation; ``spacing``: the training pairs are frames
    t - spacing, t, t + spacing (``--frame-ids 0 -s s``)."""

    domain: str = "target"
    frames: int = 300
    sequences: int = 0  # 0: the domain's own count
    val: int = 1
    test: int = 4
    seed: int = 1000
    spacing: int = 1


@dataclass
class Preset:
    """Sizes of one experiment. ``steps`` is the optimiser-step budget of every trained row."""

    foundation: FoundationConfig
    target: TargetSpec
    steps: int
    batch_size: int
    lr: float
    seeds: tuple[int, ...]
    #: The foundation builds (their ``seed``) every compared row runs on.
    foundation_seeds: tuple[int, ...] = (0,)
    #: The DV-LoRA warm-up as a share of the budget (u and v train for the rest); None: the paper's 5000 steps,
    #: capped by the budget.
    warmup_share: Optional[float] = None
    num_workers: int = 1
    mixed_precision: str = "no"
    notes: str = ""
    #: The validation depth of a trained row is measured after every ``curve_every`` steps (and before the first).
    curve_every: int = 50
    #: Written before any row of the preset ran: the budget, the stopping rule, the rows and seeds, and the date.
    registered: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


#: EndoDAC's DV-LoRA warm-up: 5000 optimiser steps (paper §3.1).
PAPER_WARMUP_STEPS = 5000

PRESETS: dict[str, Preset] = {
    # A few minutes on 2 CPU cores: proves the pipeline, not the paper.
    "smoke": Preset(
        foundation=FoundationConfig(
            height=64, width=96, frames=90, steps=12, pose_steps=6, batch_size=4, checkpoint_every=50
        ),
        target=TargetSpec(frames=120, sequences=8, val=2, test=4, spacing=2),
        steps=3,
        batch_size=2,
        lr=2e-4,
        seeds=(0,),
        warmup_share=0.34,
        num_workers=0,
        notes="pipeline check only; numbers mean nothing at 3 steps",
        curve_every=2,
    ),
    # 96x128 frames (the ViT at 84x112); the target with every scene style in validation (4 sequences) and twice in
    # test (8); the training pairs 6 frames apart: the smallest spacing whose depth-dependent flow and focal signal
    # meet the testbed's preconditions on the target's training frames (testbed.py --only signal, 2026-12-24: fx 20 %
    # short loses 0.73 % of the signal at spacing 5, 1.16 % at 6; the median depth-dependent flow is 1.38 px at 6).
    "cpu": Preset(
        foundation=FoundationConfig(height=96, width=128, frames=480, steps=500, pose_steps=120, batch_size=8),
        target=TargetSpec(frames=864, sequences=24, val=4, test=8, spacing=6),
        steps=400,
        batch_size=4,
        lr=2e-4,
        seeds=(0, 1),
        foundation_seeds=(0, 1),
        warmup_share=0.13,
        registered=(
            "2026-12-24, before any row on this target (the spacing 6 set from the testbed's signal, before its "
            "oracle): 400 optimiser steps per trained row (what 25 runs take in "
            "about 8 CPU hours at 2.4 s per step with the lighting modules, plus their evaluations); the DV-LoRA "
            "warm-up 13 % of it (52 steps: the paper's 5000 of about 38,000), u and v train for the rest; stopping "
            "rule: the whole budget, the last checkpoint is scored (no early stopping, no choice of a checkpoint "
            "on validation); foundations 0 and 1 x seeds 0 and 1 for every compared row (endodac_adapted, "
            "endodac_published, full_adapted, oracle, the two starts, zero_shot), foundation 0 x seeds 0 and 1 for "
            "the ablations (lora_adapted, dvlora_adapted, convneck_adapted, given_K_adapted); full's learning rate "
            "chosen on validation from 2e-4, 2e-5, 2e-6 (foundation 0, seed 0; the lowest mean of the two "
            "validation Abs Rel after the budget); the orderings decided on Abs Rel and RMSE by 95 % bootstrap "
            "intervals over sequences x foundations x seeds."
        ),
    ),
    # The paper's sizes for one GPU: ViT-B at 224x280 (frames 256x320), thousands of steps.
    "gpu": Preset(
        foundation=FoundationConfig(
            backbone="vitb",
            height=256,
            width=320,
            frames=6000,
            steps=8000,
            pose_steps=2000,
            batch_size=16,
            checkpoint_every=500,
        ),
        target=TargetSpec(frames=2400, sequences=40, val=4, test=8, spacing=6),
        steps=4000,
        batch_size=8,
        lr=1e-4,
        seeds=(0, 1),
        foundation_seeds=(0, 1),
        warmup_share=0.13,
        num_workers=4,
        mixed_precision="bf16",
        curve_every=250,
    ),
}


def warmup_steps(preset: Preset) -> int:
    """The DV-LoRA warm-up of every trained row: ``warmup_share`` of the budget, else the paper's 5000 (capped)."""
    if preset.warmup_share is not None:
        return max(1, round(preset.steps * preset.warmup_share))
    return min(PAPER_WARMUP_STEPS, preset.steps)


def frame_ids(preset: Preset) -> list[int]:
    """The training frames: the target and its neighbours ``spacing`` frames before and after."""
    return [0, -preset.target.spacing, preset.target.spacing]


def target_config(preset: Preset, domain: Optional[str] = None, seed: Optional[int] = None) -> SyntheticConfig:
    """The preset's target (or another ``domain`` / draw ``seed`` of it) at the foundation's frame size, with every
    frame's depth written (the oracle trains with it; it changes no image)."""
    spec, f = preset.target, preset.foundation
    splits: dict[str, Any] = {"val_sequences": spec.val, "test_sequences": spec.test}
    if spec.sequences:
        splits["num_sequences"] = spec.sequences
    config = synthetic_domain(
        domain or spec.domain,
        num_frames=spec.frames,
        width=f.width,
        height=f.height,
        seed=spec.seed if seed is None else seed,
        **splits,
    )
    return replace(config, scene_points="all")


def ensure_target(folder: Path, preset: Preset, domain: Optional[str] = None) -> Path:
    """The preset's target rendered in ``folder`` (reused when it holds the same config)."""
    return ensure_synthetic_dataset(folder, target_config(preset, domain))


def spaced_split(root: Path, role: str, spacing: int) -> str:
    """The file name of a split of ``role``'s sequences (``train``, ``val``) holding every frame t with both
    neighbours t - spacing and t + spacing (written into ``root/splits`` once)."""
    name = f"{role}_spacing{spacing}_files.txt"
    path = root / "splits" / name
    if not path.is_file():
        folders = sorted({line.split()[0] for line in (root / "splits" / f"{role}_files.txt").read_text().splitlines()
                          if line.strip()})  # fmt: skip
        lines = []
        for folder in folders:
            count = len(list((root / folder / "image_02" / "data").glob("*.png")))
            lines += [(folder, t) for t in range(1 + spacing, count - spacing + 1)]
        if not lines:
            raise ValueError(f"{root}: no {role} frame has neighbours {spacing} frames away; render longer sequences")
        write_split_file(path, lines)
    return name


def appearance_flow_start(value: int | str, preset: Preset) -> int:
    """A row's ``appearance_flow_start``: a step, or ``"half"`` (:data:`APPEARANCE_FLOW_START_SHARE` of the budget)."""
    return int(preset.steps * APPEARANCE_FLOW_START_SHARE) if value == "half" else int(value)


def row_config(
    row: dict[str, Any], preset: Preset, foundation: Foundation, target: Path, run_dir: Path, seed: int
) -> TrainConfig:
    """The training options of a trained row: the shared options and the adapted starts, then what ``row`` changes."""
    f = foundation.config
    values: dict[str, Any] = dict(
        output_dir=str(run_dir),
        data="synthetic",
        data_path=str(target),
        backbone=f.backbone,
        version=f.version,
        weights=str(foundation.weights),
        pose_weights=str(foundation.pose_weights),
        height=f.height,
        width=f.width,
        frame_ids=frame_ids(preset),
        split=spaced_split(target, "train", preset.target.spacing),
        epochs=10_000,
        max_steps=preset.steps,
        lr_step_epochs=10_000,
        batch_size=preset.batch_size,
        num_workers=preset.num_workers,
        lr=preset.lr,
        flow_lr=preset.lr,
        warmup_steps=warmup_steps(preset),
        seed=seed,
        mixed_precision=preset.mixed_precision,
        checkpoint_every=max(preset.steps, 1),
        log_every=max(1, preset.steps // 10),
        evaluate=False,
        export=False,
        **ADAPTED,
        decoder_lr=preset.lr * DECODER_LR_SHARE,
    )
    values.update(row)
    if "appearance_flow_start" in values:
        values["appearance_flow_start"] = appearance_flow_start(values["appearance_flow_start"], preset)
    return TrainConfig.from_dict(values)


def resumed(config: TrainConfig) -> TrainConfig:
    """The row's options with ``--resume``."""
    return TrainConfig.from_dict({**config.flat(), "resume": True})


def start_only(config: TrainConfig) -> TrainResult:
    """A row's networks before their first step (a checkpoint at step 0, so the run folder loads)."""
    run = RunFolder(Path(config.run.output_dir))
    trainer = Trainer(resumed(config) if run.checkpoint.exists() else config, quiet=True)
    trainer.checkpoint()
    return trainer.finish()


def validation_point(result: TrainResult, target: Path) -> dict[str, float]:
    """The trained networks' validation depth on ``target`` (Abs Rel, both protocols) at the result's step."""
    model = model_of_run(result.trained)
    median, aligned = evaluate_depth(model, "synthetic", target, split="val", quiet=True)
    return {"step": result.steps, "median_scaled": median.errors.abs_rel, "aligned": aligned.errors.abs_rel}


def train_with_curve(config: TrainConfig, steps: int, every: int, target: Path) -> tuple[TrainResult, dict[str, Any]]:
    """Train in pieces of ``every`` steps (each resuming the last), the target's *validation* depth before the first
    step and after each piece.

    The curve (``paper_curve.json`` in the run folder) is kept after each piece, so an interrupted row goes on
    where it stopped; the photometric loss and the predicted motion are per step, ``seconds`` the training time.
    """
    run = RunFolder(Path(config.run.output_dir))
    path = run.root / "paper_curve.json"
    curve = (
        json.loads(path.read_text())
        if path.is_file()
        else {"val": [], "photometric": [], "motion": [], "refined_change": [], "seconds": 0.0}
    )
    if not curve["val"]:
        curve["val"].append(validation_point(start_only(config), target))
        path.write_text(json.dumps(curve))
    marks = sorted({min(steps, every * (i + 1)) for i in range(max(1, -(-steps // every)))})
    result = None
    for mark in marks:
        if mark <= curve["val"][-1]["step"]:
            continue
        piece = resumed(config) if run.checkpoint.exists() else config
        result = train(piece, stop_after=mark if mark < steps else None, quiet=True)
        curve["photometric"] += result.curves["photometric"]
        curve["motion"] += result.curves["motion"]
        curve.setdefault("refined_change", []).extend(result.curves["refined_change"])
        curve["seconds"] += result.seconds
        curve["val"].append(validation_point(result, target))
        path.write_text(json.dumps(curve))
    if result is None:  # every piece was done before: the finished run from its folder
        result = start_only(config)
    return result, curve


@dataclass
class Triplets:
    """(N, 3, 3, H, W) frames t, t-k, t+k; (N, H, W) exact depth of t (mm); (N, 2, 4, 4) T(t -> t-k), T(t -> t+k)
    (mm); (N, 4, 4) pixel K."""

    images: torch.Tensor
    depth: torch.Tensor
    T: torch.Tensor
    K: torch.Tensor

    def __len__(self) -> int:
        return len(self.images)

    def split(self, held_out: float = 0.2) -> tuple["Triplets", "Triplets"]:
        """Train / held-out parts: the held-out part is the last ``held_out`` share of the triplets (so the last
        training sequences of the draw)."""
        n = len(self)
        cut = int(round(n * (1 - held_out)))
        part = lambda a, b: Triplets(self.images[a:b], self.depth[a:b], self.T[a:b], self.K[a:b])  # noqa: E731
        return part(0, cut), part(cut, n)


def load_triplets(root: Path, config, spacing: int, height: int, width: int) -> Triplets:
    """Every training-sequence frame t of the draw with its neighbours t - spacing and t + spacing."""
    layout = [(f, n) for f, role, n in sequence_layout(config) if role == "train"]
    write_split_file(root / "splits" / "diagnostic_files.txt", [(f, i) for f, n in layout for i in range(1, n + 1)])
    frames = ScaredDepthEvalDataset(
        root, height=height, width=width, split="diagnostic", intrinsics_from_frame_data=True
    )
    where = {(line.folder, line.frame_index): j for j, line in enumerate(frames.lines)}
    images, depths, transforms, ks = [], [], [], []
    for folder, n in layout:
        for k in range(1 + spacing, n + 1 - spacing):
            sample = frames[where[(folder, k)]]
            pose = read_camera_pose(frame_data_path(root, folder, k))
            neighbours = (-spacing, spacing)
            images.append(torch.stack([sample.image] + [frames[where[(folder, k + f)]].image for f in neighbours]))
            depths.append(sample.depth_gt)
            rel = [relative_pose(pose, read_camera_pose(frame_data_path(root, folder, k + f))) for f in neighbours]
            transforms.append(torch.tensor(np.stack(rel), dtype=torch.float32))
            K = np.eye(4)
            K[:3, :3] = read_frame_calibration_K(frame_data_path(root, folder, k))
            K[0] *= width / config.width
            K[1] *= height / config.height
            ks.append(torch.tensor(K, dtype=torch.float32))
    return Triplets(torch.stack(images), torch.stack(depths), torch.stack(transforms), torch.stack(ks))
