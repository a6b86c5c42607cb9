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
    """Depth (mm) from a relative disparity aligned to the ground truth in scale *and* shift.

    The zero-shot protocol of affine-invariant models (MiDaS §5 "evaluation", Depth Anything §4.2): the
    prediction is resized to the GT size, then ``s, t = argmin sum (s * d + t - 1 / gt)^2`` over the pixels
    inside the caps (least squares in disparity), and the aligned disparity, clamped to
    [1 / max_depth, 1 / min_depth], is inverted. Median scaling alone cannot undo the unknown shift.

    Args:
        disparity: (h, w) predicted relative disparity.
        gt_depth_mm: (H0, W0) ground-truth depth; 0 or NaN where unknown.
        min_depth, max_depth: GT caps in mm (exclusive).

    Returns:
        (H0, W0) float64 depth in mm, > 0 everywhere.

    Raises:
        NoValidDepthError: no GT pixel inside the caps.
    """
    from endodac_recipe.metrics import NoValidDepthError, resize_bilinear

    gt = np.asarray(gt_depth_mm, dtype=np.float64)
    pred = resize_bilinear(np.asarray(disparity, dtype=np.float64), *gt.shape)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    if not valid.any():
        raise NoValidDepthError("no ground-truth pixel inside the depth caps")
    design = np.stack([pred[valid], np.ones(int(valid.sum()))], axis=1)
    (scale, shift), *_ = np.linalg.lstsq(design, 1.0 / gt[valid], rcond=None)
    aligned = np.clip(scale * pred + shift, 1.0 / max_depth, 1.0 / min_depth)
    return 1.0 / aligned
