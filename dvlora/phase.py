"""The two DV-LoRA training phases and their schedule.

Paper (text after eq. 2): "At the beginning of training, trainable vectors U and V are frozen while only
LoRA layers A and B are trainable. After a warm-up phase ... A and B are frozen and U and V become
trainable."

The rule for optimisers: build the optimiser over *all* adapter parameters before the phase is set —
for example ``AdamW(p for p in model.parameters() if p.requires_grad)`` right after ``get_peft_model``,
which leaves every adapter tensor trainable. A frozen tensor gets ``grad = None``, and torch's
optimisers skip parameters without a gradient, so neither Adam's moments nor weight decay move it.
An optimiser built *after* ``set_phase(model, "lora")`` by filtering on ``requires_grad`` would not
hold u and v, and they would never train after the warm-up (the reference code's bug);
:func:`check_optimizer` (and ``PhaseScheduler(..., optimizer=...)``) detects that.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import nn

from .config import PHASES, DVLoraConfig
from .layer import LINEAR_ADAPTER_NAMES, PHASE_TRAINABLE, DVLoraLayer


def _dvlora_layers(model: nn.Module) -> list[tuple[str, DVLoraLayer]]:
    layers = [(name, m) for name, m in model.named_modules() if isinstance(m, DVLoraLayer)]
    if not layers:
        raise ValueError(
            f"{type(model).__name__} has no DV-LoRA layer: wrap it first with peft.get_peft_model(model, "
            "dvlora.DVLoraConfig(...))."
        )
    return layers


def _check_phase(phase: str) -> None:
    if phase not in PHASES:
        raise ValueError(
            f"Unknown DV-LoRA phase {phase!r}: expected 'lora' (A and B train, u and v frozen) or 'vector' "
            "(u and v train, A and B frozen)."
        )


def set_phase(model: nn.Module, phase: str, adapter_names: Sequence[str] | None = None) -> None:
    """Make exactly A and B (``"lora"``) or exactly u and v (``"vector"``) of the DV-LoRA layers trainable.

    Applies to ``adapter_names`` (default: each layer's active adapters). ConvNeck blocks and
    ``modules_to_save`` are left trainable: they train in both phases. Newly frozen tensors get
    ``grad = None`` so an optimiser built earlier skips them. The phase survives ``set_adapter`` and
    ``disable_adapter()`` (it is recorded in PEFT's ``frozen_peft_weight_names``).
    """
    _check_phase(phase)
    trainable = PHASE_TRAINABLE[phase]
    frozen = tuple(n for n in LINEAR_ADAPTER_NAMES if n not in trainable)
    for _, layer in _dvlora_layers(model):
        for adapter in adapter_names if adapter_names is not None else layer.active_adapters:
            if adapter not in layer.dvlora_A:
                continue
            layer.frozen_peft_weight_names[adapter] = frozen
            if layer.disable_adapters:
                continue  # disabled adapters stay frozen; enable_adapters re-applies the phase
            for name in trainable:
                getattr(layer, name)[adapter].requires_grad_(True)
            for name in frozen:
                param = getattr(layer, name)[adapter]
                param.requires_grad_(False)
                param.grad = None


def get_phase(model: nn.Module) -> str | None:
    """The phase of the first active DV-LoRA adapter: ``"lora"``, ``"vector"``, or None (not set: all train)."""
    for _, layer in _dvlora_layers(model):
        for adapter in layer.active_adapters:
            frozen = layer.frozen_peft_weight_names.get(adapter)
            if frozen:
                return next(phase for phase, names in PHASE_TRAINABLE.items() if not set(names) & set(frozen))
            if adapter in layer.dvlora_A:
                return None
    return None


def _named_vector_and_factor_parameters(model: nn.Module) -> Iterator[tuple[str, nn.Parameter]]:
    for layer_name, layer in _dvlora_layers(model):
        for adapter in layer.active_adapters:
            if adapter not in layer.dvlora_A:
                continue
            for name in LINEAR_ADAPTER_NAMES:
                yield f"{layer_name}.{name}.{adapter}", getattr(layer, name)[adapter]


def check_optimizer(model: nn.Module, optimizer: torch.optim.Optimizer) -> None:
    """Raise if ``optimizer`` lacks any of A, B, u, v of the active DV-LoRA adapters (see the module docstring)."""
    held = {id(p) for group in optimizer.param_groups for p in group["params"]}
    missing = [name for name, param in _named_vector_and_factor_parameters(model) if id(param) not in held]
    if missing:
        raise ValueError(
            f"The optimiser does not hold {len(missing)} DV-LoRA tensors (e.g. {missing[0]}), so they would never "
            "train in their phase. Build the optimiser over all adapter parameters before setting a phase, e.g. "
            "torch.optim.AdamW([p for p in model.parameters() if p.requires_grad]) right after get_peft_model, not "
            "after set_phase(model, 'lora')."
        )


def _find_config(model: nn.Module, adapter_name: str | None) -> DVLoraConfig:
    configs = getattr(model, "peft_config", None)
    if not isinstance(configs, dict) or not configs:
        raise ValueError(f"{type(model).__name__} has no peft_config: pass warmup_steps to PhaseScheduler.")
    if adapter_name is None:
        active = getattr(model, "active_adapter", None)
        adapter_name = active if isinstance(active, str) and active in configs else next(iter(configs))
    config = configs[adapter_name]
    if not isinstance(config, DVLoraConfig):
        raise ValueError(f"Adapter {adapter_name!r} is not a DV-LoRA adapter ({type(config).__name__}).")
    return config


class PhaseScheduler:
    """Switches a DV-LoRA model from the ``"lora"`` to the ``"vector"`` phase after ``warmup_steps`` steps.

    It sets ``"lora"`` when built (or ``"vector"`` if ``warmup_steps`` is 0). Call :meth:`step` once per
    optimiser step, after ``optimizer.step()``: after ``warmup_steps`` calls the phase is ``"vector"``.
    Its :meth:`state_dict` goes into training checkpoints; :meth:`load_state_dict` restores the phase.

    Args:
        model: a ``PeftModel`` with DV-LoRA adapters (or a model with injected DV-LoRA layers).
        warmup_steps: default: the adapter config's ``warmup_steps`` (5000, the paper).
        optimizer: if given, checked to hold every A, B, u, v (:func:`check_optimizer`).
        adapter_name: whose config gives ``warmup_steps`` (default: the active adapter).
    """

    def __init__(
        self,
        model: nn.Module,
        warmup_steps: int | None = None,
        *,
        optimizer: torch.optim.Optimizer | None = None,
        adapter_name: str | None = None,
    ) -> None:
        if warmup_steps is None:
            warmup_steps = _find_config(model, adapter_name).warmup_steps
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
        self.model = model
        self.warmup_steps = int(warmup_steps)
        self.num_steps = 0
        if optimizer is not None:
            check_optimizer(model, optimizer)
        set_phase(model, self.phase)

    @property
    def phase(self) -> str:
        """``"lora"`` while fewer than ``warmup_steps`` steps were taken, then ``"vector"``."""
        return "lora" if self.num_steps < self.warmup_steps else "vector"

    def step(self) -> str:
        """Count one optimiser step; switch the phase when the warm-up ends. Returns the phase now."""
        before = self.phase
        self.num_steps += 1
        if self.phase != before:
            set_phase(self.model, self.phase)
        return self.phase

    def state_dict(self) -> dict[str, Any]:
        return {"num_steps": self.num_steps, "warmup_steps": self.warmup_steps, "phase": self.phase}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.num_steps = int(state["num_steps"])
        self.warmup_steps = int(state["warmup_steps"])
        set_phase(self.model, self.phase)

    def __repr__(self) -> str:
        return f"PhaseScheduler(phase={self.phase!r}, num_steps={self.num_steps}, warmup_steps={self.warmup_steps})"


def make_lora_only(model: nn.Module, adapter_names: Sequence[str] | None = None) -> None:
    """Make DV-LoRA plain LoRA: u = v = 1 and frozen, A and B trainable, i.e. ``W + (alpha/r) B A``.

    EndoDAC's ablation (i) of Table 2 ("LoRA" beside "DV-LoRA"), keeping the ConvNeck blocks. It sets the
    ``"lora"`` phase of ``adapter_names`` (default: each layer's active adapters); drive such a model without a
    :class:`PhaseScheduler`, whose switch to ``"vector"`` would train u and v again. With u = v = 1 the adapter
    converts exactly to a PEFT LoRA adapter (:func:`dvlora.save_as_lora`).
    """
    with torch.no_grad():
        for _, layer in _dvlora_layers(model):
            for adapter in adapter_names if adapter_names is not None else layer.active_adapters:
                if adapter in layer.dvlora_u:
                    layer.dvlora_u[adapter].fill_(1.0)
                    layer.dvlora_v[adapter].fill_(1.0)
    set_phase(model, "lora", adapter_names)
