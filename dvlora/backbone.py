"""Backbone discovery: where the transformer blocks, prefix tokens and patch grid of a ViT are.

One small, explicit function per family, tried in order:

* timm ``VisionTransformer`` (DINOv2 variants and register tokens included): ``blocks``,
  ``num_prefix_tokens``, ``patch_embed.proj``;
* timm ``Eva`` (DINOv3 with its register tokens, EVA-02, the RoPE ViTs ``vit_*_rope_*``): the same
  attributes as ``VisionTransformer``; the rotary embedding is passed to each block and never
  touches the token sequence;
* the facebookresearch DINOv2 layout (``DinoVisionTransformer`` as vendored by Depth Anything):
  ``blocks`` (plain or chunked), ``1 + num_register_tokens`` prefix tokens, ``patch_embed.proj``;
* transformers ``Dinov2Model`` / ``Dinov2Backbone`` / ``Dinov2WithRegisters*``: ``encoder.layer``,
  ``1 + config.num_register_tokens`` prefix tokens, ``embeddings.patch_embeddings.projection``;
* transformers ``DINOv3ViTModel`` / ``DINOv3ViTBackbone``: ``model.layer``, ``1 + config.num_register_tokens``
  prefix tokens, ``embeddings.patch_embeddings`` (a bare ``nn.Conv2d``).

The backbone may sit anywhere inside the model (e.g. ``DepthNet.backbone``); the first match in
``named_modules`` order wins.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from torch import nn

Family = Literal["timm", "timm_eva", "dinov2", "hf", "hf_dinov3"]


@dataclass(frozen=True)
class ViTBackbone:
    """A plain ViT token sequence found inside a model.

    Attributes:
        family: which layout matched.
        path: module path of the backbone inside the searched model ("" for the model itself).
        module: the backbone module.
        block_paths: module path (from the searched model) of every transformer block, in order.
        blocks: the transformer blocks, in order.
        num_prefix_tokens: class + register tokens that precede the patch tokens.
        patch_conv: the convolution that turns the image into the patch grid; its output is
            (B, D, H/p, W/p), from which the token grid is read at forward time.
        embed_dim: token width D.
        block_container: the name of the module holding the blocks ("blocks" or "layer"), which PEFT's
            ``layers_pattern`` uses to read block indices from module names.
        patch_size: (height, width) of a patch in pixels.
        image_check: the module that receives the images and refuses a size that is not a multiple of
            the patch size (timm's and DINOv2's ``patch_embed``), or None where the backbone crops instead.
    """

    family: Family
    path: str
    module: nn.Module
    block_paths: tuple[str, ...]
    blocks: tuple[nn.Module, ...]
    num_prefix_tokens: int
    patch_conv: nn.Conv2d
    embed_dim: int
    block_container: str
    patch_size: tuple[int, int] = (1, 1)
    image_check: nn.Module | None = None

    @property
    def num_blocks(self) -> int:
        return len(self.blocks)

    def mlp_linear_names(self) -> list[str]:
        """Paths of the ``nn.Linear`` layers of every block's MLP.

        fc1 and fc2 for standard ViTs; fc1_g, fc1_x and fc2 for timm's SwiGLU (EVA-02, the larger
        DINOv3); up_proj and down_proj (and gate_proj when gated) for transformers' DINOv3.
        """
        names: list[str] = []
        for block_path, block in zip(self.block_paths, self.blocks):
            mlp = getattr(block, "mlp", None)
            if mlp is None:
                continue
            for child_name, child in mlp.named_children():
                if isinstance(child, nn.Linear) or isinstance(getattr(child, "base_layer", None), nn.Linear):
                    names.append(f"{block_path}.mlp.{child_name}")
        return names


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _unwrap(module: nn.Module) -> nn.Module:
    # A PEFT tuner layer keeps the original module as `base_layer`.
    while hasattr(module, "base_layer"):
        module = module.base_layer
    return module


def _pair(value: object) -> tuple[int, int]:
    if isinstance(value, (tuple, list)):
        return int(value[0]), int(value[-1])
    return int(value), int(value)  # type: ignore[call-overload]


def _timm_layout(path: str, module: nn.Module, family: Family) -> ViTBackbone | None:
    conv = _unwrap(module.patch_embed.proj)
    if not isinstance(conv, nn.Conv2d):
        return None
    # timm's PatchEmbed asserts a multiple of the patch size only when it neither pads (dynamic_img_pad) nor
    # insists on its one img_size (strict_img_size, which it checks itself and then floors).
    embed = module.patch_embed
    checks = not getattr(embed, "dynamic_img_pad", False) and not getattr(embed, "strict_img_size", False)
    return _numbered_blocks(
        family,
        path,
        module,
        "blocks",
        int(module.num_prefix_tokens),
        conv,
        int(module.embed_dim),
        _pair(module.patch_embed.patch_size),
        image_check=embed if checks else None,
    )


def _as_timm(path: str, module: nn.Module) -> ViTBackbone | None:
    try:
        from timm.models.vision_transformer import VisionTransformer
    except ImportError:  # timm is a dependency, but discovery must not need it for other families
        return None
    if not isinstance(module, VisionTransformer):
        return None
    return _timm_layout(path, module, "timm")


def _as_timm_eva(path: str, module: nn.Module) -> ViTBackbone | None:
    try:
        from timm.models.eva import Eva
    except ImportError:
        return None
    if not isinstance(module, Eva):
        return None
    return _timm_layout(path, module, "timm_eva")


def _as_dinov2(path: str, module: nn.Module) -> ViTBackbone | None:
    required = ("blocks", "patch_embed", "cls_token", "num_register_tokens", "patch_size", "embed_dim")
    if not all(hasattr(module, name) for name in required):
        return None
    conv = _unwrap(getattr(module.patch_embed, "proj", None)) if hasattr(module.patch_embed, "proj") else None
    if not isinstance(conv, nn.Conv2d) or not isinstance(module.blocks, nn.ModuleList):
        return None
    block_paths: list[str] = []
    blocks: list[nn.Module] = []
    for i, item in enumerate(module.blocks):
        if isinstance(item, nn.ModuleList):  # block_chunks > 0: chunks padded with Identity
            for j, sub in enumerate(item):
                if not isinstance(sub, nn.Identity):
                    block_paths.append(_join(path, f"blocks.{i}.{j}"))
                    blocks.append(sub)
        else:
            block_paths.append(_join(path, f"blocks.{i}"))
            blocks.append(item)
    return ViTBackbone(
        family="dinov2",
        path=path,
        module=module,
        block_paths=tuple(block_paths),
        blocks=tuple(blocks),
        num_prefix_tokens=1 + int(module.num_register_tokens),
        patch_conv=conv,
        embed_dim=int(module.embed_dim),
        block_container="blocks",
        patch_size=_pair(module.patch_size),
        image_check=module.patch_embed,
    )


_HF_CLASS_NAMES = ("Dinov2Model", "Dinov2Backbone", "Dinov2WithRegistersModel", "Dinov2WithRegistersBackbone")


def _as_hf(path: str, module: nn.Module) -> ViTBackbone | None:
    if type(module).__name__ not in _HF_CLASS_NAMES:
        return None
    conv = _unwrap(module.embeddings.patch_embeddings.projection)
    return _hf_backbone("hf", path, module, conv, "encoder")


_HF_DINOV3_CLASS_NAMES = ("DINOv3ViTModel", "DINOv3ViTBackbone")


def _as_hf_dinov3(path: str, module: nn.Module) -> ViTBackbone | None:
    if type(module).__name__ not in _HF_DINOV3_CLASS_NAMES:
        return None
    conv = _unwrap(module.embeddings.patch_embeddings)
    if not isinstance(conv, nn.Conv2d):
        return None
    return _hf_backbone("hf_dinov3", path, module, conv, "model")


def _hf_backbone(family: str, path: str, module: nn.Module, conv: nn.Conv2d, container: str) -> ViTBackbone:
    """A transformers ViT whose blocks are ``<container>.layer.<i>`` (Dinov2: ``encoder``, DINOv3: ``model``)."""
    config = module.config
    prefix_tokens = 1 + int(getattr(config, "num_register_tokens", 0) or 0)
    return _numbered_blocks(
        family,
        path,
        module,
        f"{container}.layer",
        prefix_tokens,
        conv,
        int(config.hidden_size),
        _pair(config.patch_size),
    )


def _numbered_blocks(
    family: Family,
    path: str,
    module: nn.Module,
    container: str,
    prefix_tokens: int,
    conv: nn.Conv2d,
    embed_dim: int,
    patch_size: tuple[int, int],
    image_check: nn.Module | None = None,
) -> ViTBackbone:
    """The backbone whose blocks are the module list at ``container`` (``blocks``, ``encoder.layer``),
    numbered ``<container>.<i>``; PEFT's ``layers_pattern`` is the container's last name."""
    blocks = tuple(module.get_submodule(container))
    return ViTBackbone(
        family=family,
        path=path,
        module=module,
        block_paths=tuple(_join(path, f"{container}.{i}") for i in range(len(blocks))),
        blocks=blocks,
        num_prefix_tokens=prefix_tokens,
        patch_conv=conv,
        embed_dim=embed_dim,
        block_container=container.rsplit(".", 1)[-1],
        patch_size=patch_size,
        image_check=image_check,
    )


_FAMILIES: tuple[Callable[[str, nn.Module], ViTBackbone | None], ...] = (
    _as_timm,
    _as_timm_eva,
    _as_hf,
    _as_hf_dinov3,
    _as_dinov2,
)


def find_vit_backbone(model: nn.Module) -> ViTBackbone | None:
    """Return the first plain ViT found in ``model`` (the model itself included), or None."""
    for path, module in model.named_modules():
        for family in _FAMILIES:
            found = family(path, module)
            if found is not None:
                return found
    return None


def require_vit_backbone(model: nn.Module, purpose: str) -> ViTBackbone:
    """Like :func:`find_vit_backbone`, but raise a clear error when the model holds no ViT.

    Args:
        purpose: what needs the ViT, for the message (e.g. "ConvNeck").
    """
    found = find_vit_backbone(model)
    if found is None:
        raise ValueError(
            f"{purpose} needs a plain ViT token sequence (a timm VisionTransformer or Eva, a facebookresearch DINOv2 "
            "model, a transformers Dinov2Model or DINOv3ViTModel), but none was found in "
            f"{type(model).__name__}. Models without a "
            "token grid (CNNs, Swin, ...) cannot take ConvNeck blocks: set DVLoraConfig(conv_neck_layers=[]) to turn "
            "ConvNeck off, and name the linear layers to adapt with target_modules=[...]."
        )
    return found
