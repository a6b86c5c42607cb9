"""The model-dependent defaults of a :class:`~dvlora.DVLoraConfig`, resolved per model.

PEFT's contract is that the config object passed to ``get_peft_model`` (or to
``PeftModel.from_pretrained(..., config=...)``) *is* ``model.peft_config[name]`` afterwards; PEFT's own
tests assert it, and code that keeps its config object (to read or change ``inference_mode``) relies
on it. One config object may also configure several models (a ViT of 12 blocks and one of 8), each of
which needs its own defaults. Both hold because no per-model value is written into the config:

* ``target_modules=None`` becomes a regular expression that names the MLP linears of *every* block of
  the ViT's layout (``blocks\\.\\d+\\.mlp\\.(?:fc1|fc2)`` for a timm ViT at the model's root), so it
  is the same value for any depth. PEFT matches a string ``target_modules`` in full against module
  names, as for any of its methods, and ``adapter_config.json`` records it. A config reused on a model
  of another layout (a timm ViT, then a transformers Dinov2) gets the alternation of both layouts'
  expressions; each matches only its own model's modules.
* ``conv_neck_layers=None`` stays ``None`` ("the paper's placement for this model"): each model
  computes it from its own depth (:func:`dvlora.default_conv_neck_layers`), and a file that records
  ``null`` is resolved the same way when it is loaded. ``DVLoraModel.resolved_config(name)`` gives the
  placement a model actually uses.
* ``layers_pattern`` (with ``layers_to_transform`` and explicit ``target_modules``) becomes the ViT's
  block container (``"blocks"``, ``"layer"``), a list of them after reuse on several layouts.
"""

from __future__ import annotations

import re
import warnings
from typing import Any

from peft.utils.error import NoMatchingPeftModuleError
from torch import nn

from .backbone import ViTBackbone, find_vit_backbone, require_vit_backbone
from .config import DVLoraConfig
from .convneck import neck_layers_for

_SHOW = 12  # how many names an error message lists before it summarises
# Private (not dataclass fields, so never saved): the alternatives a default was resolved to so far.
_TARGETS_MARK = "_dvlora_default_targets"
_PATTERN_MARK = "_dvlora_default_layers_pattern"


def list_names(names: list[str]) -> str:
    """``a, b, c (3 in all)``, or the first dozen and the count."""
    shown = ", ".join(names[:_SHOW])
    more = f", ... ({len(names)} in all)" if len(names) > _SHOW else f" ({len(names)} in all)"
    return shown + more


def _block_indices(config: DVLoraConfig) -> set[int] | None:
    chosen = config.layers_to_transform
    if chosen is None:
        return None
    return {chosen} if isinstance(chosen, int) else set(chosen)


def default_target_pattern(backbone: ViTBackbone, indices: set[int] | None) -> str:
    """The regular expression (matched in full) of the MLP linears of the ViT's blocks.

    Every block of the layout (``<container>.<i>``, any ``i``), or only the blocks at ``indices``.
    """
    names = backbone.mlp_linear_names()
    if indices is not None:
        chosen = [p for i, p in enumerate(backbone.block_paths) if i in indices]
        names = [n for n in names if any(n.startswith(p + ".") for p in chosen)]
        blocks = "(?:" + "|".join(re.escape(p) for p in chosen) + ")"
    else:
        # "blocks.3" or "backbone.encoder.layer.3" or the chunked "blocks.0.3": the container, then the indices.
        container = re.sub(r"(\.\d+)+$", "", backbone.block_paths[0]) if backbone.block_paths else ""
        blocks = re.escape(container) + r"(?:\.\d+)+"
    if not names:
        raise NoMatchingPeftModuleError(
            f"No MLP linear layers were found in the blocks of the {backbone.family} ViT at "
            f"'{backbone.path or '<root>'}'. Pass target_modules=[...]."
        )
    children = sorted({n.rsplit(".", 1)[1] for n in names})
    return rf"{blocks}\.mlp\.(?:{'|'.join(re.escape(c) for c in children)})"


