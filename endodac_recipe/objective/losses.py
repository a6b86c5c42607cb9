"""Self-supervised losses of EndoDAC: photometric error, smoothness, and the composite losses.

Building blocks (pure functions, shapes checked at entry):

- :func:`ssim_loss`, :func:`photometric_error` (paper eq. for L_p, alpha = 0.85),
  :func:`masked_mean`, :func:`edge_aware_smoothness` (paper eq. for L_e),
  :func:`normalise_disparity`, :func:`appearance_flow_smoothness` (AF-SfMLearner's S_b).

Composite losses (ShuweiShao/AF-SfMLearner / BeileiCui/EndoDAC ``trainer_end_to_end.py``), on typed inputs:

- :func:`main_loss`: the loss L of depth, pose, intrinsics and the appearance-flow network.
- :func:`position_loss`: the loss L0 of the optical-flow network.
- :func:`main_loss_without_lighting`: L with the lighting modules off (``--lighting off``).

Images are RGB in [0, 1]; SSIM and the photometric error run in float32 even under autocast
(C1 = 1e-4 is below bfloat16's resolution near 1). A scale s of a pyramid has resolution (H / 2^s, W / 2^s); scale 0 is
the training resolution. Each scale's photometric error is taken at the resolution of its reconstruction Î_f^s
(:data:`MultiscaleLoss`): the frame's (EndoDAC, monodepth2) or the scale's (monodepth v1); the target, the refined
target and the masks it is compared under are resized to it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from endodac_recipe.objective.geometry import check_shape, full_precision, image_pyramid
from endodac_recipe.objective.loss_terms import (
    LightingTerms,
    LossWeights,
    MainLossBreakdown,
    PositionLossBreakdown,
    ReprojectionTerms,
    as_scale_tuple,
)

__all__ = [
    "AppearanceFlowLoss",
    "LightingTerms",
    "LossWeights",
    "MainLossBreakdown",
    "MultiscaleLoss",
    "PositionLossBreakdown",
    "Reprojection",
    "ReprojectionTerms",
    "appearance_flow_smoothness",
    "edge_aware_smoothness",
    "main_loss",
    "main_loss_without_lighting",
    "masked_mean",
    "normalise_disparity",
    "photometric_error",
    "position_loss",
    "ssim_from_local_means",
    "ssim_loss",
]

#: What the appearance-flow network learns from in :func:`main_loss`: ``"full"``, every term (EndoDAC /
#: AF-SfMLearner), or ``"registration"``, only the constraint |R - sg(W)| and its smoothness.
AppearanceFlowLoss = Literal["full", "registration"]

#: Where the photometric error of scale s is taken, which the training step chooses when it warps
#: (``--multiscale-loss``): ``"upsampled"`` (EndoDAC, monodepth2: the scale's depth upsampled to the frame, the
#: source warped at the frame's resolution) or ``"downsampled"`` (monodepth v1 / SfMLearner's multi-scale loss,
#: monodepth2's ``--v1_multiscale``: the source downsampled to the scale and warped with the scale's own depth and K
#: scaled alike, so a displacement of n pixels is n / 2^s pixels at scale s and the pose can find a motion the frame's
#: fine texture hides; ``benchmarks/README.md``, "The photometric basin"). The losses follow the reconstructions'
#: size.
MultiscaleLoss = Literal["upsampled", "downsampled"]

_SSIM_C1 = 0.01**2
_SSIM_C2 = 0.03**2
_MASK_EPS = 1e-7


def _check_pair(a: Tensor, name_a: str, b: Tensor, name_b: str) -> None:
    check_shape(a, name_a, ("B", "C", "H", "W"))
    check_shape(b, name_b, ("B", "C", "H", "W"))
    if a.shape != b.shape:
        raise ValueError(f"{name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} must have the same shape")


def _box_mean_3x3(x: Tensor) -> Tensor:
    """(B, C, H + 2, W + 2) -> (B, C, H, W) mean over 3x3 windows, as ``F.avg_pool2d(x, 3, 1)``.

    Separable sums of shifted slices: 1.6-1.9x faster than ``avg_pool2d`` on CPU, forward and backward
    (``benchmarks/ssim_speed.py``).
    """
    rows = x[..., :, :-2] + x[..., :, 1:-1] + x[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


@full_precision
def ssim_loss(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel SSIM dissimilarity ``clamp((1 - SSIM(x, y)) / 2, 0, 1)`` on 3x3 windows.

    Local means and (biased) variances come from a 3x3 average pool of the reflection-padded
    inputs; ``SSIM = (2 mu_x mu_y + C1)(2 s_xy + C2) / ((mu_x^2 + mu_y^2 + C1)(s_x^2 + s_y^2 + C2))``
    with C1 = 0.01^2, C2 = 0.03^2 (monodepth2 / AF-SfMLearner).

    Args:
        x, y: (B, C, H, W) images in [0, 1].

    Returns:
        (B, C, H, W) loss per pixel and channel, 0 where x == y.
    """
    _check_pair(x, "x", y, "y")
    # Each local mean on its own padded tensor. One stacked (B, 5C, H, W) tensor, split afterwards, costs a
    # concatenation and, in the backward, a zero gradient the stack's size per slice: 0.65x avg_pool2d's speed at
    # 256x320, where separate tensors are 1.66x (benchmarks/ssim_speed.py; benchmarks/README.md, "after the SSIM
    # change").
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = _box_mean_3x3(x), _box_mean_3x3(y)
    mean_xx, mean_yy, mean_xy = _box_mean_3x3(x * x), _box_mean_3x3(y * y), _box_mean_3x3(x * y)
    return ssim_from_local_means(mu_x, mu_y, mean_xx, mean_yy, mean_xy)


