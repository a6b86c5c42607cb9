"""The camera intrinsics a run warps with, for its export and for point clouds.

With ``--intrinsics learn`` that is the Pose-Intrinsics net's K (paper §2, "Pose-Intrinsics Net"), which
depends on the frame pair, averaged over the run's own training frames; with ``--intrinsics given`` it is
the data's K. Neither depends on whether, or on what, the run was evaluated.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from endodac_recipe.config import TrainConfig
from endodac_recipe.data import collate_train
from endodac_recipe.metrics import normalise_intrinsics
from endodac_recipe.models.pose_intrinsics import PoseIntrinsicsNet


@torch.no_grad()
def run_intrinsics(
    pose: PoseIntrinsicsNet, config: TrainConfig, *, max_samples: int = 32, batch_size: int = 8
) -> list[float] | None:
    """Mean normalised (fx/W, fy/H, cx/W, cy/H) over a run's training frames.

    Up to ``max_samples`` evenly spaced training samples (no augmentation), every (source, target)
    pair of each as in training ([frame f, frame 0] for each neighbour f). ``pose`` is put in eval mode.

    Returns:
        The four values, or None (with a warning) when the training data cannot be read here.
    """
    from endodac_recipe.training.data import build_training_data, resolve_data_path

    try:
        dataset = build_training_data(config, resolve_data_path(config.data), augment=False)
    except (FileNotFoundError, ValueError) as error:  # DataError is a ValueError
        warnings.warn(f"no learned intrinsics: the run's training data cannot be read here ({error})", stacklevel=2)
        return None
    picked = sorted({int(i) for i in np.linspace(0, len(dataset) - 1, min(max_samples, len(dataset))).round()})
    loader = DataLoader(Subset(dataset, picked), batch_size=batch_size, collate_fn=collate_train)
    pose.eval()
    device = next(pose.parameters()).device
    rows = []
    for batch in loader:
        target = batch.frame(0).to(device)
        height, width = target.shape[-2:]
        for f in batch.frame_ids[1:]:
            K = pose(batch.frame(f).to(device), target).K if config.model.intrinsics == "learn" else batch.K[:, 0]
            rows.append(normalise_intrinsics(K.float().cpu().numpy(), width, height))
    mean = np.concatenate(rows).mean(axis=0)
    return [float(v) for v in mean]
