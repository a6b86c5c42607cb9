"""Losses against hand-computed cases and an independent SSIM."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from endodac_recipe.objective.losses import (
    LightingTerms,
    LossWeights,
    ReprojectionTerms,
    appearance_flow_smoothness,
    edge_aware_smoothness,
    main_loss,
    main_loss_without_lighting,
    masked_mean,
    normalise_disparity,
    photometric_error,
    position_loss,
    ssim_loss,
)

C1, C2 = 0.01**2, 0.03**2
H, W = 8, 12


def _ssim_loss_loops(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """SSIM loss of two (H, W) images with explicit 3x3 windows over a reflected border."""
    xp, yp = np.pad(x, 1, mode="reflect"), np.pad(y, 1, mode="reflect")
    out = np.zeros_like(x)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a, b = xp[i : i + 3, j : j + 3].ravel(), yp[i : i + 3, j : j + 3].ravel()
            mu_a, mu_b = a.mean(), b.mean()
            var_a, var_b = ((a - mu_a) ** 2).mean(), ((b - mu_b) ** 2).mean()
            cov = ((a - mu_a) * (b - mu_b)).mean()
            ssim = (2 * mu_a * mu_b + C1) * (2 * cov + C2) / ((mu_a**2 + mu_b**2 + C1) * (var_a + var_b + C2))
            out[i, j] = np.clip((1 - ssim) / 2, 0, 1)
    return out


def _constant_pe(a: float, b: float, alpha: float = 0.85) -> float:
    """pe of two constant images: no variance, so SSIM is the luminance term only."""
    ssim = (2 * a * b + C1) / (a * a + b * b + C1)
    return alpha * (1 - ssim) / 2 + (1 - alpha) * abs(a - b)


def test_ssim_of_an_image_with_itself_is_one() -> None:
    image = torch.rand(2, 3, H, W)
    torch.testing.assert_close(ssim_loss(image, image), torch.zeros(2, 3, H, W), atol=1e-6, rtol=0)
    torch.testing.assert_close(photometric_error(image, image), torch.zeros(2, 1, H, W), atol=1e-6, rtol=0)


def test_ssim_matches_an_explicit_window_computation() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.random((4, 5)), rng.random((4, 5))
    got = ssim_loss(torch.from_numpy(x)[None, None], torch.from_numpy(y)[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, _ssim_loss_loops(x, y), rtol=1e-10, atol=1e-12)


def test_photometric_error_of_constant_images_by_hand() -> None:
    pred, target = torch.full((1, 3, 4, 5), 0.3), torch.full((1, 3, 4, 5), 0.5)
    torch.testing.assert_close(photometric_error(pred, target), torch.full((1, 1, 4, 5), _constant_pe(0.3, 0.5)))
    torch.testing.assert_close(photometric_error(pred, target, alpha=0.0), torch.full((1, 1, 4, 5), 0.2))
    with pytest.raises(ValueError, match="same shape"):
        photometric_error(pred, target[..., :4])


def test_masked_mean_by_hand() -> None:
    values = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    mask = torch.tensor([1.0, 0.0, 1.0, 0.0]).view(1, 1, 2, 2)
    torch.testing.assert_close(masked_mean(values, mask), torch.tensor(2.0))
    torch.testing.assert_close(masked_mean(values, torch.zeros_like(mask)), torch.tensor(0.0))
    two_channels = torch.cat([values, 10 * values], 1)
    torch.testing.assert_close(masked_mean(two_channels, mask), torch.tensor((1 + 3 + 10 + 30) / 4))


def test_edge_aware_smoothness_by_hand() -> None:
    disp = torch.tensor([[1.0, 2.0, 4.0], [1.0, 2.0, 4.0]]).view(1, 1, 2, 3)
    flat = torch.zeros(1, 3, 2, 3)
    # x gradients 1 and 2 in both rows, y gradients 0
    torch.testing.assert_close(edge_aware_smoothness(disp, flat), torch.tensor(1.5))
    edge = torch.zeros(1, 3, 2, 3)
    edge[..., 2] = 1.0  # an image edge between columns 1 and 2 relaxes that gradient by e^-1
    torch.testing.assert_close(edge_aware_smoothness(disp, edge), torch.tensor((1 + 2 * math.exp(-1)) / 2))


def test_normalise_disparity_has_unit_mean() -> None:
    disp = torch.rand(2, 1, H, W) * 5 + 0.1
    torch.testing.assert_close(normalise_disparity(disp).mean(dim=(2, 3)), torch.ones(2, 1))


def test_appearance_flow_smoothness_by_hand() -> None:
    flow = torch.zeros(1, 3, 2, 2)
    flow[..., 1] = 0.3  # x gradient 0.3 in both rows, y gradient 0
    target = torch.zeros(1, 3, 2, 2)
    registration = torch.zeros(1, 3, 2, 2)
    registration[..., 1, :] = 1.0  # residual edge along y only: does not touch the x term
    mask = torch.tensor([[1.0, 1.0], [0.0, 1.0]]).view(1, 1, 2, 2)
    # x term: pairs whose first pixel is (0,0) and (1,0); mask 1 and 0 -> 0.3 * 1 / 1
    torch.testing.assert_close(appearance_flow_smoothness(flow, target, registration, mask), torch.tensor(0.3))


def _lighting(refined: float, registration0: float, flow_step: float = 0.0, scales: int = 2, b: int = 1):
    mask = torch.ones(b, 1, H, W)
    mask[..., : H // 2, :] = 0.0  # half occluded: masked means of constants are unchanged
    flows = []
    for s in range(scales):
        cols = torch.arange(W >> s, dtype=torch.float32).view(1, 1, 1, W >> s)
        flow = torch.zeros(b, 2, H >> s, W >> s)
        flow[:, 1:] = cols * flow_step
        flows.append(flow)
    return LightingTerms(
        registration=[torch.full((b, 3, H, W), registration0)] + [torch.full((b, 3, H, W), refined)] * (scales - 1),
        appearance_flow=[torch.full((b, 3, H, W), 0.1) for _ in range(scales)],
        refined=[torch.full((b, 3, H, W), refined) for _ in range(scales)],
        flow=flows,
        occlusion_mask=mask,
    )


def _reprojection(value: float, disp_step: float = 0.0, scales: int = 2, sources: int = 2, b: int = 1):
    disps = []
    for s in range(scales):
        cols = torch.arange(W >> s, dtype=torch.float32).view(1, 1, 1, W >> s)
        disps.append((1.0 + disp_step * cols).expand(b, 1, H >> s, W >> s).clone())
    return ReprojectionTerms(
        target_pyramid=[torch.full((b, 3, H >> s, W >> s), 0.5) for s in range(scales)],
        disparities=disps,
        reprojected=[[torch.full((b, 3, H, W), value) for _ in range(scales)] for _ in range(sources)],
    )


def _ramp_smoothness(step: float, width: int) -> float:
    """S of 1 + step * x over `width` columns on a flat image, after mean normalisation."""
    return step / (1.0 + step * (width - 1) / 2)


def test_main_loss_is_zero_when_everything_agrees() -> None:
    out = main_loss(_reprojection(0.5), [_lighting(0.5, 0.5)] * 2)
    torch.testing.assert_close(out.total, torch.tensor(0.0), atol=1e-7, rtol=0)


def test_main_loss_terms_by_hand() -> None:
    weights = LossWeights(disparity_smoothness=0.5)
    out = main_loss(_reprojection(0.3, disp_step=0.1), [_lighting(0.5, 0.7)] * 2, weights)
    torch.testing.assert_close(out.reprojection, torch.tensor(_constant_pe(0.3, 0.5)))
    torch.testing.assert_close(out.transform_constraint, torch.tensor(0.01 * 0.2))
    torch.testing.assert_close(out.transform_smoothness, torch.tensor(0.0))
    expected_ds = 0.5 * (_ramp_smoothness(0.1, W) + _ramp_smoothness(0.1, W // 2) / 2) / 2
    torch.testing.assert_close(out.disparity_smoothness, torch.tensor(expected_ds))
    terms = out.reprojection + out.transform_constraint + out.transform_smoothness + out.disparity_smoothness
    torch.testing.assert_close(out.total, terms)
    torch.testing.assert_close(out.total, torch.stack(out.per_scale).mean())
    assert set(out.scalars()) == {
        "loss/total",
        "loss/scale_0",
        "loss/scale_1",
        "loss/reprojection",
        "loss/disparity_smoothness",
        "loss/transform_constraint",
        "loss/transform_smoothness",
    }


def test_main_loss_gradients_skip_the_registration() -> None:
    reprojection = _reprojection(0.3)
    terms = _lighting(0.5, 0.7)
    leaves = {
        "refined": [t.requires_grad_() for t in terms.refined],
        "registration": [t.requires_grad_() for t in terms.registration],
        "appearance_flow": [t.requires_grad_() for t in terms.appearance_flow],
        "reprojected": [t.requires_grad_() for t in reprojection.reprojected[0]],
    }
    main_loss(reprojection, [terms, terms]).total.backward()
    assert all(t.grad is None for t in leaves["registration"])
    for name in ("refined", "reprojected"):
        assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in leaves[name]), name
    assert all(t.grad is not None for t in leaves["appearance_flow"])


def test_registration_only_appearance_flow_loss_keeps_the_value_and_stops_the_photometric_gradient() -> None:
    reprojection, terms = _reprojection(0.3), _lighting(0.5, 0.7)
    full = main_loss(reprojection, [terms, terms])
    leaves = [t.requires_grad_() for t in terms.refined]
    reconstructions = [t.requires_grad_() for t in reprojection.reprojected[0]]
    only = main_loss(reprojection, [terms, terms], appearance_flow_loss="registration")
    torch.testing.assert_close(only.total, full.total)  # the same value: only the gradient path differs
    (only.reprojection).backward(retain_graph=True)
    assert all(t.grad is None for t in leaves), "the photometric term must not reach the refined target"
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in reconstructions)  # it moves the depth
    only.transform_constraint.backward()
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in leaves)  # the constraint still does


def test_main_loss_without_lighting_by_hand() -> None:
    out = main_loss_without_lighting(_reprojection(0.3, disp_step=0.2))
    torch.testing.assert_close(out.reprojection, torch.tensor(_constant_pe(0.3, 0.5)))
    expected_ds = 1e-3 * (_ramp_smoothness(0.2, W) + _ramp_smoothness(0.2, W // 2) / 2) / 2
    torch.testing.assert_close(out.disparity_smoothness, torch.tensor(expected_ds))
    torch.testing.assert_close(out.total, out.reprojection + out.disparity_smoothness)
    assert out.transform_constraint is None and "loss/transform_constraint" not in out.scalars()


def test_position_loss_by_hand_and_its_gradients() -> None:
    terms = _lighting(0.5, 0.2, flow_step=0.5)
    for t in (*terms.registration, *terms.refined, *terms.flow):
        t.requires_grad_()
    pyramid = _reprojection(0.5).target_pyramid
    out = position_loss(pyramid, [terms, terms])
    # registration: scale 0 compares W^0 = 0.2 with R = 0.5, scale 1 compares 0.5 with 0.5
    torch.testing.assert_close(out.registration, torch.tensor(_constant_pe(0.2, 0.5) / 2))
    # raw flow: x gradient 0.5 in one of two channels, no normalisation -> S = 0.25 at every scale
    torch.testing.assert_close(out.flow_smoothness, torch.tensor(1e-3 * (0.25 + 0.25 / 2) / 2))
    torch.testing.assert_close(out.total, out.registration + out.flow_smoothness)
    out.total.backward()
    assert all(t.grad is None for t in terms.refined)
    assert terms.registration[0].grad is not None and terms.flow[0].grad is not None


def test_loss_inputs_are_validated() -> None:
    with pytest.raises(ValueError, match="scales"):
        main_loss(_reprojection(0.5), [_lighting(0.5, 0.5, scales=1)] * 2)
    with pytest.raises(ValueError, match="2 reprojected source frames"):
        main_loss(_reprojection(0.5), [_lighting(0.5, 0.5)])
    with pytest.raises(ValueError, match="disparities\\[1\\]"):
        ReprojectionTerms(
            target_pyramid=[torch.zeros(1, 3, H, W), torch.zeros(1, 3, H // 2, W // 2)],
            disparities=[torch.zeros(1, 1, H, W), torch.zeros(1, 1, H, W)],
            reprojected=[[torch.zeros(1, 3, H, W)] * 2],
        )
    with pytest.raises(ValueError, match="occlusion_mask"):
        LightingTerms(
            registration=[torch.zeros(1, 3, H, W)],
            appearance_flow=[torch.zeros(1, 3, H, W)],
            refined=[torch.zeros(1, 3, H, W)],
            flow=[torch.zeros(1, 2, H, W)],
            occlusion_mask=torch.zeros(1, H, W),
        )
    with pytest.raises(ValueError, match="ssim_alpha"):
        LossWeights(ssim_alpha=1.5)


def test_photometric_error_is_float32_under_autocast() -> None:
    pred, target = torch.rand(1, 3, H, W), torch.rand(1, 3, H, W)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        error = photometric_error(pred.bfloat16(), target.bfloat16())
    assert error.dtype == torch.float32
    torch.testing.assert_close(error, photometric_error(pred.bfloat16().float(), target.bfloat16().float()))


def test_minimum_reprojection_and_auto_masking_against_hand_computed_values() -> None:
    # L1 only (ssim weight 0), no smoothness: the photometric term is the mean absolute difference to a 0 target.
    # Source 0 reprojects to 0.2 everywhere; source 1 to 0.1 on the left half, 0.5 on the right. Unwarped, source 0
    # is 0.12 off everywhere and source 1 0.3.
    h, w = 4, 6
    target = torch.zeros(1, 3, h, w)
    first = torch.full((1, 3, h, w), 0.2)
    second = torch.full((1, 3, h, w), 0.5)
    second[..., : w // 2] = 0.1
    terms = ReprojectionTerms(
        target_pyramid=(target,),
        disparities=(torch.rand(1, 1, h, w),),
        reprojected=((first,), (second,)),
        sources=(torch.full((1, 3, h, w), 0.12), torch.full((1, 3, h, w), 0.3)),
    )
    weights = LossWeights(ssim_alpha=0.0, disparity_smoothness=0.0)

    def loss(**options) -> float:
        return main_loss_without_lighting(terms, weights, **options).reprojection.item()

    assert loss() == pytest.approx((0.2 + 0.3) / 2)  # EndoDAC: the mean over sources
    assert loss(combine="min") == pytest.approx((0.1 + 0.2) / 2)  # monodepth2's per-pixel minimum
    # auto-masking, per source: source 0 (0.2 against 0.12 unwarped) is left out everywhere; source 1 keeps its
    # left half (0.1 < 0.3), not its right (0.5): the mean of (0, 0.1)
    assert loss(auto_mask=True) == pytest.approx(0.05, abs=1e-6)
    # with the minimum: 0.1 beats the best unwarped 0.12 on the left, 0.2 does not on the right
    assert loss(combine="min", auto_mask=True) == pytest.approx(0.1, abs=1e-6)
    with pytest.raises(ValueError, match="unwarped sources"):
        main_loss_without_lighting(
            ReprojectionTerms((target,), (torch.rand(1, 1, h, w),), ((first,),)), weights, auto_mask=True
        )


def test_reconstructions_at_their_scale_are_compared_there_by_hand() -> None:
    """``--multiscale-loss downsampled`` (monodepth v1): the training step hands over Î_f^s at the scale's resolution
    and the loss compares it there: with the target's pyramid level (no lighting), with the refined target and the
    mask resized to it (lighting); L1 only, so every number is by hand."""
    rng = np.random.default_rng(0)
    pyramid = [rng.random((1, 3, H >> s, W >> s), dtype=np.float32) for s in range(2)]
    warped = [[rng.random((1, 3, H >> s, W >> s), dtype=np.float32) for s in range(2)] for _ in range(2)]
    terms = ReprojectionTerms(
        target_pyramid=[torch.from_numpy(x) for x in pyramid],
        disparities=[torch.ones(1, 1, H >> s, W >> s) for s in range(2)],
        reprojected=[[torch.from_numpy(x) for x in per_scale] for per_scale in warped],
    )
    weights = LossWeights(ssim_alpha=0.0, disparity_smoothness=0.0)
    out = main_loss_without_lighting(terms, weights)
    by_hand = np.mean([np.mean([np.abs(w_[s] - pyramid[s]).mean() for w_ in warped]) for s in range(2)])
    assert out.reprojection.item() == pytest.approx(by_hand, rel=1e-5)
    # with the lighting modules: a uniform refined target c, the mask resized to each scale
    c = 0.4
    lighting = LightingTerms(
        registration=[torch.full((1, 3, H, W), c)] * 2,
        appearance_flow=[torch.zeros(1, 3, H, W)] * 2,
        refined=[torch.full((1, 3, H, W), c)] * 2,
        flow=[torch.zeros(1, 2, H, W), torch.zeros(1, 2, H // 2, W // 2)],
        occlusion_mask=torch.ones(1, 1, H, W),
    )
    out = main_loss(terms, [lighting, lighting], weights)
    by_hand = np.mean([np.mean([np.abs(w_[s] - c).mean() for w_ in warped]) for s in range(2)])
    assert out.reprojection.item() == pytest.approx(by_hand, rel=1e-5)
    # an occluded left half (columns 0-5 of 12): at scale 1 the mask is the antialiased bilinear filter's, a triangle
    # over 4 columns, weights 1/8, 3/8, 3/8, 1/8: columns 0-5 of 6 get 0, 0, 1/8, 7/8, 1, 1
    mask = torch.ones(1, 1, H, W)
    mask[..., : W // 2] = 0.0
    occluded = dataclasses.replace(lighting, occlusion_mask=mask)
    scale1 = main_loss(terms, [occluded, occluded], weights).per_scale[1].item()
    weight = np.array([0, 0, 1 / 8, 7 / 8, 1, 1])
    errors = [np.abs(w_[1][0] - c).mean(0) for w_ in warped]  # (H/2, W/2) per source
    by_hand = np.mean([(e * weight).sum() / (weight.sum() * e.shape[0]) for e in errors])
    assert scale1 == pytest.approx(by_hand, rel=1e-5)
    # at every scale a resized full-resolution image is the image pyramid's level (halved again and again)
    from endodac_recipe.objective.losses import _resized
    from endodac_recipe.training.system import image_pyramid

    image = torch.rand(2, 3, 32, 48, generator=torch.Generator().manual_seed(1))
    for s, level in enumerate(image_pyramid(image, 4)):
        torch.testing.assert_close(_resized(image, level), level, rtol=0, atol=0)
    with pytest.raises(ValueError, match="at the frame's resolution"):
        ReprojectionTerms(
            target_pyramid=terms.target_pyramid,
            disparities=terms.disparities,
            reprojected=[[torch.zeros(1, 3, H, W), torch.zeros(1, 3, H // 2, W // 2)], [torch.zeros(1, 3, H, W)] * 2],
        )
