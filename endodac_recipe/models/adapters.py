"""DV-LoRA + ConvNeck on a :class:`~endodac_recipe.models.DepthNet`, through PEFT.

EndoDAC (paper §2.2) freezes Depth Anything and trains three things: DV-LoRA on the MLP linears
(``fc1``, ``fc2``) of every ViT block (eq. 2), ConvNeck blocks after the 3rd, 6th, 9th and 12th
block, and the four multi-scale depth decoders. The reassemble and fusion blocks stay frozen.
:func:`apply_dvlora` sets that up with ``peft.get_peft_model``; the two DV-LoRA phases are then
driven by ``dvlora.PhaseScheduler`` (build the optimiser first, over every trainable tensor).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields

import peft
from torch import nn

import dvlora
from endodac_recipe.models.depth_net import DepthNet

#: The EndoDAC decoders, trained in both phases and saved with the adapter (PEFT ``modules_to_save``).
DECODER_MODULES: tuple[str, ...] = ("conv_depth_1", "conv_depth_2", "conv_depth_3", "conv_depth_4")


def apply_dvlora(
    net: DepthNet,
    config: dvlora.DVLoraConfig | None = None,
    *,
    adapter_name: str = "default",
    **overrides: object,
) -> peft.PeftModel:
    """Wrap ``net`` with DV-LoRA, ConvNeck and trainable decoders; everything else is frozen.

    Args:
        net: the DepthNet (modified in place, as ``get_peft_model`` does).
        config: a ``dvlora.DVLoraConfig``; default ``DVLoraConfig()``: r = 4, ``lora_alpha = r``
            (scaling 1), fc1/fc2 of every block, ConvNeck after blocks 2, 5, 8, 11 (0-based; the
            paper's 3rd/6th/9th/12th of 12; 5, 11, 17, 23 for ViT-L). It is copied, not changed.
        adapter_name: PEFT adapter name.
        **overrides: ``DVLoraConfig`` fields to change, e.g. ``r=8`` or
            ``conv_neck_layers=list(net.layer_indices)`` to put ConvNeck on the blocks the DPT head
            taps (for v1 weights: the last four), or ``conv_neck_layers=[]`` to turn it off.

    Returns:
        A ``peft.PeftModel``; call it like the net (``model(images, mode="multiscale")``). Trainable:
        DV-LoRA A, B, u, v (all four, until a phase is set), the ConvNeck blocks, and a copy of
        each decoder ``depth_head.conv_depth_{1..4}`` (``modules_to_save``, merged back by
        ``merge_and_unload``). Any ``modules_to_save`` already in ``config`` are kept.
    """
    if not isinstance(net, DepthNet):
        raise TypeError(f"apply_dvlora adapts a DepthNet, got {type(net).__name__}")
    if any(isinstance(m, dvlora.DVLoraTunerLayer) for m in net.modules()):
        raise ValueError("this DepthNet already carries DV-LoRA layers: add adapters through its PeftModel instead")
    known = {f.name for f in fields(dvlora.DVLoraConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"unknown DVLoraConfig field(s) {unknown}; see dvlora.DVLoraConfig")
    base = copy.deepcopy(config) if config is not None else dvlora.DVLoraConfig()
    values = {f.name: getattr(base, f.name) for f in fields(base) if f.init}
    values.update(overrides)
    extra = list(values.get("modules_to_save") or [])
    values["modules_to_save"] = extra + [m for m in DECODER_MODULES if m not in extra]
    # Rebuilt (not mutated) so that __post_init__ validates the overrides.
    final = dvlora.DVLoraConfig(**{k: v for k, v in values.items() if k not in ("peft_type",)})
    return peft.get_peft_model(net, final, adapter_name=adapter_name)


@dataclass(frozen=True)
class ParameterBreakdown:
    """Parameter counts of an adapted DepthNet, each tensor counted once.

    ``total`` excludes the frozen originals that PEFT keeps beside the trainable decoder copies, so it
    is the size of the merged network plus the adapters (the paper's "Total").
    """

    dvlora_factors: int  # A and B (train in the "lora" phase)
    dvlora_vectors: int  # u and v (train in the "vector" phase)
    conv_neck: int
    decoders: int
    frozen: int
    total: int

    @property
    def warmup_trainable(self) -> int:
        """Trainable during the warm-up ("lora" phase): A, B, ConvNeck, decoders (the paper's 1.6 M)."""
        return self.dvlora_factors + self.conv_neck + self.decoders

    @property
    def vector_trainable(self) -> int:
        """Trainable after the warm-up ("vector" phase): u, v, ConvNeck, decoders."""
        return self.dvlora_vectors + self.conv_neck + self.decoders

    def __str__(self) -> str:
        rows = [
            ("DV-LoRA A+B", self.dvlora_factors),
            ("DV-LoRA u+v", self.dvlora_vectors),
            ("ConvNeck", self.conv_neck),
            ("decoders", self.decoders),
            ("trainable, warm-up (A, B, neck, decoders)", self.warmup_trainable),
            ("trainable, vector phase (u, v, neck, decoders)", self.vector_trainable),
            ("frozen", self.frozen),
            ("total", self.total),
        ]
        return "\n".join(f"{name:<48}{count:>14,}" for name, count in rows)


def parameter_breakdown(model: nn.Module) -> ParameterBreakdown:
    """Count the parameters of an :func:`apply_dvlora` model by role (independent of the current phase)."""
    counts = dvlora.parameter_counts(model)
    return ParameterBreakdown(
        dvlora_factors=counts.factors,
        dvlora_vectors=counts.vectors,
        conv_neck=counts.conv_neck,
        decoders=counts.modules_to_save,
        frozen=counts.frozen,
        total=counts.total,
    )
