"""How training samples are made, whatever the data kind: one options object for every training builder."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .frames import FrameRecord, TrainFrameDataset, validate_frame_ids

__all__ = ["SampleOptions"]


@dataclass(frozen=True)
class SampleOptions:
    """The options every training data set shares (see :func:`endodac_recipe.data.build_train_dataset`).

    Attributes:
        height, width: network input size (scale 0; LANCZOS from the raw frame).
        frame_ids: target first, then neighbours (offsets in frames, times ``stride``).
        num_scales: number of K scales S.
        augment: flip and colour jitter (off for validation).
        intrinsics: normalised 3x3 / 4x4 K to use instead of the data's, or None.
        stride: neighbour spacing in frames.
        crop: PIL box (left, top, right, bottom) in native pixels, applied before resizing; K follows.
        skip_bad: drop bad samples with a warning (with the count) instead of raising.
        seed: makes augmentation a function of (seed, epoch, index); None draws from torch's RNG.
    """

    height: int
    width: int
    frame_ids: Sequence[int] = (0, -1, 1)
    num_scales: int = 4
    augment: bool = True
    intrinsics: np.ndarray | None = None
    stride: int = 1
    crop: Sequence[int] | None = None
    skip_bad: bool = False
    seed: int | None = None

    def checked_frame_ids(self) -> tuple[int, ...]:
        """``frame_ids`` as a tuple, with ``stride``, checked (ValueError naming the problem)."""
        ids = validate_frame_ids(self.frame_ids)
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}.")
        return ids

    def dataset(self, records: Sequence[FrameRecord], frame_ids: Sequence[int], **kind: Any) -> TrainFrameDataset:
        """A :class:`TrainFrameDataset` of ``records`` with these options; ``kind`` adds what the data kind knows."""
        return TrainFrameDataset(
            records,
            height=self.height,
            width=self.width,
            frame_ids=frame_ids,
            num_scales=self.num_scales,
            augment=self.augment,
            crop=self.crop,
            skip_bad=self.skip_bad,
            seed=self.seed,
            **kind,
        )
