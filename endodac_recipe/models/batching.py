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

__all__ = ["GroupedBatchNorm", "apply_running_stats"]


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
                return nn.BatchNorm2d.forward(layer, x)
            if x.shape[0] % recorder.groups:
                raise ValueError(f"batch of {x.shape[0]} does not split into {recorder.groups} equal groups")
            outputs = []
            for chunk in x.chunk(recorder.groups):
                # momentum 1 on fresh buffers: they receive exactly this chunk's mean and unbiased variance
                mean = torch.zeros_like(layer.running_mean)
                var = torch.ones_like(layer.running_var)
                outputs.append(F.batch_norm(chunk, mean, var, layer.weight, layer.bias, True, 1.0, layer.eps))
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
