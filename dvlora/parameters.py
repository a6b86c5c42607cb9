"""Parameter counts of a DV-LoRA model by role, read from its layers (not from parameter names)."""

from __future__ import annotations

from dataclasses import dataclass

from peft.utils import ModulesToSaveWrapper
from torch import nn

from .convneck import ConvNeckLayer
from .layer import PHASE_TRAINABLE, DVLoraLayer


@dataclass(frozen=True)
class ParameterCounts:
    """How many parameters a DV-LoRA model holds in each role, each tensor counted once.

    Attributes:
        factors: the LoRA factors A and B of every adapter (they train in the ``"lora"`` phase).
        vectors: the vectors u and v (they train in the ``"vector"`` phase).
        conv_neck: the ConvNeck blocks (they train in both phases).
        modules_to_save: PEFT's trainable copies of ``modules_to_save`` modules (e.g. new heads).
        frozen: everything else, PEFT's frozen originals of ``modules_to_save`` modules excluded (so that
            ``factors + vectors + conv_neck + modules_to_save + frozen`` is the size of the merged model plus
            the adapters).
    """

    factors: int
    vectors: int
    conv_neck: int
    modules_to_save: int
    frozen: int

    @property
    def total(self) -> int:
        return self.factors + self.vectors + self.conv_neck + self.modules_to_save + self.frozen


def parameter_counts(model: nn.Module) -> ParameterCounts:
    """Count the parameters of ``model`` (a ``PeftModel`` or a tuned base model) by role, whatever the phase."""
    roles: dict[int, str] = {}
    for module in model.modules():
        if isinstance(module, DVLoraLayer):
            for role, names in (("factors", PHASE_TRAINABLE["lora"]), ("vectors", PHASE_TRAINABLE["vector"])):
                for name in names:
                    roles.update((id(p), role) for p in getattr(module, name).parameters())
        elif isinstance(module, ConvNeckLayer):
            roles.update((id(p), "conv_neck") for p in module.dvlora_neck.parameters())
        elif isinstance(module, ModulesToSaveWrapper):
            roles.update((id(p), "original") for p in module.original_module.parameters())
            roles.update((id(p), "modules_to_save") for p in module.modules_to_save.parameters())
    counts = dict.fromkeys(("factors", "vectors", "conv_neck", "modules_to_save", "frozen", "original"), 0)
    for p in model.parameters():  # each tensor once: parameters() skips a tensor shared by several modules
        counts[roles.get(id(p), "frozen")] += p.numel()
    del counts["original"]
    return ParameterCounts(**counts)
