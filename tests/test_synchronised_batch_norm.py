"""SynchronisedBatchNorm2d: N processes with one global batch normalise, back-propagate and track like one process."""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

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


def _run(script: Path, out: Path, processes: int) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(processes)]
    result = subprocess.run([*command, str(script), str(out)], env=env, capture_output=True, text=True, timeout=300)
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
