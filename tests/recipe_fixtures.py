"""Shared tiny set-ups for the training / evaluation / export tests: synthetic data and a small config."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from endodac_recipe.config import TrainConfig, quickstart_config
from endodac_recipe.data import ensure_synthetic_dataset
from endodac_recipe.data.synthetic import SyntheticConfig

#: Small synthetic endoscopy: 4 sequences (2 train, 2 test = pose sequences 1 and 2) at 160×128.
TINY_SYNTHETIC = dict(width=160, height=128, num_frames=64, num_sequences=4, val_sequences=0, test_sequences=2)


def tiny_synthetic(root: Path) -> Path:
    return ensure_synthetic_dataset(root, SyntheticConfig(**TINY_SYNTHETIC))


def tiny_config(data_path: Path, output_dir: Path, **overrides: Any) -> TrainConfig:
    """A run of a few steps: ViT-S at 64×96 (ViT 56×84), batch 2, no workers, lighting on."""
    values: dict[str, Any] = dict(
        data="synthetic",
        data_path=str(data_path),
        output_dir=str(output_dir),
        height=64,
        width=96,
        batch_size=2,
        num_workers=0,
        max_steps=3,
        warmup_steps=2,
        checkpoint_every=100,
        log_every=1,
        evaluate=False,
        export=False,
    )
    values.update(overrides)
    return quickstart_config(**values)
