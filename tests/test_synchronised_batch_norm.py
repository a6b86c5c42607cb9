"""SynchronisedBatchNorm2d: N processes with one global batch normalise, back-propagate and track like one process."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from endodac_recipe.models.batching import SynchronisedBatchNorm2d, synchronise_batch_norms

ROOT = Path(__file__).resolve().parent.parent

# Each rank runs its half of one global batch through the same network (per-call BatchNorm, then the grouped
# path of the batched source frames), averages the gradients as DDP does, and saves what it computed.
_WORKER = """
import os, sys, torch
from torch import nn
import torch.distributed as dist
from endodac_recipe.models.batching import GroupedBatchNorm, apply_running_stats, synchronise_batch_norms

dist.init_process_group("gloo")
rank, world = dist.get_rank(), dist.get_world_size()
torch.manual_seed(0)
net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1), nn.BatchNorm2d(2))
x = torch.randn(8, 3, 6, 7) * 3 + 1  # the global batch: 8 samples, 4 per rank
if world > 1:
    assert synchronise_batch_norms(net) == 2
part = x.chunk(world)[rank]
out = net(part)  # one call: per-call statistics over the global batch
(out.square().mean() / world).backward()  # DDP averages the processes' gradients
# the grouped path: two "source frames" per sample stacked in one call, normalised per frame
frames = [part, part.flip(-1) * 0.5 - 1]
with GroupedBatchNorm(net, 2) as stats:
    grouped = net(torch.cat(frames))
apply_running_stats([stats.chunk_stats(0), stats.chunk_stats(1)])
(grouped.sin().mean() / world).backward()
for p in net.parameters():
    dist.all_reduce(p.grad)
torch.save(
    {"out": out.detach(), "grouped": grouped.detach(), "grads": [p.grad for p in net.parameters()],
     "state": {k: v.clone() for k, v in net.state_dict().items()}},
    os.path.join(sys.argv[1], f"rank{rank}-of{world}.pt"),
)
dist.destroy_process_group()
"""


# The recipe's three ResNet-18 networks at a small size: each rank runs its half of one global batch of 4 pairs in
# train mode (their BatchNorm layers synchronised when N > 1), the loss is a mean over the global batch, and the
# gradients are summed over the ranks as DDP's average of per-rank means does.
_NETWORKS_WORKER = """
import os, sys, torch
import torch.distributed as dist
from endodac_recipe.models.batching import synchronise_batch_norms
from endodac_recipe.models.lighting import AppearanceFlowNet, OpticalFlowNet
from endodac_recipe.models.pose_intrinsics import PoseIntrinsicsNet

dist.init_process_group("gloo")
rank, world = dist.get_rank(), dist.get_world_size()
torch.manual_seed(0)
nets = {"pose": PoseIntrinsicsNet(), "position": OpticalFlowNet(), "transform": AppearanceFlowNet()}
source, target = torch.rand(4, 3, 64, 64), torch.rand(4, 3, 64, 64)
src, tgt = source.chunk(world)[rank], target.chunk(world)[rank]
losses = {
    "pose": lambda out: out.T[:, :3].square().sum() + out.K[:, :2, :3].square().sum() * 1e-4,
    "position": lambda out: sum(f.square().sum() for f in out.flow),
    "transform": lambda out: sum(a.sin().sum() for a in out.appearance_flow),
}
saved = {}
for name, net in nets.items():
    net.train()
    if world > 1 and sys.argv[2] == "synchronised":
        assert synchronise_batch_norms(net) > 0
    (losses[name](net(src, tgt)) / 4).backward()
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in net.parameters()]
    for g in grads:
        dist.all_reduce(g)
    saved[name] = {"grads": grads, "state": {k: v.clone() for k, v in net.state_dict().items()}}
