"""Affine-invariant relative depth: the normalisation and loss Depth Anything is trained with.

Depth Anything (Yang et al., CVPR 2024, §3.1, eq. 1-2) follows MiDaS (Ranftl et al., TPAMI 2022,
§5, eq. 5-7): prediction and ground truth are disparities known only up to scale and shift, so each
is normalised per image by its median ``t(d)`` and its mean absolute deviation from the median
``s(d)``,

    d_hat = (d - t(d)) / s(d),    t(d) = median(d),    s(d) = (1 / M) * sum_i |d_i - t(d)|,

and the loss is the mean absolute difference of the normalised maps over the M valid pixels,
``rho = (1 / M) * sum_i |d_hat*_i - d_hat_i|``. It is invariant to any positive scale and any shift
of the prediction. (MiDaS's trimmed variant, which drops the largest 20 % of residuals, is not used:
Depth Anything's eq. 1 averages over every pixel.)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

#: Lower bound of the mean absolute deviation, so a constant map (all d = t) gives 0, not 0 / 0.
EPS = 1e-12


def normalise_affine(disparity: Tensor, mask: Tensor | None = None) -> Tensor:
    """Per-image ``(d - median) / mean|d - median|`` over the valid pixels (eq. 2).

    Args:
        disparity: (B, H, W) or (B, 1, H, W) disparity (any scale and shift).
        mask: same shape, bool; pixels that count (default: all). Invalid pixels come back as 0.

    Returns:
        Tensor of ``disparity``'s shape: the normalised map.
    """
    d = disparity.flatten(1)
    if d.dtype not in (torch.float32, torch.float64):  # reduced precision is too coarse for a median
        d = d.float()
    m = torch.ones_like(d, dtype=torch.bool) if mask is None else mask.flatten(1).bool()
    if m.shape != d.shape:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match disparity {tuple(disparity.shape)}")
    out = torch.zeros_like(d)
    for i in range(d.shape[0]):  # a masked median has no batched form in torch: one small loop
        valid = d[i][m[i]]
        if valid.numel() == 0:
            continue
        # torch.median returns the lower middle value for even counts; the mean of the two middle values
        # is the textbook median, which the hand computation in the tests uses as well.
        t = valid.quantile(0.5)
        s = (valid - t).abs().mean()
        out[i][m[i]] = (valid - t) / s.clamp(min=EPS)
    return out.view_as(disparity)


def affine_invariant_loss(prediction: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Depth Anything's affine-invariant loss (eq. 1): mean over images of the mean |d_hat* - d_hat|.

    Args:
        prediction: (B, H, W) predicted relative disparity.
        target: (B, H, W) ground-truth disparity (e.g. 1 / depth), same shape.
        mask: (B, H, W) bool, valid ground-truth pixels (default: all).

    Returns:
        Scalar loss; images without a valid pixel contribute nothing.
    """
    if prediction.shape != target.shape:
        raise ValueError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ in shape")
    m = torch.ones_like(target, dtype=torch.bool) if mask is None else mask.bool()
    residual = (normalise_affine(prediction, m) - normalise_affine(target, m)).abs() * m
    counts = m.flatten(1).sum(1)
    per_image = residual.flatten(1).sum(1) / counts.clamp(min=1)
    has_pixels = counts > 0
    if not bool(has_pixels.any()):
        return prediction.sum() * 0.0
    return per_image[has_pixels].mean()


def depth_to_disparity(depth: Tensor) -> tuple[Tensor, Tensor]:
    """(disparity, valid mask) from a depth map in which 0 or non-finite values mean unknown."""
    valid = torch.isfinite(depth) & (depth > 0)
    disparity = torch.where(valid, 1.0 / depth.clamp(min=1e-12), torch.zeros_like(depth))
    return disparity, valid


def align_disparity_to_depth(
    disparity: np.ndarray, gt_depth_mm: np.ndarray, min_depth: float, max_depth: float
) -> np.ndarray:
    """Depth (mm) from a relative disparity aligned to the ground truth in scale *and* shift: see
    :func:`endodac_recipe.metrics.align_disparity_scale_shift` (the affine-invariant protocol)."""
    from endodac_recipe.metrics import align_disparity_scale_shift

    return align_disparity_scale_shift(disparity, gt_depth_mm, min_depth, max_depth)
