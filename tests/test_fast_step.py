"""The batched training step (the package's only one) computes what the per-frame step computes.

The per-frame step is the reference in ``tests/per_frame_reference.py`` (one pose and lighting call per source
frame, NCHW). Both paths start from the same weights and take one full step (flow stage, its backward and AdamW step,
main stage, its backward) on the same tiny float32 batch. Losses, every gradient and the BatchNorm running
statistics must agree: losses within rtol 1e-4, running statistics within rtol 1e-4 / atol 1e-6, each
gradient tensor within a relative error ||g_fast - g_plain|| / ||g_plain|| <= 1e-3 on the batched NCHW path
and <= 2e-2 on the default channels-last path (oneDNN's channels-last kernels round differently: up to
~1.4e-2 measured). The optical-flow heads start at std 1e-5: every gradient that reaches the lighting
networks' encoders passes through them, and from that start it is mostly float32 cancellation (7.5e-3 apart
between the two paths, up to ~1.4e-1 off a float64 run of the same step), so no bound on it tests anything.
The test therefore draws the two lighting networks' heads at std 1e-2 (:func:`_wake_lighting_heads`): their
gradients then agree to ~1e-5 and meet the same bound as DepthNet's and the pose net's (~3e-4 on the NCHW
path). A wrong BatchNorm grouping or frame order gives errors of order 1.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from endodac_recipe.config import quickstart_config
from endodac_recipe.data.samples import TrainBatch
from endodac_recipe.models.batching import GroupedBatchNorm, apply_running_stats
from endodac_recipe.training.checkpoint import check_resumed_config
from endodac_recipe.training.optimisers import build_optimizers, fused_adamw_runs_on
from endodac_recipe.training.system import build_system
from per_frame_reference import PerFrameSystem, per_frame

#: The two lighting networks' parameter prefixes.
LIGHTING = ("position.", "transform.")


def _wake_lighting_heads(system: nn.Module) -> None:
    """Draw the lighting networks' output heads at std 1e-2 (their near-zero start gives cancellation gradients)."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for name, p in system.named_parameters():
            if name.startswith(LIGHTING) and ".heads." in name:
                p.copy_(1e-2 * torch.randn(p.shape, generator=g))