def _check_block_indices(config: DVLoraConfig, backbone: ViTBackbone | None) -> None:
    indices = _block_indices(config)
    if indices is None or backbone is None:
        return
    outside = sorted(i for i in indices if i >= backbone.num_blocks)
    if outside:
        raise ValueError(
            f"DVLoraConfig.layers_to_transform has block index {outside[-1]}, but the {backbone.family} ViT at "
            f"'{backbone.path or '<root>'}' has {backbone.num_blocks} transformer blocks (valid indices "
            f"0..{backbone.num_blocks - 1})."
        )


def _resolve_targets(config: DVLoraConfig, model: nn.Module, backbone: ViTBackbone | None) -> None:
    alternatives: list[str] | None = config.__dict__.get(_TARGETS_MARK)
    if config.target_modules is not None and alternatives is None:
        return  # the user's own targets
    if backbone is None:
        linears = [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]
        raise NoMatchingPeftModuleError(
            "DVLoraConfig(target_modules=None) adapts the MLP linears of a ViT's blocks, but no ViT (timm "
            f"VisionTransformer, DINOv2 layout, transformers Dinov2) was found in {type(model).__name__}. "
            f"Pass target_modules=[...]; linear layers found: {list_names(linears) if linears else 'none'}."
        )
    pattern = default_target_pattern(backbone, _block_indices(config))
    alternatives = list(alternatives or [])
    if pattern not in alternatives:
        alternatives.append(pattern)
    config.__dict__[_TARGETS_MARK] = alternatives
    config.target_modules = alternatives[0] if len(alternatives) == 1 else "|".join(f"(?:{a})" for a in alternatives)


def _resolve_layers_pattern(config: DVLoraConfig, backbone: ViTBackbone | None) -> None:
    # PEFT reads the block index after `layers_pattern`; without it, it guesses from the first number. A string
    # target_modules (the default one) already names the blocks, and PEFT ignores layers_to_transform for it.
    alternatives: list[str] | None = config.__dict__.get(_PATTERN_MARK)
    wanted = config.layers_to_transform is not None and not isinstance(config.target_modules, str)
    if not wanted or backbone is None or (config.layers_pattern is not None and alternatives is None):
        return
    alternatives = list(alternatives or [])
    if backbone.block_container not in alternatives:
        alternatives.append(backbone.block_container)
    config.__dict__[_PATTERN_MARK] = alternatives
    config.layers_pattern = alternatives[0] if len(alternatives) == 1 else list(alternatives)


def _resolve_neck_layers(config: DVLoraConfig, model: nn.Module, backbone: ViTBackbone | None) -> list[int]:
    if config.conv_neck_layers is None and backbone is None:
        # Only reachable with target_modules given (the default targets need a ViT): adapt those, as any PEFT
        # method would, and add no neck, since there is no token grid to put one on.
        warnings.warn(
            f"DV-LoRA: no ViT was found in {type(model).__name__}, so no ConvNeck is added (conv_neck_layers=[]); "
            "the linear layers named in target_modules are adapted.",
            UserWarning,
            stacklevel=5,
        )
        return []
    if config.conv_neck_layers is not None and not config.conv_neck_layers:
        return []  # no neck: no ViT needed
    return neck_layers_for(config.conv_neck_layers, backbone or require_vit_backbone(model, "ConvNeck"))


def resolve_for_model(config: DVLoraConfig, model: nn.Module) -> tuple[ViTBackbone | None, list[int]]:
    """Make ``config`` usable on ``model`` without giving it a value that only fits ``model``.

    Returns the ViT found in ``model`` (or None) and the block indices that get a ConvNeck on this model.
    See the module docstring for what is written into ``config`` (values every model of the layout shares).
    """
    backbone = find_vit_backbone(model)
    _check_block_indices(config, backbone)
    _resolve_targets(config, model, backbone)
    _resolve_layers_pattern(config, backbone)
    return backbone, _resolve_neck_layers(config, model, backbone)


def with_neck_layers(config: DVLoraConfig, neck_layers: list[int]) -> DVLoraConfig:
    """A copy of ``config`` whose ``conv_neck_layers`` is the explicit list one model uses."""
    import copy

    resolved: Any = copy.deepcopy(config)
    resolved.conv_neck_layers = list(neck_layers)
    return resolved
