"""DepthNet: Depth Anything (a DINOv2 ViT and a DPT decoder) with EndoDAC's multi-scale disparity decoders.

The ViT is timm's ``vit_{small,base,large}_patch14_dinov2``, with the positional embedding
resampled the way DINOv2 itself does it (bicubic, scale factor ``(g + 0.1) / 37``, no antialias,
in float32) instead of timm's default (explicit size, antialias on). Only that formula reproduces
the released Depth Anything features at inputs other than 518 x 518.

Input convention: images are RGB in [0, 1], (B, 3, H, W). The model applies the ImageNet
normalisation itself (mean 0.485, 0.456, 0.406; std 0.229, 0.224, 0.225), as the official Depth
Anything pre-processing does. Like the EndoDAC reference, frames at the data resolution (e.g.
256 x 320) are resized inside to the ViT size (default 224 x 280, bilinear, ``align_corners=True``)
and the outputs come back at the input resolution.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import timm
import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer
from torch import nn

from endodac_recipe.models.dpt import DPTHead, FusionPaths

Version = Literal["v1", "v2"]
Mode = Literal["multiscale", "zero_shot"]

PATCH_SIZE = 14
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# DINOv2's historical kludge against floating-point error in the scale factor (dinov2 issue #8);
# the released Depth Anything backbones were trained with it.
DINOV2_INTERPOLATE_OFFSET = 0.1


@dataclass(frozen=True)
class EncoderSpec:
    """Shapes of one DINOv2 + DPT size.

    Attributes:
        name: "vits", "vitb", "vitl", or any label for a custom (e.g. tiny test) size.
        embed_dim: token width D.
        depth: number of ViT blocks L.
        num_heads: attention heads (D / 64 in every released size).
        features: DPT fusion width F.
        out_channels: DPT reassemble widths C0..C3.
        timm_name: timm architecture the ViT is built from; D, L and heads override its defaults.
    """

    name: str
    embed_dim: int
    depth: int
    num_heads: int
    features: int
    out_channels: tuple[int, int, int, int]
    timm_name: str = "vit_small_patch14_dinov2"

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.depth < 4:
            raise ValueError(f"the DPT head taps 4 blocks, so depth must be >= 4, got {self.depth}")
        if len(self.out_channels) != 4:
            raise ValueError(f"out_channels needs 4 widths, got {self.out_channels}")


ENCODERS: dict[str, EncoderSpec] = {
    "vits": EncoderSpec("vits", 384, 12, 6, 64, (48, 96, 192, 384), "vit_small_patch14_dinov2"),
    "vitb": EncoderSpec("vitb", 768, 12, 12, 128, (96, 192, 384, 768), "vit_base_patch14_dinov2"),
    "vitl": EncoderSpec("vitl", 1024, 24, 16, 256, (256, 512, 1024, 1024), "vit_large_patch14_dinov2"),
}

# Depth Anything V2 taps fixed blocks per depth (V2 dpt.py); V1 takes the last four.
_V2_LAYERS: dict[int, tuple[int, ...]] = {12: (2, 5, 8, 11), 24: (4, 11, 17, 23)}


def default_layer_indices(depth: int, version: Version) -> tuple[int, int, int, int]:
    """0-based ViT blocks that feed the DPT head.

    v1: the last four blocks (``get_intermediate_layers(x, 4)``); v2: 2, 5, 8, 11 for 12 blocks
    and 4, 11, 17, 23 for 24 blocks.
    """
    if version == "v1":
        return tuple(range(depth - 4, depth))  # type: ignore[return-value]
    if version == "v2":
        if depth not in _V2_LAYERS:
            raise ValueError(
                f"Depth Anything v2 defines its taps only for 12 or 24 blocks, not {depth}: pass layer_indices"
            )
        return _V2_LAYERS[depth]  # type: ignore[return-value]
    raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")


@dataclass(frozen=True)
class DepthNetConfig:
    """Configuration of :class:`DepthNet`.

    Attributes:
        encoder: "vits", "vitb", "vitl", or an :class:`EncoderSpec` for another size.
        version: Depth Anything "v1" or "v2"; chooses the tapped blocks unless ``layer_indices`` is set.
        layer_indices: four 0-based block indices that feed the DPT head (overrides ``version``).
        vit_size: (H, W) the ViT runs at, multiples of 14; inputs of another size are resized to it.
            None runs the ViT at the input's own size.
        resize_to_patch_multiple: with ``vit_size=None``, resize an input whose size is not a multiple
            of 14 to the nearest multiple instead of raising.
        imagenet_normalize: apply the ImageNet mean/std inside the model (the released models expect
            it). False reproduces the EndoDAC reference code, which feeds [0, 1] pixels unnormalised.
    """

    encoder: str | EncoderSpec = "vitb"
    version: Version = "v1"
    layer_indices: tuple[int, int, int, int] | None = None
    vit_size: tuple[int, int] | None = (224, 280)
    resize_to_patch_multiple: bool = False
    imagenet_normalize: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.encoder, str) and self.encoder not in ENCODERS:
            raise ValueError(
                f"unknown encoder {self.encoder!r}; choose one of {sorted(ENCODERS)} or pass an EncoderSpec"
            )
        if self.version not in ("v1", "v2"):
            raise ValueError(f"version must be 'v1' or 'v2', got {self.version!r}")
        if self.layer_indices is not None:
            idx = tuple(int(i) for i in self.layer_indices)
            depth = self.spec.depth
            if len(idx) != 4 or any(not 0 <= i < depth for i in idx) or list(idx) != sorted(set(idx)):
                raise ValueError(
                    f"layer_indices must be 4 increasing block indices in [0, {depth}), got {self.layer_indices}"
                )
            object.__setattr__(self, "layer_indices", idx)
        if self.vit_size is not None:
            h, w = (int(v) for v in self.vit_size)
            if h <= 0 or w <= 0 or h % PATCH_SIZE or w % PATCH_SIZE:
                raise ValueError(
                    f"vit_size {tuple(self.vit_size)} must be positive multiples of {PATCH_SIZE}, "
                    f"e.g. (224, 280) as in EndoDAC or (518, 518) as in Depth Anything"
                )
            object.__setattr__(self, "vit_size", (h, w))

    @property
    def spec(self) -> EncoderSpec:
        """The resolved encoder shapes."""
        return ENCODERS[self.encoder] if isinstance(self.encoder, str) else self.encoder

    @property
    def taps(self) -> tuple[int, int, int, int]:
        """The four blocks feeding the DPT head."""
        if self.layer_indices is not None:
            return self.layer_indices
        return default_layer_indices(self.spec.depth, self.version)


@dataclass
class MultiScaleOutput:
    """EndoDAC output: the disparity at scale s is (B, 1, H // 2**s, W // 2**s) in (0, 1), for input (H, W).

    ``disparities[i]`` is scale ``scales[i]``; with the default (all four scales) that is
    ``disparities[s]`` for s = 0..3. The disparity is the sigmoid output of decoder s (unitless);
    the training recipe maps it to depth.
    """

    disparities: list[torch.Tensor]
    scales: tuple[int, ...] = (0, 1, 2, 3)

    def at(self, scale: int) -> torch.Tensor:
        """The disparity at ``scale``; raises if it was not computed."""
        if scale not in self.scales:
            raise KeyError(f"scale {scale} was not computed (scales={self.scales})")
        return self.disparities[self.scales.index(scale)]


@dataclass
class ZeroShotOutput:
    """Depth Anything's released head: ``depth`` (B, H, W) at the input resolution.

    It is the model's relative (affine-invariant) inverse depth, >= 0 and unitless, so evaluation
    must align it (median or least-squares scaling) before comparing with millimetres.
    """

    depth: torch.Tensor


@dataclass
class BackboneFeatures:
    """Tapped ViT features: ``tokens`` are four (B, gh * gw, D) tensors after the final LayerNorm, cls removed."""

    tokens: list[torch.Tensor]
    grid: tuple[int, int]
    input_size: tuple[int, int]


def dinov2_interpolate_pos_embed(
    pos_embed: torch.Tensor, grid: tuple[int, int], offset: float = DINOV2_INTERPOLATE_OFFSET
) -> torch.Tensor:
    """Resample a DINOv2 positional embedding to a patch grid, exactly as DINOv2 does.

    ``pos_embed`` (1, 1 + M*M, D) with the class slot first -> (1, 1 + gh*gw, D). The patch part is
    resampled bicubically with ``scale_factor=((gh + offset) / M, (gw + offset) / M)`` and
    ``antialias=False``, in float32; a square grid of the stored size is returned unchanged.
    """
    n = pos_embed.shape[1] - 1
    gh, gw = grid
    if n == gh * gw and gh == gw:
        return pos_embed
    m = math.isqrt(n)
    if m * m != n:
        raise ValueError(f"pos_embed holds {n} patch positions, not a square grid")
    dim = pos_embed.shape[-1]
    patch = pos_embed[:, 1:].float().reshape(1, m, m, dim).permute(0, 3, 1, 2)
    # scale_factor (not size) is what DINOv2 passes; the two give different sampling positions.
    patch = F.interpolate(patch, scale_factor=((gh + offset) / m, (gw + offset) / m), mode="bicubic", antialias=False)
    if tuple(patch.shape[-2:]) != (gh, gw):
        raise RuntimeError(f"pos-embed resampling gave {tuple(patch.shape[-2:])}, expected {(gh, gw)}")
    patch = patch.permute(0, 2, 3, 1).reshape(1, gh * gw, dim).to(pos_embed.dtype)
    return torch.cat([pos_embed[:, :1], patch], dim=1)


class DinoV2VisionTransformer(VisionTransformer):
    """timm's ViT with DINOv2's own positional-embedding interpolation (see :func:`dinov2_interpolate_pos_embed`).

    Built with ``dynamic_img_size=True``, so the patch embedding hands (B, gh, gw, D) to ``_pos_embed``.
    Everything else, parameters and state-dict keys included, is timm's.
    """

    def _pos_embed(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4:
            raise RuntimeError("DinoV2VisionTransformer needs dynamic_img_size=True (NHWC patch tokens)")
        b, gh, gw, d = x.shape
        pos = dinov2_interpolate_pos_embed(self.pos_embed, (gh, gw))
        x = torch.cat([self.cls_token.expand(b, -1, -1), x.reshape(b, gh * gw, d)], dim=1)
        return self.pos_drop(x + pos)


def build_dinov2_vit(spec: EncoderSpec) -> DinoV2VisionTransformer:
    """A randomly initialised DINOv2 ViT/14 (518-pixel, 37 x 37 + 1 positions, no registers) from timm.

    The architecture comes from timm's registry (``pretrained=False``: nothing is downloaded); the
    instance's class is then switched to :class:`DinoV2VisionTransformer`, a subclass that adds no
    state, so only ``_pos_embed`` changes.
    """
    vit = timm.create_model(
        spec.timm_name,
        pretrained=False,
        dynamic_img_size=True,
        use_naflex=False,
        embed_dim=spec.embed_dim,
        depth=spec.depth,
        num_heads=spec.num_heads,
    )
    if type(vit) is not VisionTransformer or vit.num_prefix_tokens != 1 or vit.patch_embed.patch_size != (14, 14):
        raise RuntimeError(f"timm's {spec.timm_name} is not a plain DINOv2 ViT/14 with one class token")
    vit.__class__ = DinoV2VisionTransformer
    return vit  # type: ignore[return-value]


class DepthNet(nn.Module):
    """Depth Anything v1/v2 with EndoDAC's four multi-scale disparity decoders.

    Submodules keep the official names: ``pretrained`` (the DINOv2 ViT, timm layout) and
    ``depth_head`` (:class:`~endodac_recipe.models.dpt.DPTHead`), so an official checkpoint maps key for
    key (only the unused ``pretrained.mask_token`` is dropped). The decoders are
    ``depth_head.conv_depth_1..4`` and are new.

    Construct with random weights via ``DepthNet(DepthNetConfig(...))`` or :func:`build_depth_net`;
    load released weights with :func:`endodac_recipe.models.load_depth_anything`.
    """

    def __init__(self, config: DepthNetConfig | None = None, **overrides: object) -> None:
        super().__init__()
        config = config or DepthNetConfig()
        if overrides:
            config = replace(config, **overrides)
        self.config = config
        spec = config.spec
        self.pretrained = build_dinov2_vit(spec)
        self.depth_head = DPTHead(spec.embed_dim, spec.features, spec.out_channels, patch_size=PATCH_SIZE)
        # Not persistent: constants, not weights, so checkpoints stay in the official layout.
        self.register_buffer("pixel_mean", torch.empty(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.empty(1, 3, 1, 1), persistent=False)
        self.reset_constants()

    def reset_constants(self) -> None:
        """(Re)fill the non-persistent ImageNet mean/std buffers (needed after ``to_empty``)."""
        with torch.no_grad():
            self.pixel_mean.copy_(torch.tensor(IMAGENET_MEAN, device=self.pixel_mean.device).view(1, 3, 1, 1))
            self.pixel_std.copy_(torch.tensor(IMAGENET_STD, device=self.pixel_std.device).view(1, 3, 1, 1))

    @property
    def layer_indices(self) -> tuple[int, int, int, int]:
        """The four 0-based ViT blocks feeding the DPT head."""
        return self.config.taps

    def vit_input_size(self, input_size: tuple[int, int]) -> tuple[int, int]:
        """(H, W) the ViT runs at for an input of ``input_size``; raises for a bad size without a resize option."""
        if self.config.vit_size is not None:
            return self.config.vit_size
        h, w = input_size
        if h % PATCH_SIZE == 0 and w % PATCH_SIZE == 0:
            return h, w
        if self.config.resize_to_patch_multiple:
            return (
                max(PATCH_SIZE, round(h / PATCH_SIZE) * PATCH_SIZE),
                max(PATCH_SIZE, round(w / PATCH_SIZE) * PATCH_SIZE),
            )
        raise ValueError(
            f"input size {h}x{w} is not a multiple of the ViT patch size {PATCH_SIZE}: resize it "
            f"(e.g. to {math.ceil(h / PATCH_SIZE) * PATCH_SIZE}x{math.ceil(w / PATCH_SIZE) * PATCH_SIZE}), "
            "or configure vit_size=(H, W) or resize_to_patch_multiple=True"
        )

    def _prepare(self, images: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        """Check, resize and normalise (B, 3, H, W) [0, 1] images; returns the ViT input and (H, W)."""
        if not isinstance(images, torch.Tensor):
            raise TypeError(f"DepthNet expects a (B, 3, H, W) tensor, got {type(images).__name__}")
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(
                f"DepthNet expects RGB images (B, 3, H, W) in [0, 1], got shape {tuple(images.shape)}; "
                "add a batch dimension with x[None] or convert grey/RGBA frames to 3 channels"
            )
        if not images.is_floating_point():
            raise TypeError(f"DepthNet expects float images in [0, 1], got {images.dtype}; divide uint8 frames by 255")
        size = (int(images.shape[2]), int(images.shape[3]))
        vit_size = self.vit_input_size(size)
        x = images
        if vit_size != size:
            x = F.interpolate(x, size=vit_size, mode="bilinear", align_corners=True)
        if self.config.imagenet_normalize:
            x = (x - self.pixel_mean.to(x.dtype)) / self.pixel_std.to(x.dtype)
        return x, size

    def forward_features(self, images: torch.Tensor) -> BackboneFeatures:
        """The tapped, LayerNorm-ed ViT patch tokens for (B, 3, H, W) images in [0, 1]."""
        x, size = self._prepare(images)
        grid = (x.shape[2] // PATCH_SIZE, x.shape[3] // PATCH_SIZE)
        tokens = self.pretrained.forward_intermediates(
            x, indices=list(self.layer_indices), norm=True, output_fmt="NLC", intermediates_only=True
        )
        return BackboneFeatures(tokens=list(tokens), grid=grid, input_size=size)

    def fusion_paths(self, images: torch.Tensor) -> tuple[FusionPaths, BackboneFeatures]:
        """The DPT fusion outputs (finest path1 at 8x the patch grid) and the features they came from."""
        feats = self.forward_features(images)
        return self.depth_head.fuse(feats.tokens, feats.grid), feats

    def forward(
        self, images: torch.Tensor, mode: Mode = "multiscale", scales: Sequence[int] = (0, 1, 2, 3)
    ) -> MultiScaleOutput | ZeroShotOutput:
        """Predict disparity or relative depth.

        Args:
            images: (B, 3, H, W) RGB in [0, 1].
            mode: "multiscale" -> :class:`MultiScaleOutput` (the EndoDAC decoders, scale 0 first,
                scale s at (H // 2**s, W // 2**s)); "zero_shot" -> :class:`ZeroShotOutput` (Depth
                Anything's own head, (B, H, W)).
            scales: with "multiscale", the decoders to run. Training needs all four; inference
                only needs ``(0,)``, which skips three decoders.
        """
        if mode not in ("multiscale", "zero_shot"):
            raise ValueError(f"mode must be 'multiscale' or 'zero_shot', got {mode!r}")
        scales = tuple(int(s) for s in scales)
        if not scales or len(set(scales)) != len(scales) or any(not 0 <= s <= 3 for s in scales):
            raise ValueError(f"scales must be distinct values among 0, 1, 2, 3, got {scales}")
        paths, feats = self.fusion_paths(images)
        h, w = feats.input_size
        if mode == "zero_shot":
            depth = self.depth_head.zero_shot(paths, feats.grid)
            if tuple(depth.shape[-2:]) != (h, w):
                # Back to the caller's frame, like Depth Anything v2's infer_image.
                depth = F.interpolate(depth[:, None], size=(h, w), mode="bilinear", align_corners=True)[:, 0]
            return ZeroShotOutput(depth=depth)
        disparities = []
        for s, disp in zip(scales, self.depth_head.multiscale(paths, scales)):
            target = (h // 2**s, w // 2**s)
            if tuple(disp.shape[-2:]) != target:
                # A convex resampling, so the disparity stays in (0, 1).
                disp = F.interpolate(disp, size=target, mode="bilinear", align_corners=False)
            disparities.append(disp)
        return MultiScaleOutput(disparities=disparities, scales=scales)


def build_depth_net(
    encoder: str | EncoderSpec = "vitb",
    version: Version = "v1",
    **config: object,
) -> DepthNet:
    """A :class:`DepthNet` with random weights (timm's DINOv2 init for the ViT, PyTorch defaults elsewhere).

    For training from scratch and for tests; ``config`` takes the other :class:`DepthNetConfig` fields.
    """
    return DepthNet(DepthNetConfig(encoder=encoder, version=version, **config))  # type: ignore[arg-type]