torch.save(saved, os.path.join(sys.argv[1], f"networks-{sys.argv[2]}-rank{rank}-of{world}.pt"))
dist.destroy_process_group()
"""


def _run(script: Path, out: Path, processes: int, *arguments: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(processes)]
    result = subprocess.run(
        [*command, str(script), str(out), *arguments], env=env, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]


def test_two_processes_equal_one_for_outputs_gradients_and_running_statistics(tmp_path: Path) -> None:
    script = tmp_path / "worker.py"
    script.write_text(_WORKER)
    _run(script, tmp_path, 1)
    _run(script, tmp_path, 2)
    one = torch.load(tmp_path / "rank0-of1.pt", weights_only=True)
    two = [torch.load(tmp_path / f"rank{r}-of2.pt", weights_only=True) for r in (0, 1)]
    torch.testing.assert_close(torch.cat([t["out"] for t in two]), one["out"], atol=1e-5, rtol=1e-5)
    # grouped: one process holds [frame 1 of samples 0-7, frame 2 of samples 0-7], rank r its 4 samples of each
    halves = [t["grouped"].chunk(2) for t in two]
    grouped = torch.cat([halves[0][0], halves[1][0], halves[0][1], halves[1][1]])
    torch.testing.assert_close(grouped, one["grouped"], atol=1e-5, rtol=1e-5)
    for rank in (0, 1):
        for g1, g2 in zip(one["grads"], two[rank]["grads"], strict=True):
            torch.testing.assert_close(g2, g1, atol=1e-5, rtol=1e-4)
        for key, value in one["state"].items():
            if value.is_floating_point() and "running" in key:
                torch.testing.assert_close(two[rank]["state"][key], value, atol=1e-5, rtol=1e-4)
    for key, value in two[0]["state"].items():  # both ranks applied the same global statistics
        assert torch.equal(two[1]["state"][key], value), key


def test_in_one_process_it_is_batch_norm_and_the_state_dict_is_unchanged() -> None:
    torch.manual_seed(1)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.BatchNorm2d(4, affine=False))
    reference = copy.deepcopy(net)
    keys = list(net.state_dict())
    assert synchronise_batch_norms(net) == 2 and isinstance(net[1], SynchronisedBatchNorm2d)
    assert list(net.state_dict()) == keys and synchronise_batch_norms(net) == 0  # already converted
    x = torch.randn(5, 3, 8, 8)
    torch.testing.assert_close(net(x), reference(x), atol=0, rtol=0)
    for a, b in zip(net.state_dict().values(), reference.state_dict().values()):
        assert torch.equal(a, b)
    net.eval(), reference.eval()
    torch.testing.assert_close(net(x), reference(x), atol=0, rtol=0)


def _norm_relative(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """||a - b|| / ||a|| over all tensors together, in float64."""
    difference = sum(float((x.double() - y.double()).square().sum()) for x, y in zip(a, b, strict=True))
    return (difference / sum(float(x.double().square().sum()) for x in a)) ** 0.5


@pytest.mark.slow  # three torchrun launches of three ResNet-18s: about 40 s on 2 cores
def test_the_recipes_resnet_networks_in_two_processes_get_one_process_gradients(tmp_path: Path) -> None:
    """Pose-Intrinsics, optical-flow and appearance-flow networks: two processes with the synchronised BatchNorm give
    the gradients and running statistics of one process over the same global batch, each network within 1e-3
    (norm-relative); with per-process statistics (plain BatchNorm) they are at least ten times further off."""
    script = tmp_path / "networks.py"
    script.write_text(_NETWORKS_WORKER)
    _run(script, tmp_path, 1, "synchronised")
    _run(script, tmp_path, 2, "synchronised")
    _run(script, tmp_path, 2, "per-process")
    one = torch.load(tmp_path / "networks-synchronised-rank0-of1.pt", weights_only=True)
    two = [torch.load(tmp_path / f"networks-synchronised-rank{r}-of2.pt", weights_only=True) for r in (0, 1)]
    plain = torch.load(tmp_path / "networks-per-process-rank0-of2.pt", weights_only=True)
    assert set(one) == {"pose", "position", "transform"}
    for name, expected in one.items():
        apart = _norm_relative(expected["grads"], plain[name]["grads"])
        for rank in (0, 1):
            error = _norm_relative(expected["grads"], two[rank][name]["grads"])
            print(f"{name} rank {rank}: synchronised {error:.1e}, per-process statistics {apart:.1e}")
            assert error < 1e-3 and 10 * error < apart, (name, rank, error, apart)
            running = [v for k, v in expected["state"].items() if "running" in k]
            got = [v for k, v in two[rank][name]["state"].items() if "running" in k]
            assert running and _norm_relative(running, got) < 1e-4, name