def _batch(b: int = 2, h: int = 64, w: int = 96, frame_ids: tuple[int, ...] = (0, -1, 1)) -> TrainBatch:
    g = torch.Generator().manual_seed(7)
    color = torch.rand(b, len(frame_ids), 3, h, w, generator=g)
    jitter = (color * (0.8 + 0.4 * torch.rand(b, 1, 3, 1, 1, generator=g))).clamp(0, 1)
    K = torch.tensor([[0.82 * w, 0, 0.5 * w, 0], [0, 1.02 * h, 0.5 * h, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    K = K.expand(b, 4, 4, 4).clone()
    return TrainBatch(
        frame_ids=frame_ids,
        color=color,
        color_aug=jitter,
        K=K,
        inv_K=torch.linalg.inv(K),
        intrinsics_known=True,
        index=torch.arange(b),
        names=[""] * b,
    )


def _step(system, config, batch):
    main_opt, flow_opt = build_optimizers(system, config.optimisation)
    record = {}
    if system.lighting:
        system.set_stage_modes("flow")
        out = system(batch, "flow")
        flow_opt.zero_grad(set_to_none=True)
        out.loss.backward()
        record["flow_loss"] = out.breakdown.scalars()
        record["flow_grads"] = {n: p.grad.clone() for n, p in system.named_parameters() if p.grad is not None}
        flow_opt.step()
    system.set_stage_modes("main")
    out = system(batch, "main")
    main_opt.zero_grad(set_to_none=True)
    out.loss.backward()
    record["main_loss"] = out.breakdown.scalars()
    record["main_grads"] = {n: p.grad.clone() for n, p in system.named_parameters() if p.grad is not None}
    record["K"] = out.K
    record["buffers"] = {n: b.clone() for n, b in system.named_buffers() if "running" in n or "num_batches" in n}
    return record


def _close(a: torch.Tensor, b: torch.Tensor, name: str, tolerance: float = 1e-3) -> None:
    error = float((b.double() - a.double()).norm() / a.double().norm().clamp_min(1e-30))
    assert error <= tolerance, f"{name}: relative error {error:.2e} > {tolerance:.0e}"
    assert b.shape == a.shape


@pytest.mark.parametrize(
    "lighting, intrinsics, channels_last",
    [(True, "learn", True), (True, "learn", False), (False, "given", True)],
)
def test_batched_step_equals_per_frame_step(tmp_path, lighting: bool, intrinsics: str, channels_last: bool) -> None:
    config = quickstart_config(
        output_dir=str(tmp_path / "run"),
        height=64,
        width=96,
        batch_size=2,
        lighting=lighting,
        intrinsics=intrinsics,
        warmup_steps=0,
    )
    plain = per_frame(build_system(config, channels_last=False))
    _wake_lighting_heads(plain)
    fast = build_system(config) if channels_last else build_system(config, channels_last=False)
    fast.load_state_dict(plain.state_dict())
    assert not isinstance(fast, PerFrameSystem) and isinstance(plain, PerFrameSystem)
    assert fast.channels_last == channels_last
    tolerance = 2e-2 if channels_last else 1e-3
    batch = _batch()
    expected, got = _step(plain, config, batch), _step(fast, config, batch)
    for stage in ("flow_loss", "main_loss") if lighting else ("main_loss",):
        assert expected[stage].keys() == got[stage].keys()
        for key, value in expected[stage].items():
            assert got[stage][key] == pytest.approx(value, rel=1e-4, abs=1e-7), f"{stage} {key}"
    for stage in ("flow_grads", "main_grads") if lighting else ("main_grads",):
        assert expected[stage].keys() == got[stage].keys() and expected[stage]
        for name, grad in expected[stage].items():
            _close(grad, got[stage][name], name, tolerance)
    for name, value in expected["buffers"].items():
        if value.is_floating_point():
            # Norm-relative, as the gradients: elementwise, a running mean's near-zero channels (~1e-3) move by
            # ~1e-6 with the CPU's kernels (AMD EPYC, 2026-12-24: one of 512 at 1.2e-6), while every buffer stays
            # within 6e-6 of the per-frame path norm-relative; a wrong BatchNorm grouping is order 1.
            _close(value, got["buffers"][name], name, 1e-4)
        else:
            assert torch.equal(got["buffers"][name], value), name
    _close(expected["K"], got["K"], "K", tolerance)


def test_grouped_batch_norm_equals_one_call_per_group() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.BatchNorm2d(4, momentum=None)).train()
    reference = copy.deepcopy(net)
    chunks = [torch.randn(2, 3, 8, 8) * (i + 1) + i for i in range(3)]
    expected = torch.cat([reference(c) for c in chunks])
    with GroupedBatchNorm(net, 3) as stats:
        got = net(torch.cat(chunks))
    # running statistics wait for apply_running_stats, so they are untouched here
    assert torch.equal(net[1].running_mean, torch.zeros(4)) and int(net[1].num_batches_tracked) == 0
    apply_running_stats([stats.chunk_stats(i) for i in range(3)])
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    for mine, theirs in zip(net.buffers(), reference.buffers()):
        torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-6)
    assert not any("forward" in vars(m) for m in net.modules())  # the patch is removed on exit
    with pytest.raises(ValueError, match="equal groups"), GroupedBatchNorm(net, 4):
        net(torch.cat(chunks))


def test_the_fast_system_keeps_its_convolution_weights_channels_last(tmp_path) -> None:
    config = quickstart_config(output_dir=str(tmp_path), height=64, width=96, batch_size=2, lighting=True)
    fast, plain = build_system(config), build_system(config, channels_last=False)
    for system, layout in ((fast, torch.channels_last), (plain, torch.contiguous_format)):
        for net in (system.pose, system.position, system.transform):
            weights = [m.weight for m in net.modules() if isinstance(m, nn.Conv2d)]
            assert weights and all(w.is_contiguous(memory_format=layout) for w in weights)
    # the weights themselves are the same numbers in either layout
    for (name, a), b in zip(plain.state_dict().items(), fast.state_dict().values()):
        assert torch.equal(a, b), name


def _layout(t: torch.Tensor) -> list[tuple[int, int]]:
    """(size, stride) of the dimensions longer than 1: what decides where each element lies in memory."""
    return [(n, st) for n, st in zip(t.shape, t.stride()) if n > 1]


def test_build_optimizers_are_fused_and_update_as_the_per_tensor_loop(tmp_path) -> None:
    """The fused AdamW kernel takes the same step as torch's per-tensor loop (float32 rounding), on the
    gradients a real step gives: autograd returns each gradient in its parameter's layout, channels-last
    included, which the fused kernel needs (torch 2.14's CPU kernel silently mis-pairs elements otherwise)."""
    config = quickstart_config(output_dir=str(tmp_path), height=64, width=96, batch_size=2, lighting=True)
    system = build_system(config)
    main_opt, flow_opt = build_optimizers(system, config.optimisation)
    fused = True if fused_adamw_runs_on(torch.device("cpu")) else None  # torch < 2.4 has no CPU kernel
    assert main_opt.defaults["fused"] is fused and flow_opt.defaults["fused"] is fused
    # decided from the device the parameters will train on, not from where they are when built
    assert all(
        opt.defaults["fused"] is None for opt in build_optimizers(system, config.optimisation, torch.device("xla"))
    )
    batch = _batch()
    for stage, opt in (("flow", flow_opt), ("main", main_opt)):
        params = opt.param_groups[0]["params"]
        copies = [nn.Parameter(p.detach().clone()) for p in params]
        group = opt.param_groups[0]
        loop = torch.optim.AdamW(copies, lr=group["lr"], weight_decay=group["weight_decay"], foreach=False)
        for _ in range(2):
            system.set_stage_modes(stage)
            opt.zero_grad(set_to_none=True)
            system(batch, stage).loss.backward()
            for p, q in zip(params, copies):
                assert p.grad is None or _layout(p.grad) == _layout(p)
                q.grad = None if p.grad is None else p.grad.clone()
            start = [p.detach().clone() for p in params]
            opt.step(), loop.step()
            assert not all(torch.equal(p, s) for p, s in zip(params, start)), stage
            for p, q in zip(params, copies):
                torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("adapter", ["dvlora", "full"])
def test_decoder_lr_gives_the_four_decoders_a_group_of_their_own(tmp_path, adapter: str) -> None:
    """``--decoder-lr``: the decoders conv_depth_1..4 (PEFT's trained copies, or the modules themselves in full
    fine-tuning) and nothing else step at their own rate; without it there is one group, as before."""
    options = dict(output_dir=str(tmp_path), height=64, width=96, batch_size=2, lighting=False, adapter=adapter)
    config = quickstart_config(**options, lr=1e-5, weight_decay=0.0, warmup_steps=10, decoder_lr=0.0)
    system = build_system(config)
    assert len(build_optimizers(system, config.optimisation)[0].param_groups) == 1
    config = config.with_options(decoder_lr=1e-3)
    main_opt, _ = build_optimizers(system, config.optimisation)
    names = {id(p): n for n, p in system.named_parameters()}
    expected = {n for n, p in system.named_parameters() if p.requires_grad and "depth_head.conv_depth_" in n}
    assert len(main_opt.param_groups) == 2 and expected
    others, decoders = main_opt.param_groups
    assert {names[id(p)] for p in decoders["params"]} == expected and decoders["lr"] == 1e-3 and others["lr"] == 1e-5
    assert not any("conv_depth_" in names[id(p)] for p in others["params"])
    before = {n: p.detach().clone() for n, p in system.named_parameters()}
    system.set_stage_modes("main")
    main_opt.zero_grad(set_to_none=True)
    system(_batch(), "main").loss.backward()
    main_opt.step()
    # Adam's first step moves each element by lr * |g| / (|g| + eps): at most lr, close to it where |g| >> eps
    # (the 2 % allow for float32 rounding of the difference on weights of order 1)
    moved = {n: float((p.detach() - before[n]).abs().max()) for n, p in system.named_parameters()}
    decoder_moves = [moved[n] for n in expected]
    other_moves = [moved[names[id(p)]] for p in others["params"]]
    assert 0.5e-3 < max(decoder_moves) <= 1.02e-3
    assert 0 < max(other_moves) <= 1.02e-5


def test_a_changed_decoder_lr_does_not_resume_and_an_older_checkpoint_has_none(tmp_path) -> None:
    config = quickstart_config(output_dir=str(tmp_path), decoder_lr=1e-6)
    with pytest.raises(ValueError, match=r"decoder_lr: 0\.0 -> 1e-06"):
        check_resumed_config(config.with_options(decoder_lr=0.0).flat(), config, tmp_path / "checkpoint")
    older = {k: v for k, v in config.flat().items() if k != "decoder_lr"}  # written before the option existed
    check_resumed_config(older, config.with_options(decoder_lr=0.0), tmp_path / "checkpoint")


def test_the_layout_is_chosen_by_device_and_input_size(tmp_path) -> None:
    """Channels-last where it was measured faster (a CPU at 128x160, the quickstart's earlier size; CUDA), NCHW on
    a CPU at the paper's 256x320 (its channels-last weight gradients are slower there); an explicit choice wins."""
    config = quickstart_config(output_dir=str(tmp_path), lighting=True, height=128, width=160)
    paper_size = config.with_options(height=256, width=320)
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert build_system(config).channels_last and build_system(config, device=cpu).channels_last
    assert not build_system(paper_size).channels_last
    assert build_system(paper_size, device=cuda).channels_last  # decided for the device; built on the CPU
    assert build_system(paper_size, channels_last=True).channels_last
    assert not build_system(config, channels_last=False).channels_last
    assert not build_system(config, device=torch.device("meta")).channels_last
    weights = [m.weight for m in build_system(paper_size).pose.modules() if isinstance(m, nn.Conv2d)]
    assert weights and all(w.is_contiguous() for w in weights)


def test_turning_the_intrinsics_verdict_off_or_on_resumes(tmp_path) -> None:
    # the verdict runs after the last step: it changes nothing that trains, so either way the run continues
    config = quickstart_config(output_dir=str(tmp_path))
    check_resumed_config(config.flat(), config.with_options(intrinsics_verdict=False), tmp_path / "checkpoint")
    older = {k: v for k, v in config.flat().items() if k != "intrinsics_verdict"}  # written before the option
    check_resumed_config(older, config.with_options(intrinsics_verdict=False), tmp_path / "checkpoint")
    with pytest.raises(ValueError, match=r"rank: 4 -> 8"):  # and a change that does train is still refused
        check_resumed_config(config.flat(), config.with_options(rank=8), tmp_path / "checkpoint")


@pytest.mark.parametrize("lighting", [False, True])
def test_multiscale_loss_reaches_the_step_and_changes_only_the_coarse_scales(tmp_path, lighting: bool) -> None:
    """``--multiscale-loss downsampled``: the same networks on the same batch give the same scale-0 loss and another
    loss at the coarser scales (their photometric error taken on the downsampled frames); a resume refuses it."""
    config = quickstart_config(output_dir=str(tmp_path), height=64, width=96, batch_size=2, lighting=lighting)
    system = build_system(config)
    assert system.multiscale_loss == "upsampled"
    system.set_stage_modes("main")
    torch.manual_seed(0)
    upsampled = system(_batch(), "main").breakdown.per_scale
    system.multiscale_loss = "downsampled"
    torch.manual_seed(0)
    downsampled = system(_batch(), "main").breakdown.per_scale
    torch.testing.assert_close(downsampled[0], upsampled[0])
    assert all(not torch.allclose(d, u) for d, u in zip(downsampled[1:], upsampled[1:]))
    assert build_system(config.with_options(multiscale_loss="downsampled")).multiscale_loss == "downsampled"
    with pytest.raises(ValueError, match=r"multiscale_loss: 'upsampled' -> 'downsampled'"):
        check_resumed_config(config.flat(), config.with_options(multiscale_loss="downsampled"), tmp_path / "checkpoint")


def test_the_coarse_scales_warp_what_the_frame_warps(tmp_path) -> None:
    """``--multiscale-loss downsampled``: scale s warps the source downsampled to it with K / 2^s; on a smooth image
    and a sideways camera over a flat scene that is the full-resolution warp downsampled (a shift of n pixels is
    n / 2^s there), to the pyramid filter's blur of the warp's border."""
    from endodac_recipe.training.system import image_pyramid

    config = quickstart_config(output_dir=str(tmp_path), height=64, width=96, lighting=False)
    system = build_system(config.with_options(multiscale_loss="downsampled"))
    ys, xs = torch.meshgrid(torch.linspace(0, 1, 64), torch.linspace(0, 1, 96), indexing="ij")
    smooth = torch.stack([torch.sin(3 * xs + 1), torch.cos(2 * ys + 3 * xs), torch.sin(4 * ys)])[None] * 0.4 + 0.5
    K = torch.tensor([[[0.8 * 96, 0, 48.0, 0], [0, 0.8 * 64, 32.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.1  # at depth 10: 0.8 * 96 * 0.1 / 10 = 0.77 px at the frame, 0.1 px at scale 3
    depths = [torch.full((1, 1, 64 >> s, 96 >> s), 10.0) for s in range(4)]
    coarse = system._warps(smooth, depths, K, torch.linalg.inv(K), T, 1)
    system.multiscale_loss = "upsampled"
    full = system._warps(smooth, [torch.full((1, 1, 64, 96), 10.0)], K, torch.linalg.inv(K), T, 1)[0]
    for s, (got, want) in enumerate(zip(coarse, image_pyramid(full, 4))):
        assert got.shape == want.shape == (1, 3, 64 >> s, 96 >> s)
        inner = (slice(None), slice(None), slice(1, -1), slice(1, -1))  # the border: clamped differently per size
        assert (got - want)[inner].abs().max() < 0.01, s
    # and the shift is there: without it each scale differs from its warp by more
    still = image_pyramid(smooth, 4)
    assert all(
        (c - w)[inner].abs().max() < (w - s_)[inner].abs().max()
        for c, w, s_ in zip(coarse, image_pyramid(full, 4), still)
    )
