"""ConvNeck blocks (paper Fig. 2b): a zero-initialised residual bottleneck conv block on the patch grid.

After a chosen transformer block, the patch tokens (B, N, D) are reshaped to their (B, D, H/p, W/p)
grid, passed through ``1×1 conv → LN → GELU → k×k conv → LN → GELU → 1×1 conv → LN`` (the last
LayerNorm's weight and bias start at zero, so the block starts as the identity), and the result is
added to the patch tokens. Class and register tokens pass unchanged.

Wiring: the block's output is changed by a forward hook, so the backbone's own code (timm's
``forward_intermediates``, HF's encoder loop, DINOv2's ``get_intermediate_layers``) runs unmodified
and the base model's parameter names stay as they are. The patch grid is read at forward time from
the output of the patch-embedding convolution (another forward hook), so the same model runs at any
input size, including timm's ``dynamic_img_size``.

Why hooks and not a module wrapping the block: PEFT skips every module below an existing tuner layer
when it injects a further adapter, so a wrapper around a block would hide that block's MLP linears
from a second adapter.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Sequence
from typing import Any

import torch
from timm.layers import LayerNorm2d
from torch import nn

from .backbone import ViTBackbone, require_vit_backbone
from .config import default_conv_neck_layers
from .layer import DVLoraTunerLayer

#: Attribute name of the ConvNeck holder on a transformer block. It must not contain the method prefix:
#: PEFT's ``delete_adapter`` skips modules whose path contains the prefix.
NECK_ATTR = "conv_neck"
#: Per-adapter container of ConvNeck modules inside a holder (carries the method prefix).
NECK_DICT = "dvlora_neck"
_GRID_ATTR = "_dvlora_token_grid"


class ConvNeck(nn.Module):
    """The residual branch of a ConvNeck block: (B, D, h, w) → (B, D, h, w).

    ``1×1 conv (D→b, no bias) → LayerNorm → GELU → k×k conv (b→b, padding k//2, no bias) → LayerNorm →
    GELU → 1×1 conv (b→D, no bias) → LayerNorm`` with channels-first LayerNorms (eps 1e-6). Convs use
    MSRA initialisation (Kaiming-normal, fan-out, ReLU gain); the last LayerNorm starts at weight 0,
    bias 0, so the branch outputs exactly zero at initialisation.
    """

    def __init__(self, dim: int, bottleneck: int, kernel_size: int = 3, eps: float = 1e-6) -> None:
        super().__init__()
        if bottleneck <= 0:
            raise ValueError(f"ConvNeck bottleneck width must be positive, got {bottleneck} for dim {dim}")
        self.dim = dim
        self.bottleneck = bottleneck
        self.conv1 = nn.Conv2d(dim, bottleneck, 1, bias=False)
        self.norm1 = LayerNorm2d(bottleneck, eps=eps)
        self.act1 = nn.GELU()
        self.conv2 = nn.Conv2d(bottleneck, bottleneck, kernel_size, padding=kernel_size // 2, bias=False)
        self.norm2 = LayerNorm2d(bottleneck, eps=eps)
        self.act2 = nn.GELU()
        self.conv3 = nn.Conv2d(bottleneck, dim, 1, bias=False)
        self.norm3 = LayerNorm2d(dim, eps=eps)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for conv in (self.conv1, self.conv2, self.conv3):
            nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        for norm in (self.norm1, self.norm2):
            nn.init.ones_(norm.weight)
            nn.init.zeros_(norm.bias)
        nn.init.zeros_(self.norm3.weight)
        nn.init.zeros_(self.norm3.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.act1(self.norm1(self.conv1(x)))
        x = self.act2(self.norm2(self.conv2(x)))
        return self.norm3(self.conv3(x))


def bottleneck_width(dim: int, ratio: float) -> int:
    """Bottleneck channels for embedding width ``dim``: ``max(1, round(dim * ratio))`` (768 · 1/8 = 96)."""
    return max(1, int(round(dim * ratio)))


class TokenGrid:
    """The (rows, cols) patch grid of the last image that entered a backbone's patch embedding."""

    def __init__(self) -> None:
        self.hw: tuple[int, int] | None = None


def _record_grid(grid: TokenGrid, module: nn.Module, args: Any, output: torch.Tensor) -> None:
    grid.hw = (int(output.shape[-2]), int(output.shape[-1]))


def ensure_grid_tracker(patch_conv: nn.Module) -> TokenGrid:
    """Attach (once) a hook to the patch-embedding conv that records the token grid; return the tracker."""
    grid = getattr(patch_conv, _GRID_ATTR, None)
    if grid is None:
        grid = TokenGrid()
        setattr(patch_conv, _GRID_ATTR, grid)
        patch_conv.register_forward_hook(functools.partial(_record_grid, grid))
    return grid


def remove_grid_tracker(patch_conv: nn.Module) -> None:
    """Remove the grid hook and tracker from a patch-embedding conv (when no ConvNeck is left)."""
    grid = getattr(patch_conv, _GRID_ATTR, None)
    if grid is None:
        return
    for key, hook in list(patch_conv._forward_hooks.items()):
        if isinstance(hook, functools.partial) and hook.func is _record_grid:
            del patch_conv._forward_hooks[key]
    delattr(patch_conv, _GRID_ATTR)


def _check_image_size(patch_size: tuple[int, int], module: nn.Module, args: Any) -> None:
    if not args or not isinstance(args[0], torch.Tensor) or args[0].ndim != 4:
        return
    height, width = int(args[0].shape[-2]), int(args[0].shape[-1])
    ph, pw = patch_size
    if height % ph or width % pw:
        down, up = f"{height // ph * ph}×{width // pw * pw}", f"{-(-height // ph) * ph}×{-(-width // pw) * pw}"
        raise ValueError(
            f"ConvNeck: the image is {height}×{width} pixels, not a multiple of the patch size {ph}×{pw}, so it does "
            f"not split into whole patches. Resize or crop it to a multiple of {ph}×{pw} (e.g. {down} or {up}), or "
            "build the timm model with dynamic_img_pad=True so that it pads the image itself."
        )


def ensure_image_size_check(patch_embed: nn.Module, patch_size: tuple[int, int]) -> None:
    """Make ``patch_embed`` refuse images whose size is not a multiple of ``patch_size`` (idempotent).

    timm's and DINOv2's patch embeddings refuse them with a bare ``AssertionError``; this check runs
    first and says what to do.
    """
    if not any(
        isinstance(h, functools.partial) and h.func is _check_image_size
        for h in patch_embed._forward_pre_hooks.values()
    ):
        patch_embed.register_forward_pre_hook(functools.partial(_check_image_size, tuple(patch_size)))


def remove_image_size_check(module: nn.Module) -> None:
    for key, hook in list(module._forward_pre_hooks.items()):
        if isinstance(hook, functools.partial) and hook.func is _check_image_size:
            del module._forward_pre_hooks[key]


def add_neck_residuals(
    tokens: torch.Tensor, necks: Iterable[ConvNeck], grid: tuple[int, int] | None, num_prefix_tokens: int
) -> torch.Tensor:
    """Add the ConvNeck residuals of ``necks`` to the patch tokens of ``tokens``.

    Args:
        tokens: (B, P + h·w, D) block output: P prefix tokens, then the patch tokens in row-major order.
        necks: the ConvNeck branches to apply; several add together.
        grid: (h, w) of the patch grid, from the patch-embedding conv.
        num_prefix_tokens: P (class + register tokens), passed unchanged.
    Returns:
        (B, P + h·w, D), prefix tokens identical to the input.
    """
    necks = list(necks)
    if not necks:
        return tokens
    if grid is None:
        raise RuntimeError(
            "ConvNeck: the patch grid is unknown because no image went through the backbone's patch embedding in "
            "this forward pass. Call the model (or its backbone) on images."
        )
    if tokens.ndim != 3:
        raise ValueError(f"ConvNeck expects block outputs of shape (B, N, D), got {tuple(tokens.shape)}")
    h, w = grid
    batch, count, dim = tokens.shape
    if count != num_prefix_tokens + h * w:
        raise ValueError(
            f"ConvNeck: the block output has {count} tokens, but the patch grid {h}×{w} plus {num_prefix_tokens} "
            f"prefix tokens gives {num_prefix_tokens + h * w}. ConvNeck needs a plain ViT token sequence."
        )
    prefix, patches = tokens[:, :num_prefix_tokens], tokens[:, num_prefix_tokens:]
    neck_dtype = necks[0].conv1.weight.dtype
    grid_map = patches.to(neck_dtype).transpose(1, 2).reshape(batch, dim, h, w)
    residual = necks[0](grid_map)
    for neck in necks[1:]:
        residual = residual + neck(grid_map)
    patches = patches + residual.flatten(2).transpose(1, 2).to(patches.dtype)
    return torch.cat([prefix, patches], dim=1)


def _apply_to_block_output(holder: nn.Module, output: Any) -> Any:
    if isinstance(output, tuple):  # transformers < 5 returns (hidden_states, ...)
        return (holder(output[0]),) + tuple(output[1:])
    return holder(output)


def _conv_neck_hook(block: nn.Module, args: Any, output: Any) -> Any:
    holder = block._modules.get(NECK_ATTR)
    if holder is None:
        return output
    return _apply_to_block_output(holder, output)


def attach_neck_hook(block: nn.Module) -> None:
    """Make ``block`` run its ``conv_neck`` child on its output (idempotent)."""
    if not any(hook is _conv_neck_hook for hook in block._forward_hooks.values()):
        # prepend: run before hooks that capture hidden states (transformers' output recording).
        block.register_forward_hook(_conv_neck_hook, prepend=True)


def detach_neck_hook(block: nn.Module) -> None:
    for key, hook in list(block._forward_hooks.items()):
        if hook is _conv_neck_hook:
            del block._forward_hooks[key]


class ConvNeckLayer(nn.Module, DVLoraTunerLayer):
    """The per-adapter ConvNeck blocks after one transformer block (a PEFT tuner layer without base layer).

    It lives at ``<block>.conv_neck`` and holds ``dvlora_neck``: an ``nn.ModuleDict`` of :class:`ConvNeck`
    keyed by adapter name, so named adapters each have their own, ``set_adapter`` / ``disable_adapter`` /
    ``delete_adapter`` / ``inference_mode`` work through PEFT's own machinery, and the blocks are saved
    with the adapter.
    """

    adapter_layer_names: tuple[str, ...] = (NECK_DICT,)
    other_param_names: tuple[str, ...] = ()

    def __init__(self, dim: int, num_prefix_tokens: int, grid: TokenGrid) -> None:
        super().__init__()
        self.dvlora_neck = nn.ModuleDict({})
        self._disable_adapters = False
        self.merged_adapters: list[str] = []
        self.frozen_peft_weight_names: dict[str, tuple[str, ...]] = {}
        self._active_adapter: str | list[str] = []
        self.in_features = dim
        self.out_features = dim
        self.num_prefix_tokens = num_prefix_tokens
        self.grid = grid

    # A tuner layer's `weight` / `bias` normally resolve through `base_layer`; a holder has none.
    @property
    def weight(self) -> torch.Tensor:  # type: ignore[override]
        raise AttributeError("ConvNeckLayer has no base layer weight")

    @property
    def bias(self) -> torch.Tensor:  # type: ignore[override]
        raise AttributeError("ConvNeckLayer has no base layer bias")

    def update_layer(
        self,
        adapter_name: str,
        bottleneck: int,
        kernel_size: int,
        reference: torch.Tensor,
        active_adapters: list[str],
        inference_mode: bool = False,
    ) -> None:
        """Create the ConvNeck of ``adapter_name`` on the device and dtype of ``reference``."""
        neck = ConvNeck(self.in_features, bottleneck, kernel_size)
        if not any(p.is_meta for p in neck.parameters()):
            # Under PEFT's low_cpu_mem_usage the neck is created on the meta device and filled by the load.
            neck = neck.to(device=reference.device, dtype=reference.dtype)
        self.dvlora_neck[adapter_name] = neck
        self.set_adapter(active_adapters, inference_mode=inference_mode)

    def merge(self, safe_merge: bool = False, adapter_names: list[str] | None = None) -> None:
        """Nothing to merge: a ConvNeck is not a weight delta. It keeps running after a merge."""

    def unmerge(self) -> None:
        """Nothing to unmerge (see :meth:`merge`)."""

    def active_necks(self) -> list[ConvNeck]:
        return [self.dvlora_neck[name] for name in self.active_adapters if name in self.dvlora_neck]

    def forward(self, tokens: torch.Tensor, adapter_names: list[str] | None = None) -> torch.Tensor:
        """(B, P + h·w, D) → the same shape; ``adapter_names`` (B names) picks each sample's neck."""
        if self.disable_adapters:
            return tokens
        if adapter_names is not None:
            return self._mixed_batch_forward(tokens, adapter_names)
        return add_neck_residuals(tokens, self.active_necks(), self.grid.hw, self.num_prefix_tokens)

    def _mixed_batch_forward(self, tokens: torch.Tensor, adapter_names: list[str]) -> torch.Tensor:
        if len(adapter_names) != len(tokens):
            raise ValueError(
                f"Length of `adapter_names` should be the same as the number of inputs, but got {len(adapter_names)} "
                f"and {len(tokens)} respectively."
            )
        result = tokens.clone()
        for name in dict.fromkeys(adapter_names):  # first-seen order: deterministic
            if name == "__base__" or name not in self.dvlora_neck:
                continue
            rows = torch.tensor([i for i, item in enumerate(adapter_names) if item == name], device=tokens.device)
            result[rows] = add_neck_residuals(
                tokens[rows], [self.dvlora_neck[name]], self.grid.hw, self.num_prefix_tokens
            )
        return result

    def __repr__(self) -> str:
        return "dvlora." + super().__repr__()


class ConvNeckResidual(nn.Module):
    """Plain (non-PEFT) ConvNeck blocks after one transformer block, as left by ``merge_and_unload``.

    Holds ``necks`` (an ``nn.ModuleList`` of :class:`ConvNeck`, all applied and summed) at
    ``<block>.conv_neck``. Build the same architecture on a fresh base model with
    :func:`dvlora.attach_conv_necks` to load a merged state dict.
    """

    def __init__(self, necks: Iterable[ConvNeck], num_prefix_tokens: int, grid: TokenGrid) -> None:
        super().__init__()
        self.necks = nn.ModuleList(necks)
        self.num_prefix_tokens = num_prefix_tokens
        self.grid = grid

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return add_neck_residuals(tokens, self.necks, self.grid.hw, self.num_prefix_tokens)


# ------------------------------------------------------------------------ placement (the one place it is decided)
def neck_layers_for(conv_neck_layers: Sequence[int] | None, backbone: ViTBackbone) -> list[int]:
    """The block indices of ``backbone`` that get a ConvNeck: ``conv_neck_layers``, or the default placement
    (:func:`dvlora.default_conv_neck_layers`) when it is None; checked against the block count."""
    layers = default_conv_neck_layers(backbone.num_blocks) if conv_neck_layers is None else list(conv_neck_layers)
    if layers and max(layers) >= backbone.num_blocks:
        raise ValueError(
            f"DVLoraConfig.conv_neck_layers has block index {max(layers)}, but the model has {backbone.num_blocks} "
            f"transformer blocks (valid indices 0..{backbone.num_blocks - 1})."
        )
    return layers


def neck_sites(backbone: ViTBackbone, layers: Sequence[int]) -> tuple[TokenGrid | None, list[tuple[str, nn.Module]]]:
    """Prepare ``backbone`` for ConvNeck blocks after the blocks ``layers``; returns the patch grid they read and
    the (path, block) of each site.

    Installs, once per backbone, the patch-grid tracker and (for models that check their input size) the
    image-size check; with no layers it installs nothing. PEFT's injection (:class:`dvlora.DVLoraModel`) and
    :func:`attach_conv_necks` (a merged model without PEFT) both place their blocks through this function.
    """
    if not layers:
        return None, []
    grid = ensure_grid_tracker(backbone.patch_conv)
    if backbone.image_check is not None:
        ensure_image_size_check(backbone.image_check, backbone.patch_size)
    return grid, [(backbone.block_paths[index], backbone.blocks[index]) for index in layers]


def add_neck_holder(block: nn.Module, path: str, holder: nn.Module) -> None:
    """Put ``holder`` (a :class:`ConvNeckLayer` or :class:`ConvNeckResidual`) on ``block`` and hook its output."""
    if hasattr(block, NECK_ATTR):
        raise ValueError(f"Cannot add a ConvNeck to {path}: it already has an attribute '{NECK_ATTR}'.")
    block.add_module(NECK_ATTR, holder)
    attach_neck_hook(block)


def attach_conv_necks(model: nn.Module, config: Any, num_adapters: int = 1) -> nn.Module:
    """Give a plain base model the ConvNeck blocks that ``merge_and_unload`` leaves in a merged model.

    Use it to load a merged state dict without PEFT: build the base architecture, call
    ``attach_conv_necks(model, DVLoraConfig.from_pretrained(adapter_dir))``, then
    ``model.load_state_dict(merged_state, strict=True)``.

    Args:
        model: the base model (it must hold a plain ViT, see :func:`dvlora.find_vit_backbone`).
        config: a :class:`dvlora.DVLoraConfig`; its ``conv_neck_layers`` (None: the default placement),
            ``conv_neck_ratio`` and ``conv_neck_kernel_size`` decide the blocks.
        num_adapters: how many adapters were merged together (each leaves one ConvNeck per block).
    Returns:
        ``model``, changed in place.
    """
    backbone = require_vit_backbone(model, "ConvNeck")
    grid, sites = neck_sites(backbone, neck_layers_for(config.conv_neck_layers, backbone))
    bottleneck = bottleneck_width(backbone.embed_dim, config.conv_neck_ratio)
    reference = backbone.patch_conv.weight
    for path, block in sites:
        necks = [
            ConvNeck(backbone.embed_dim, bottleneck, config.conv_neck_kernel_size).to(reference.device)
            for _ in range(num_adapters)
        ]
        add_neck_holder(block, path, ConvNeckResidual(necks, backbone.num_prefix_tokens, grid))
    return model