def ssim_from_local_means(mu_x: Tensor, mu_y: Tensor, mean_xx: Tensor, mean_yy: Tensor, mean_xy: Tensor) -> Tensor:
    """``clamp((1 - SSIM) / 2, 0, 1)`` from the five local means (however they were pooled; :func:`ssim_loss`)."""
    sigma_x = mean_xx - mu_x**2
    sigma_y = mean_yy - mu_y**2
    sigma_xy = mean_xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _SSIM_C1) * (2 * sigma_xy + _SSIM_C2)
    denominator = (mu_x**2 + mu_y**2 + _SSIM_C1) * (sigma_x + sigma_y + _SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


@full_precision
def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85) -> Tensor:
    """Per-pixel photometric error, the paper's L_p.

    ``pe = alpha (1 - SSIM(I_t, I_{s->t})) / 2 + (1 - alpha) |I_t - I_{s->t}|``, each term averaged
    over the colour channels.

    Args:
        pred: (B, C, H, W) reconstructed image.
        target: (B, C, H, W) target image.
        alpha: SSIM weight (0.85 in the paper).

    Returns:
        (B, 1, H, W) error per pixel.
    """
    _check_pair(pred, "pred", target, "target")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    l1 = (target - pred).abs().mean(1, keepdim=True)
    if alpha == 0.0:
        return l1
    return alpha * ssim_loss(pred, target).mean(1, keepdim=True) + (1 - alpha) * l1


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean over the masked elements, ``<X>_M = sum(X M) / sum(M)``.

    The denominator is clamped at 1e-7, so an empty mask gives 0 instead of NaN.

    Args:
        values: (B, C, H, W) values.
        mask: (B, 1, H, W) or (B, C, H, W) weights in [0, 1]; broadcast over channels.

    Returns:
        Scalar tensor.
    """
    b, c, h, w = check_shape(values, "values", ("B", "C", "H", "W"))
    check_shape(mask, "mask", ("B", "C", "H", "W"))
    if mask.shape[0] != b or mask.shape[2:] != (h, w) or mask.shape[1] not in (1, c):
        raise ValueError(
            f"mask {tuple(mask.shape)} must be (B, 1, H, W) or (B, C, H, W) for values {tuple(values.shape)}"
        )
    mask = mask.expand_as(values)
    return (values * mask).sum() / mask.sum().clamp_min(_MASK_EPS)


def _gradients(x: Tensor) -> tuple[Tensor, Tensor]:
    """Absolute forward differences along x (B, C, H, W-1) and y (B, C, H-1, W)."""
    return (x[..., :, :-1] - x[..., :, 1:]).abs(), (x[..., :-1, :] - x[..., 1:, :]).abs()


def normalise_disparity(disp: Tensor) -> Tensor:
    """Mean-normalised inverse depth ``d / (mean_HW(d) + 1e-7)``, per image and channel.

    Makes the smoothness term invariant to the scale of the depth (paper: "d represents the
    mean-normalized inverse depth"). :func:`main_loss` applies it before :func:`edge_aware_smoothness`.

    Args:
        disp: (B, 1, H, W) disparity.

    Returns:
        (B, 1, H, W).
    """
    check_shape(disp, "disp", ("B", "C", "H", "W"))
    return disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)


def edge_aware_smoothness(values: Tensor, image: Tensor) -> Tensor:
    """Edge-aware first-order smoothness, the paper's L_e.

    ``S(d; I) = mean(|dx d| e^{-mean_c |dx I|}) + mean(|dy d| e^{-mean_c |dy I|})``.

    It does **not** normalise ``values``: for the depth term pass
    ``normalise_disparity(disp)``; the optical-flow smoothness passes the raw flow.

    Args:
        values: (B, C, H, W) map to smooth (C = 1 disparity, C = 2 flow).
        image: (B, 3, H, W) image whose edges relax the penalty, same H, W.

    Returns:
        Scalar tensor.
    """
    b, _, h, w = check_shape(values, "values", ("B", "C", "H", "W"))
    check_shape(image, "image", (b, "C", h, w))
    if h < 2 or w < 2:
        raise ValueError(f"smoothness needs at least 2x2 pixels, got {h}x{w}")
    grad_x, grad_y = _gradients(values)
    image_x, image_y = _gradients(image)
    grad_x = grad_x * torch.exp(-image_x.mean(1, keepdim=True))
    grad_y = grad_y * torch.exp(-image_y.mean(1, keepdim=True))
    return grad_x.mean() + grad_y.mean()


def appearance_flow_smoothness(appearance_flow: Tensor, target: Tensor, registration: Tensor, mask: Tensor) -> Tensor:
    """Masked edge-aware smoothness of the appearance flow, AF-SfMLearner's S_b.

    ``S_b = sum(mean_c|dx A| e^{-mean_c|dx (I_0 - W)|} M_x) / sum(M_x) + (same in y)``, where
    M_x = M[..., :-1] and M_y = M[..., :-1, :] (the mask of the first pixel of each pair). Edges
    of the residual I_0 - W, not of the image, relax the penalty.

    Args:
        appearance_flow: (B, 3, H, W) appearance flow A at full resolution.
        target: (B, 3, H, W) target image I_0.
        registration: (B, 3, H, W) registered source W (pass it detached, as the reference).
        mask: (B, 1, H, W) occlusion mask M.

    Returns:
        Scalar tensor.
    """
    b, c, h, w = check_shape(appearance_flow, "appearance_flow", ("B", "C", "H", "W"))
    _check_pair(target, "target", registration, "registration")
    check_shape(target, "target", (b, "C", h, w))
    check_shape(mask, "mask", (b, 1, h, w))
    grad_x, grad_y = (g.mean(1, keepdim=True) for g in _gradients(appearance_flow))
    residual_x, residual_y = (g.mean(1, keepdim=True) for g in _gradients(target - registration))
    mask_x, mask_y = mask[..., :, :-1], mask[..., :-1, :]
    term_x = (grad_x * torch.exp(-residual_x) * mask_x).sum() / mask_x.sum().clamp_min(_MASK_EPS)
    term_y = (grad_y * torch.exp(-residual_y) * mask_y).sum() / mask_y.sum().clamp_min(_MASK_EPS)
    return term_x + term_y


def _resized(x: Tensor, like: Tensor) -> Tensor:
    """``x`` (B, C, H, W) at ``like``'s resolution: itself when it has it, else its :func:`image_pyramid` level of
    that size (so a resized target is the pyramid's level exactly), else one antialiased bilinear resize."""
    h, w = x.shape[-2:]
    size = tuple(like.shape[-2:])
    scales = [s for s in range(max(h, w).bit_length()) if (h // 2**s, w // 2**s) == size]
    if scales:
        return image_pyramid(x, scales[0] + 1)[-1]
    return F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)


def _target_at(pyramid: Sequence[Tensor], like: Tensor) -> Tensor:
    """The pyramid's level at ``like``'s resolution (scale 0 for a reconstruction at the frame's), else resized."""
    for level in pyramid:
        if level.shape[-2:] == like.shape[-2:]:
            return level
    return _resized(pyramid[0], like)


def _mean(values: Sequence[Tensor]) -> Tensor:
    return torch.stack(list(values)).mean()


def _disparity_smoothness(reprojection: ReprojectionTerms, scale: int) -> Tensor:
    """S(d_s / mean(d_s); color(0, s)) / 2^s."""
    disp = normalise_disparity(reprojection.disparities[scale])
    return edge_aware_smoothness(disp, reprojection.target_pyramid[scale]) / (2**scale)


def _check_lighting(lighting: Sequence[LightingTerms], scales: int, sources: int | None) -> None:
    if isinstance(lighting, LightingTerms) or len(lighting) == 0:
        raise TypeError("lighting must be a non-empty sequence of LightingTerms, one per source frame")
    if sources is not None and len(lighting) != sources:
        raise ValueError(f"{len(lighting)} LightingTerms for {sources} reprojected source frames")
    for i, terms in enumerate(lighting):
        if not isinstance(terms, LightingTerms):
            raise TypeError(f"lighting[{i}] must be LightingTerms, got {type(terms).__name__}")
        if terms.num_scales != scales:
            raise ValueError(f"lighting[{i}] has {terms.num_scales} scales, expected {scales}")


def main_loss(
    reprojection: ReprojectionTerms,
    lighting: Sequence[LightingTerms],
    weights: LossWeights = LossWeights(),
    *,
    appearance_flow_loss: AppearanceFlowLoss = "full",
) -> MainLossBreakdown:
    """The main loss L of EndoDAC (trains depth, pose, intrinsics and the appearance-flow network).

    For each scale s, averaging over the source frames f (the reference's "1/2 sum_f"):

    ``L_s = <pe(Î_f^s, R_f^s)>_{M_f}
    + w_tc <mean_c |R_f^s - sg(W_f^0)|>_{M_f}
    + w_ts S_b(A_f^s; I_0, sg(W_f^s), M_f)
    + w_d S(d_s / mean(d_s); color(0, s)) / 2^s``

    and ``L = mean_s L_s``. With ``appearance_flow_loss="full"`` (the reference) the refined target R is not
    detached in the first term: the appearance-flow network learns through it, i.e. it may move the target
    towards the reconstruction. With ``"registration"`` that term sees sg(R): the appearance flow learns only to
    match the registered source (the constraint and its smoothness), and the photometric term only moves the
    depth, pose and intrinsics. ``lighting[i]`` belongs to ``reprojection.reprojected[i]``. A reconstruction Î_f^s at
    the scale's resolution (``--multiscale-loss downsampled``) is compared with R_f^s under M_f resized to it
    (:data:`MultiscaleLoss`); the other terms stay at the frame's resolution.

    Args:
        reprojection: target pyramid, disparities and depth/pose reconstructions.
        lighting: one :class:`LightingTerms` per source frame.
        weights: loss weights (EndoDAC defaults).
        appearance_flow_loss: :data:`AppearanceFlowLoss`, what the appearance flow learns from.

    Returns:
        :class:`MainLossBreakdown`.
    """
    scales = reprojection.num_scales
    _check_lighting(lighting, scales, reprojection.num_sources)
    if lighting[0].occlusion_mask.shape[2:] != reprojection.target_pyramid[0].shape[2:]:
        raise ValueError("lighting terms and target_pyramid[0] must have the same resolution")
    target = reprojection.target_pyramid[0]
    per_scale, rep, tc, ts, ds = [], [], [], [], []
    for s in range(scales):
        rep_f, tc_f, ts_f = [], [], []
        for reprojected, terms in zip(reprojection.reprojected, lighting):
            mask = terms.occlusion_mask.detach()
            refined = terms.refined[s]
            target_s = refined.detach() if appearance_flow_loss == "registration" else refined
            error = photometric_error(reprojected[s], _resized(target_s, reprojected[s]), weights.ssim_alpha)
            rep_f.append(masked_mean(error, _resized(mask, reprojected[s])))
            constraint = (refined - terms.registration[0].detach()).abs().mean(1, keepdim=True)
            tc_f.append(masked_mean(constraint, mask))
            ts_f.append(
                appearance_flow_smoothness(terms.appearance_flow[s], target, terms.registration[s].detach(), mask)
            )
        rep.append(_mean(rep_f))
        tc.append(weights.transform_constraint * _mean(tc_f))
        ts.append(weights.transform_smoothness * _mean(ts_f))
        ds.append(weights.disparity_smoothness * _disparity_smoothness(reprojection, s))
        per_scale.append(rep[-1] + tc[-1] + ts[-1] + ds[-1])
    return MainLossBreakdown(
        total=_mean(per_scale),
        per_scale=tuple(per_scale),
        reprojection=_mean(rep),
        disparity_smoothness=_mean(ds),
        transform_constraint=_mean(tc),
        transform_smoothness=_mean(ts),
    )


#: How the photometric errors of the source frames combine at a pixel without the lighting modules: their
#: ``"mean"`` (EndoDAC, AF-SfMLearner) or their ``"min"`` (monodepth2's per-pixel minimum reprojection).
Reprojection = Literal["mean", "min"]


def _reprojection_term(
    reprojection: ReprojectionTerms, s: int, weights: LossWeights, combine: Reprojection, auto_mask: bool
) -> Tensor:
    """The photometric term of scale ``s`` (see :func:`main_loss_without_lighting`), at the resolution of the scale's
    reconstructions (:data:`MultiscaleLoss`)."""
    warped = [r[s] for r in reprojection.reprojected]
    target = _target_at(reprojection.target_pyramid, warped[0])
    errors = torch.cat([photometric_error(r, target, weights.ssim_alpha) for r in warped], 1)
    if not auto_mask:
        return errors.min(1).values.mean() if combine == "min" else errors.mean()
    if not reprojection.sources:
        raise ValueError("auto-masking compares with the unwarped sources: give ReprojectionTerms.sources")
    # monodepth2 (trainer.py): the unwarped source's error, plus a little noise to break ties, competes with the
    # warped one; where it is lower (a static camera, a surface moving with it) the pixel is left out.
    identity = torch.cat(
        [photometric_error(_resized(f, target), target, weights.ssim_alpha) for f in reprojection.sources], 1
    )
    identity = identity + 1e-5 * torch.randn_like(identity)
    if combine == "min":
        warped = errors.min(1, keepdim=True).values
        return masked_mean(warped, (warped < identity.min(1, keepdim=True).values).float())
    return _mean([masked_mean(errors[:, i : i + 1], (errors[:, i : i + 1] < identity[:, i : i + 1]).float())
                  for i in range(errors.shape[1])])  # fmt: skip


def main_loss_without_lighting(
    reprojection: ReprojectionTerms,
    weights: LossWeights = LossWeights(),
    *,
    combine: Reprojection = "mean",
    auto_mask: bool = False,
) -> MainLossBreakdown:
    """The main loss with the lighting modules off: plain photometric loss plus smoothness.

    ``L_s = mean_f mean_pixels pe(Î_f^s, I_0) + w_d S(d_s / mean(d_s); color(0, s)) / 2^s`` and
    ``L = mean_s L_s`` (EndoDAC's combination, no occlusion mask). monodepth2's departures, behind options:
    ``combine="min"`` takes the per-pixel minimum over the sources instead of their mean (a pixel occluded in one
    source is explained by the other), and ``auto_mask`` leaves out the pixels where the unwarped source's error is
    lower than the warped one's (per source with the mean, against the minimum over sources with the minimum).

    Args:
        reprojection: target pyramid, disparities and depth/pose reconstructions (``sources`` with ``auto_mask``).
        weights: loss weights; only ``ssim_alpha`` and ``disparity_smoothness`` are used.
        combine: :data:`Reprojection`.
        auto_mask: monodepth2's auto-masking.

    Returns:
        :class:`MainLossBreakdown` with the transform terms ``None``.
    """
    per_scale, rep, ds = [], [], []
    for s in range(reprojection.num_scales):
        rep.append(_reprojection_term(reprojection, s, weights, combine, auto_mask))
        ds.append(weights.disparity_smoothness * _disparity_smoothness(reprojection, s))
        per_scale.append(rep[-1] + ds[-1])
    return MainLossBreakdown(
        total=_mean(per_scale), per_scale=tuple(per_scale), reprojection=_mean(rep), disparity_smoothness=_mean(ds)
    )


def position_loss(
    target_pyramid: Sequence[Tensor],
    lighting: Sequence[LightingTerms],
    weights: LossWeights = LossWeights(),
) -> PositionLossBreakdown:
    """The optical-flow ("position") loss L0 (trains only the optical-flow network).

    For each scale s, averaging over the source frames f:
    ``L0_s = <pe(W_f^s, sg(R_f^s))>_{M_f} + w_p S(F_f^s; color(0, s)) / 2^s`` and
    ``L0 = mean_s L0_s``. The flow smoothness uses the raw flow (no normalisation).

    Args:
        target_pyramid: color(0, s), (B, 3, H/2^s, W/2^s), one per scale.
        lighting: one :class:`LightingTerms` per source frame.
        weights: loss weights; ``ssim_alpha`` and ``position_smoothness`` are used.

    Returns:
        :class:`PositionLossBreakdown`.
    """
    pyramid = as_scale_tuple(target_pyramid, "target_pyramid")
    scales = len(pyramid)
    _check_lighting(lighting, scales, None)
    per_scale, reg, fs = [], [], []
    for s in range(scales):
        reg_f, fs_f = [], []
        for terms in lighting:
            mask = terms.occlusion_mask.detach()
            error = photometric_error(terms.registration[s], terms.refined[s].detach(), weights.ssim_alpha)
            reg_f.append(masked_mean(error, mask))
            fs_f.append(edge_aware_smoothness(terms.flow[s], pyramid[s]) / (2**s))
        reg.append(_mean(reg_f))
        fs.append(weights.position_smoothness * _mean(fs_f))
        per_scale.append(reg[-1] + fs[-1])
    return PositionLossBreakdown(
        total=_mean(per_scale), per_scale=tuple(per_scale), registration=_mean(reg), flow_smoothness=_mean(fs)
    )
