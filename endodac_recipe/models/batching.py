"""Running one network over several source frames in one call without changing what it computes.

The reference calls the pose and lighting networks once per source frame. Stacking the frames along the
batch gives the convolutions larger batches (fewer calls, better use of the cores), but BatchNorm in
train mode would then normalise over all frames at once and update its running statistics once.
:class:`GroupedBatchNorm` keeps the per-call semantics: inside it every train-mode BatchNorm normalises
each of ``groups`` equal chunks of its batch with that chunk's own statistics (exactly what one call per
chunk does), and records each chunk's batch mean and unbiased variance instead of updating the running
statistics. :func:`apply_running_stats` then applies the recorded updates in the order the per-frame
calls would have made them, so the running statistics (and the eval-mode outputs that use them) match
the one-call-per-frame path to float rounding.
"""

from __future__ import annotations

import types
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["GroupedBatchNorm", "SynchronisedBatchNorm2d", "apply_running_stats", "synchronise_batch_norms"]


def _distributed() -> bool:
    dist = torch.distributed
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _train_batch_norm(layer: nn.BatchNorm2d, x: Tensor, running_mean: Tensor, running_var: Tensor) -> Tensor:
    """Train-mode batch norm of ``x`` (momentum 1: the buffers receive the batch mean and unbiased variance).

    A :class:`SynchronisedBatchNorm2d` in a multi-process group takes the statistics over every process's part of
    the global batch (the sums all-reduced with autograd, so the gradients are those of the whole batch); any
    other layer over ``x`` alone (``F.batch_norm``).
    """
    if not (isinstance(layer, SynchronisedBatchNorm2d) and _distributed()):
        return F.batch_norm(x, running_mean, running_var, layer.weight, layer.bias, True, 1.0, layer.eps)
    from torch.distributed.nn.functional import all_reduce  # autograd-aware

    count = x.new_tensor([x.numel() / x.shape[1]], dtype=torch.float64)
    sums = torch.cat([x.sum(dim=(0, 2, 3), dtype=torch.float64), (x * x).sum(dim=(0, 2, 3), dtype=torch.float64)])
    total = all_reduce(torch.cat([sums, count]))
    n = total[-1]
    mean = total[: x.shape[1]] / n
    var = (total[x.shape[1] : -1] / n - mean * mean).clamp_min(0)
    with torch.no_grad():
        running_mean.copy_(mean.to(running_mean.dtype))
        running_var.copy_((var * n / (n - 1).clamp_min(1)).to(running_var.dtype))
    shape = (1, -1, 1, 1)
    scale = torch.rsqrt(var + layer.eps).to(x.dtype).view(shape)
    y = (x - mean.to(x.dtype).view(shape)) * scale
    if layer.weight is not None:
        y = y * layer.weight.view(shape) + layer.bias.view(shape)
    return y


class SynchronisedBatchNorm2d(nn.BatchNorm2d):
    """``nn.BatchNorm2d`` whose train-mode statistics cover the global batch of every process (data parallel).

    ``nn.SyncBatchNorm`` does the same on GPUs only (it refuses CPU tensors); this one works on any device and
    backend with ``torch.distributed.nn`` collectives. In one process (or in eval mode) it is ``nn.BatchNorm2d``.
    Parameters, buffers and state-dict keys are the same, so checkpoints move freely between the two.
    """

    def forward(self, x: Tensor) -> Tensor:
        if not (self.training and self.track_running_stats and _distributed()):
            return super().forward(x)
        mean, var = torch.zeros_like(self.running_mean), torch.ones_like(self.running_var)
        y = _train_batch_norm(self, x, mean, var)
        apply_running_stats([{self: (mean, var)}])
        return y


def synchronise_batch_norms(net: nn.Module) -> int:
    """Turn every ``nn.BatchNorm2d`` of ``net`` into a :class:`SynchronisedBatchNorm2d` in place (same tensors).

    Returns how many layers changed. Call it before the networks are distributed.
    """
    changed = 0
    for module in net.modules():
        if type(module) is nn.BatchNorm2d:
            module.__class__ = SynchronisedBatchNorm2d  # same parameters and buffers, another forward
            changed += 1
    return changed


class GroupedBatchNorm:
    """Context manager: train-mode BatchNorm layers of ``net`` normalise ``groups`` batch chunks separately.

    Args:
        net: the network whose ``nn.BatchNorm2d`` layers are affected (eval-mode layers are untouched).
        groups: how many equal chunks the batch holds (e.g. the number of source frames).

    Attributes:
        stats: per BatchNorm layer, one ``(mean, var)`` pair of (C,) tensors per chunk and call, in call
            order: ``stats[layer][call * groups + chunk]``.
    """

    def __init__(self, net: nn.Module, groups: int) -> None:
        if groups < 1:
            raise ValueError(f"groups must be >= 1, got {groups}")
        self.net, self.groups = net, groups
        self.stats: dict[nn.BatchNorm2d, list[tuple[Tensor, Tensor]]] = {}

    def __enter__(self) -> GroupedBatchNorm:
        recorder = self

        def forward(layer: nn.BatchNorm2d, x: Tensor) -> Tensor:
            if not (layer.training and layer.track_running_stats):
                return type(layer).forward(layer, x)
            if x.shape[0] % recorder.groups:
                raise ValueError(f"batch of {x.shape[0]} does not split into {recorder.groups} equal groups")
            outputs = []
            for chunk in x.chunk(recorder.groups):
                # momentum 1 on fresh buffers: they receive exactly this chunk's mean and unbiased variance
                mean = torch.zeros_like(layer.running_mean)
                var = torch.ones_like(layer.running_var)
                outputs.append(_train_batch_norm(layer, chunk, mean, var))
                recorder.stats.setdefault(layer, []).append((mean, var))
            return torch.cat(outputs)

        for module in self.net.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.forward = types.MethodType(forward, module)
        return self

    def __exit__(self, *exc: object) -> None:
        for module in self.net.modules():
            if isinstance(module, nn.BatchNorm2d):
                del module.forward

    def chunk_stats(self, index: int) -> dict[nn.BatchNorm2d, tuple[Tensor, Tensor]]:
        """The statistics of chunk ``index`` (``call * groups + chunk``) for every layer."""
        return {layer: records[index] for layer, records in self.stats.items()}


@torch.no_grad()
def apply_running_stats(updates: Sequence[dict[nn.BatchNorm2d, tuple[Tensor, Tensor]]]) -> None:
    """Update running mean / variance as sequential train-mode calls would, one update per entry, in order.

    ``running = (1 - m) running + m stat`` with the layer's momentum m (a cumulative average when the
    momentum is None, as ``nn.BatchNorm2d``), and ``num_batches_tracked`` counts each update.
    """
    for update in updates:
        for layer, (mean, var) in update.items():
            layer.num_batches_tracked.add_(1)
            m = layer.momentum if layer.momentum is not None else 1.0 / float(layer.num_batches_tracked)
            layer.running_mean.mul_(1 - m).add_(mean, alpha=m)
            layer.running_var.mul_(1 - m).add_(var, alpha=m)
