"""Small randomly initialised ViTs of every supported family, for the dvlora tests.

``DinoLayoutViT`` re-states the facebookresearch DINOv2 module layout (as vendored by Depth Anything):
``patch_embed.proj``, ``cls_token``, ``pos_embed``, optional ``register_tokens``, ``blocks`` of
``norm1 / attn.qkv / attn.proj / ls1.gamma / norm2 / mlp.fc1 / mlp.fc2 / ls2.gamma``, ``norm``, with
DINOv2's positional interpolation (offset 0.1, no antialias). It exists so the tests need no download
of the official code.
"""

from __future__ import annotations

import math

import timm
import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer
from torch import nn


class _PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.patch_size = (patch_size, patch_size)
        self.proj = nn.Conv2d(3, dim, patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        attn = (q * (c // self.heads) ** -0.5) @ k.transpose(-2, -1)
        return self.proj((attn.softmax(-1) @ v).transpose(1, 2).reshape(b, n, c))


class _Mlp(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, 4 * dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(4 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class _LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = _Attention(dim, heads)
        self.ls1 = _LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = _Mlp(dim)
        self.ls2 = _LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoLayoutViT(nn.Module):
    """A facebookresearch-DINOv2-layout ViT (``DinoVisionTransformer`` shape, no xFormers)."""

    def __init__(
        self,
        dim: int = 64,
        depth: int = 4,
        heads: int = 2,
        patch_size: int = 14,
        img_size: int = 518,
        num_register_tokens: int = 0,
    ) -> None:
        super().__init__()
        self.embed_dim = dim
        self.patch_size = patch_size
        self.num_register_tokens = num_register_tokens
        self.interpolate_offset = 0.1
        self.patch_embed = _PatchEmbed(patch_size, dim)
        self.num_patches_side = img_size // patch_size
        self.cls_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, self.num_patches_side**2 + 1, dim) * 0.02)
        self.register_tokens = (
            nn.Parameter(torch.randn(1, num_register_tokens, dim) * 0.02) if num_register_tokens else None
        )
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList(_Block(dim, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_encoding(self, x: torch.Tensor, h: int, w: int) -> torch.Tensor:
        n = x.shape[1] - 1
        if n == self.pos_embed.shape[1] - 1 and h == w:
            return self.pos_embed
        h0, w0 = h // self.patch_size, w // self.patch_size
        m = self.num_patches_side
        patch_pos = self.pos_embed[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(
            patch_pos.float(),
            scale_factor=((h0 + self.interpolate_offset) / m, (w0 + self.interpolate_offset) / m),
            mode="bicubic",
            antialias=False,
        )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, -1, self.embed_dim)
        return torch.cat([self.pos_embed[:, :1], patch_pos], dim=1)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        x = self.patch_embed(x)
        x = torch.cat([self.cls_token.expand(b, -1, -1), x], dim=1)
        x = x + self.interpolate_pos_encoding(x, h, w)
        if self.register_tokens is not None:
            x = torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]], dim=1)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.prepare_tokens(x)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)


def tiny_timm_vit(dim: int = 64, depth: int = 4, reg_tokens: int = 0, seed: int = 0) -> VisionTransformer:
    """A small timm DINOv2-style ViT (patch 14, 518 positions, dynamic image size)."""
    torch.manual_seed(seed)
    return VisionTransformer(
        img_size=518,
        patch_size=14,
        embed_dim=dim,
        depth=depth,
        num_heads=2,
        num_classes=0,
        dynamic_img_size=True,
        init_values=1e-5,
        reg_tokens=reg_tokens,
        no_embed_class=reg_tokens > 0,
    ).eval()


def hf_dinov2(dim: int = 64, depth: int = 4, registers: int = 0, seed: int = 0) -> nn.Module:
    """A small random transformers Dinov2Model (or Dinov2WithRegistersModel)."""
    from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    torch.manual_seed(seed)
    common = dict(hidden_size=dim, num_hidden_layers=depth, num_attention_heads=2, image_size=518, patch_size=14)
    if registers:
        return Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=registers, **common)).eval()
    return Dinov2Model(Dinov2Config(**common)).eval()


def dino_layout(dim: int = 64, depth: int = 4, registers: int = 0, seed: int = 0) -> DinoLayoutViT:
    torch.manual_seed(seed)
    return DinoLayoutViT(dim=dim, depth=depth, num_register_tokens=registers).eval()


def randomize_(module: nn.Module, scale: float = 0.5, seed: int = 0) -> nn.Module:
    """Perturb every parameter (layer scales and biases included), so tests are not blind to swaps."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=generator) * scale / math.sqrt(max(1, p.shape[-1])))
    return module


def output_tensor(output: object) -> torch.Tensor:
    """The main tensor of a model output (a tensor, or a transformers ModelOutput)."""
    if isinstance(output, torch.Tensor):
        return output
    return output.last_hidden_state  # type: ignore[attr-defined]


BUILDERS = {
    "timm": lambda: tiny_timm_vit(),
    "timm_reg4": lambda: tiny_timm_vit(reg_tokens=4),
    "dinov2_layout": lambda: dino_layout(),
    "dinov2_layout_reg4": lambda: dino_layout(registers=4),
    "hf_dinov2": lambda: hf_dinov2(),
    "hf_dinov2_reg": lambda: hf_dinov2(registers=4),
}


def create_timm(name: str, **kwargs: object) -> nn.Module:
    torch.manual_seed(0)
    return timm.create_model(name, pretrained=False, **kwargs).eval()
