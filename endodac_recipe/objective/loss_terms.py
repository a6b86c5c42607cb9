"""The typed inputs and outputs of EndoDAC's composite losses (:mod:`endodac_recipe.objective.losses`).

Their own module so that the networks that build them (:mod:`endodac_recipe.models.lighting`) do not depend on
the losses. Shapes are checked when a value is built; a scale s has resolution (H / 2^s, W / 2^s).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from torch import Tensor

from endodac_recipe.objective.geometry import check_shape

__all__ = ["LightingTerms", "LossWeights", "MainLossBreakdown", "PositionLossBreakdown", "ReprojectionTerms"]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the composite losses; defaults are EndoDAC's (``options.py``)."""

    ssim_alpha: float = field(default=0.85, metadata={"help": "alpha of L_p (SSIM weight)."})
    disparity_smoothness: float = field(
        default=1e-3, metadata={"help": "lambda_disp of the edge-aware depth smoothness (AF uses 1e-4)."}
    )
    position_smoothness: float = field(default=1e-3, metadata={"help": "Weight of the flow smoothness in L0."})
    transform_constraint: float = field(
        default=0.01, metadata={"help": "Weight of |R - sg(W^0)| (refined target stays near the registration)."}
    )
    transform_smoothness: float = field(
        default=0.01, metadata={"help": "Weight of the appearance-flow smoothness S_b."}
    )

    def __post_init__(self) -> None:
        if not 0.0 <= self.ssim_alpha <= 1.0:
            raise ValueError(f"ssim_alpha must be in [0, 1], got {self.ssim_alpha}")
        for name in ("disparity_smoothness", "position_smoothness", "transform_constraint", "transform_smoothness"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def as_scale_tuple(items: Sequence[Tensor], name: str) -> tuple[Tensor, ...]:
    """``items`` (one tensor per scale) as a tuple; a bare tensor or an empty sequence is a TypeError."""
    if isinstance(items, Tensor) or not isinstance(items, Sequence) or len(items) == 0:
        raise TypeError(f"{name} must be a non-empty sequence of tensors, one per scale")
    return tuple(items)


@dataclass(frozen=True)
class LightingTerms:
    """What the lighting modules give the losses for one source frame f (AF-SfMLearner ``trainer_end_to_end.py``).

    Built by :func:`endodac_recipe.models.lighting.compute_lighting_terms_batched`, one per source frame. One entry
    per scale s.

    Attributes:
        registration: W_f^s, source f warped by the optical flow of scale s, (B, 3, H, W).
        appearance_flow: A_f^s upsampled to full resolution, (B, 3, H, W), in [-1, 1].
        refined: R_f^s = clamp(I_0 + A_f^s M_f, 0, 1), the brightness-corrected target, (B, 3, H, W).
        flow: F_f^s, the raw optical flow at its native resolution, (B, 2, H/2^s, W/2^s).
        occlusion_mask: M_f from the scale-0 reverse flow, detached, (B, 1, H, W).
    """

    registration: tuple[Tensor, ...]
    appearance_flow: tuple[Tensor, ...]
    refined: tuple[Tensor, ...]
    flow: tuple[Tensor, ...]
    occlusion_mask: Tensor

    def __post_init__(self) -> None:
        for name in ("registration", "appearance_flow", "refined", "flow"):
            object.__setattr__(self, name, as_scale_tuple(getattr(self, name), name))
        b, _, h, w = check_shape(self.occlusion_mask, "occlusion_mask", ("B", 1, "H", "W"))
        scales = len(self.registration)
        for name in ("appearance_flow", "refined", "flow"):
            if len(getattr(self, name)) != scales:
                raise ValueError(
                    f"LightingTerms.{name} has {len(getattr(self, name))} scales but registration has {scales}"
                )
        for s in range(scales):
            for name in ("registration", "appearance_flow", "refined"):
                check_shape(getattr(self, name)[s], f"{name}[{s}]", (b, 3, h, w))
            check_shape(self.flow[s], f"flow[{s}]", (b, 2, "h", "w"))

    @property
    def num_scales(self) -> int:
        return len(self.registration)


@dataclass(frozen=True)
class ReprojectionTerms:
    """Depth-network outputs and depth/pose reconstructions for the main loss.

    Attributes:
        target_pyramid: color(0, s), the un-augmented target at each scale, (B, 3, H/2^s, W/2^s).
        disparities: d_s, the sigmoid disparity at its native scale-s resolution, (B, 1, H/2^s, W/2^s).
        reprojected: one entry per source frame f, each one image per scale: Î_f^s, source f
            warped with the depth from d_s upsampled to full resolution, (B, 3, H, W), or (``--multiscale-loss
            downsampled``) source f downsampled to the scale and warped with d_s at its own resolution,
            (B, 3, H/2^s, W/2^s); every source at one scale alike.
        sources: the source frames unwarped, one (B, 3, H, W) per source frame (monodepth2's auto-masking compares
            with them); empty when not needed.
    """

    target_pyramid: tuple[Tensor, ...]
    disparities: tuple[Tensor, ...]
    reprojected: tuple[tuple[Tensor, ...], ...]
    sources: tuple[Tensor, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "target_pyramid", as_scale_tuple(self.target_pyramid, "target_pyramid"))
        object.__setattr__(self, "disparities", as_scale_tuple(self.disparities, "disparities"))
        if isinstance(self.reprojected, Tensor) or len(self.reprojected) == 0:
            raise TypeError("reprojected must be a non-empty sequence (one per source frame) of per-scale sequences")
        object.__setattr__(
            self, "reprojected", tuple(as_scale_tuple(r, f"reprojected[{i}]") for i, r in enumerate(self.reprojected))
        )
        scales = len(self.target_pyramid)
        if len(self.disparities) != scales:
            raise ValueError(f"disparities has {len(self.disparities)} scales but target_pyramid has {scales}")
        b, _, h, w = check_shape(self.target_pyramid[0], "target_pyramid[0]", ("B", 3, "H", "W"))
        for s in range(scales):
            _, _, h_s, w_s = check_shape(self.target_pyramid[s], f"target_pyramid[{s}]", (b, 3, "h", "w"))
            check_shape(self.disparities[s], f"disparities[{s}]", (b, 1, h_s, w_s))
        for i, per_scale in enumerate(self.reprojected):
            if len(per_scale) != scales:
                raise ValueError(f"reprojected[{i}] has {len(per_scale)} scales but target_pyramid has {scales}")
            for s, image in enumerate(per_scale):
                _, _, h_i, w_i = check_shape(image, f"reprojected[{i}][{s}]", (b, 3, "h", "w"))
                allowed = {(h, w), tuple(self.target_pyramid[s].shape[-2:])}
                if (h_i, w_i) not in allowed or (h_i, w_i) != tuple(self.reprojected[0][s].shape[-2:]):
                    raise ValueError(
                        f"reprojected[{i}][{s}] is {h_i}x{w_i}: a reconstruction is at the frame's resolution "
                        f"{h}x{w} or at its scale's {tuple(self.target_pyramid[s].shape[-2:])}, every source alike"
                    )
        object.__setattr__(self, "sources", tuple(self.sources))
        if self.sources and len(self.sources) != len(self.reprojected):
            raise ValueError(f"{len(self.sources)} sources for {len(self.reprojected)} reprojected source frames")
        for i, image in enumerate(self.sources):
            check_shape(image, f"sources[{i}]", (b, 3, h, w))

    @property
    def num_scales(self) -> int:
        return len(self.target_pyramid)

    @property
    def num_sources(self) -> int:
        return len(self.reprojected)


@dataclass(frozen=True)
class MainLossBreakdown:
    """The main loss L and its terms.

    Every term is its *weighted* contribution averaged over scales, so
    ``total = reprojection + disparity_smoothness + transform_constraint + transform_smoothness``
    (the transform terms are ``None`` when the lighting modules are off).
    """

    total: Tensor
    per_scale: tuple[Tensor, ...]
    reprojection: Tensor
    disparity_smoothness: Tensor
    transform_constraint: Tensor | None = None
    transform_smoothness: Tensor | None = None

    def scalars(self, prefix: str = "loss") -> dict[str, float]:
        """Detached floats for logging, e.g. ``{"loss/total": ..., "loss/scale_0": ...}``."""
        out = {f"{prefix}/total": float(self.total.detach())}
        out.update({f"{prefix}/scale_{s}": float(v.detach()) for s, v in enumerate(self.per_scale)})
        for name in ("reprojection", "disparity_smoothness", "transform_constraint", "transform_smoothness"):
            value = getattr(self, name)
            if value is not None:
                out[f"{prefix}/{name}"] = float(value.detach())
        return out


@dataclass(frozen=True)
class PositionLossBreakdown:
    """The optical-flow loss L0 and its weighted terms (``total = registration + flow_smoothness``)."""

    total: Tensor
    per_scale: tuple[Tensor, ...]
    registration: Tensor
    flow_smoothness: Tensor

    def scalars(self, prefix: str = "loss_position") -> dict[str, float]:
        """Detached floats for logging."""
        out = {f"{prefix}/total": float(self.total.detach())}
        out.update({f"{prefix}/scale_{s}": float(v.detach()) for s, v in enumerate(self.per_scale)})
        out[f"{prefix}/registration"] = float(self.registration.detach())
        out[f"{prefix}/flow_smoothness"] = float(self.flow_smoothness.detach())
        return out
