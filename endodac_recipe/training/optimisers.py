"""The optimisers of a training run (paper §3.1: two AdamW): their parameter groups, kernel and resumed state.

:func:`build_optimizers` builds the main and the optical-flow optimiser for an
:class:`~endodac_recipe.training.system.EndoDACSystem`; :func:`load_optimizer_state` puts a checkpoint's state back.
"""

from __future__ import annotations

from typing import Any, Optional

import torch

from endodac_recipe.config import OptimisationOptions
from endodac_recipe.models import DECODER_MODULES
from endodac_recipe.training.system import EndoDACSystem


def build_optimizers(system: EndoDACSystem, optimisation: OptimisationOptions, device: Optional[torch.device] = None):
    """The paper's two AdamW optimisers: flow network; everything else that trains.

    Built over every adapter tensor before the DV-LoRA phase is set (the rule in ``dvlora.phase``), so
    u and v train after the warm-up. ``device`` is where the parameters will train (the trainer passes
    accelerate's device, since it builds them before accelerate moves the networks); by default where
    they are now. Where torch has the fused kernel for that device (:func:`fused_adamw_runs_on`) both use
    it: the same update as the per-tensor loop, to float rounding; on the quickstart's 402 tensors one
    step takes 28 ms fused against 167 ms (2 CPU threads, ``benchmarks/README.md``). The fused kernel pairs
    each parameter with its gradient and moments in memory order, so they must share the parameter's
    layout: autograd gives the gradients that (channels-last weights get channels-last gradients) and
    :func:`load_optimizer_state` brings a checkpoint's moments to it; a tensor in another layout is
    updated wrongly by torch 2.14's CPU kernel, without an error.
    """
    flow_params = [p for p in system.position.parameters() if p.requires_grad] if system.lighting else []
    flow_ids = {id(p) for p in flow_params}
    main_params = [p for p in system.parameters() if p.requires_grad and id(p) not in flow_ids]
    fused = fused_adamw_runs_on(device if device is not None else next(system.parameters()).device)
    # fused=None, not False, where it does not run: torch then picks its default (foreach on CUDA).
    options = dict(weight_decay=optimisation.weight_decay, fused=fused or None)
    groups: list[dict[str, Any]] = [{"params": main_params}]
    if optimisation.decoder_lr > 0:
        # A second group only when asked: checkpoints written without the option hold one group, and resume
        # refuses a changed --decoder-lr (check_resumed_config), so a run's group count never changes.
        decoder_ids = {id(p) for p in decoder_parameters(system)}
        groups = [
            {"params": [p for p in main_params if id(p) not in decoder_ids]},
            {"params": [p for p in main_params if id(p) in decoder_ids], "lr": optimisation.decoder_lr},
        ]
    main = torch.optim.AdamW(groups, lr=optimisation.lr, **options)
    flow = torch.optim.AdamW(flow_params, lr=optimisation.flow_lr, **options) if flow_params else None
    return main, flow


def decoder_parameters(system: EndoDACSystem) -> list[torch.nn.Parameter]:
    """The trainable tensors of DepthNet's four decoders ``conv_depth_1..4`` (PEFT's trained copies, or the
    decoders themselves in full fine-tuning), in module order."""
    return [
        p
        for name, p in system.depth.named_parameters()
        if p.requires_grad and any(part in DECODER_MODULES for part in name.split("."))
    ]


def fused_adamw_runs_on(device: torch.device) -> bool:
    """Whether torch's fused AdamW kernel serves parameters on ``device``.

    CUDA and CPU from torch 2.4: the first torch with a CPU kernel, and the first whose constructor leaves
    the device check to the first step (so parameters built on the CPU and moved by accelerate afterwards
    are accepted). Decided here from the device, not by trying the constructor, because the constructor
    sees the parameters before they move.
    """
    return device.type in ("cpu", "cuda") and torch.__version__ >= "2.4"


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Load a checkpoint's optimiser state, keeping this run's kernel choice and each parameter's layout.

    ``Optimizer.load_state_dict`` takes the saved groups' flags as they were: a checkpoint written before
    the fused kernel (or on a device without it) says ``fused: None``, and one written before the conv
    weights were channels-last holds NCHW moments. The kernel flags are this run's, and every moment
    tensor is copied into its parameter's layout (the fused kernel would mis-pair elements otherwise).
    """
    flags = {key: optimizer.defaults[key] for key in ("fused", "foreach") if key in optimizer.defaults}
    optimizer.load_state_dict({**state, "param_groups": [{**g, **flags} for g in state["param_groups"]]})
    for param, slots in optimizer.state.items():
        for key, value in slots.items():
            if torch.is_tensor(value) and value.shape == param.shape and value.stride() != param.stride():
                slots[key] = torch.empty_like(param, dtype=value.dtype).copy_(value)
