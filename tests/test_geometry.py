"""Geometry against hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from endodac_recipe.objective.geometry import (
    axis_angle_to_matrix,
    backproject,
    check_shape,
    disp_to_depth,
    flow_warp,
    intrinsics_matrix,
    invert_intrinsics,
    occlusion_mask_from_flow,
    project,
    transformation_from_parameters,
    translation_matrix,
    warp_image,
)

H, W = 12, 16


def _camera(b: int = 1, fx: float = 20.0, fy: float = 24.0, cx: float = 7.5, cy: float = 5.5):
    K = intrinsics_matrix(torch.tensor([[fx, fy]] * b), torch.tensor([[cx, cy]] * b))
    return K, invert_intrinsics(K)


def test_disp_to_depth_end_points_and_midpoint() -> None:
    disp = torch.tensor([0.0, 1.0, 0.5])
    scaled, depth = disp_to_depth(disp, 0.1, 150.0)
    expected_mid = 1 / 150 + (10 - 1 / 150) * 0.5
    torch.testing.assert_close(scaled, torch.tensor([1 / 150, 10.0, expected_mid]))
    torch.testing.assert_close(depth, torch.tensor([150.0, 0.1, 1 / expected_mid]))
    with pytest.raises(ValueError, match="min_depth"):
        disp_to_depth(disp, 2.0, 1.0)


def test_intrinsics_inverse_is_exact() -> None:
    K, inv_K = _camera(b=2)
    torch.testing.assert_close(K @ inv_K, torch.eye(4).expand(2, 4, 4))
    torch.testing.assert_close(inv_K, torch.linalg.inv(K))


def test_backproject_pixel_by_hand() -> None:
    K, inv_K = _camera()
    depth = torch.full((1, 1, H, W), 3.0)
    points = backproject(depth, inv_K)
    assert points.shape == (1, 4, H * W)
    u, v = 10, 4  # row-major index v * W + u
    expected = torch.tensor([3.0 * (u - 7.5) / 20.0, 3.0 * (v - 5.5) / 24.0, 3.0, 1.0])
    torch.testing.assert_close(points[0, :, v * W + u], expected)


def test_project_point_by_hand() -> None:
    K, _ = _camera()
    points = torch.zeros(1, 4, H * W)
    points[0, :, 0] = torch.tensor([1.0, 2.0, 4.0, 1.0])
    grid = project(points, K, torch.eye(4)[None], H, W)
    assert grid.shape == (1, H, W, 2)
    u = 20.0 * 1.0 / 4.0 + 7.5
    v = 24.0 * 2.0 / 4.0 + 5.5
    torch.testing.assert_close(grid[0, 0, 0], torch.tensor([2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1]))


def test_backproject_then_project_is_the_identity_grid() -> None:
    K, inv_K = _camera(b=2)
    depth = torch.rand(2, 1, H, W) + 0.5
    grid = project(backproject(depth, inv_K), K, torch.eye(4).expand(2, 4, 4), H, W)
    xs = torch.linspace(-1, 1, W).view(1, 1, W).expand(2, H, W)
    ys = torch.linspace(-1, 1, H).view(1, H, 1).expand(2, H, W)
    torch.testing.assert_close(grid, torch.stack([xs, ys], -1), atol=1e-5, rtol=0)


def test_axis_angle_90_degrees_about_z() -> None:
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))
    expected = torch.tensor([[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    torch.testing.assert_close(R[0], expected, atol=1e-6, rtol=0)


def test_axis_angle_matches_matrix_exponential() -> None:
    torch.manual_seed(0)
    w = torch.randn(5, 1, 3, dtype=torch.float64)
    x, y, z = w[:, 0].unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )
    R = axis_angle_to_matrix(w)
    torch.testing.assert_close(R[:, :3, :3], torch.linalg.matrix_exp(skew), atol=1e-6, rtol=0)
    torch.testing.assert_close(R[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(5, 4))
    torch.testing.assert_close(axis_angle_to_matrix(w[:, 0]), R)  # (B, 3) accepted too
    torch.testing.assert_close(axis_angle_to_matrix(torch.zeros(1, 3)), torch.eye(4)[None])


def test_transformation_rotates_then_translates_and_inverts() -> None:
    torch.manual_seed(1)
    w, t = torch.randn(3, 1, 3, dtype=torch.float64), torch.randn(3, 1, 3, dtype=torch.float64)
    M = transformation_from_parameters(w, t)
    R = axis_angle_to_matrix(w)
    p = torch.randn(3, 3, dtype=torch.float64)
    p_h = torch.cat([p, torch.ones(3, 1, dtype=torch.float64)], 1).unsqueeze(-1)
    expected = (R[:, :3, :3] @ p.unsqueeze(-1)).squeeze(-1) + t[:, 0]
    torch.testing.assert_close((M @ p_h)[:, :3, 0], expected)
    torch.testing.assert_close(M, translation_matrix(t) @ R)
    M_inv = transformation_from_parameters(w, t, invert=True)
    # the reference's 1e-7 guard on |w| makes R orthogonal to ~1e-7, not to float64 precision
    torch.testing.assert_close(M @ M_inv, torch.eye(4, dtype=torch.float64).expand(3, 4, 4), atol=1e-6, rtol=0)


def test_identity_pose_warps_an_image_to_itself() -> None:
    torch.manual_seed(2)
    K, inv_K = _camera(b=2)
    source = torch.rand(2, 3, H, W)
    depth = torch.rand(2, 1, H, W) + 0.5
    warped, valid = warp_image(source, depth, K, inv_K, torch.eye(4).expand(2, 4, 4))
    torch.testing.assert_close(warped, source, atol=1e-5, rtol=0)
    assert torch.all(valid == 1)


def test_translation_of_a_fronto_parallel_plane_shifts_by_f_t_over_z() -> None:
    fx, fy, Z = 20.0, 24.0, 5.0
    K, inv_K = _camera(fx=fx, fy=fy)
    depth = torch.full((1, 1, H, W), Z)
    cols = torch.arange(W, dtype=torch.float32).view(1, 1, 1, W).expand(1, 1, H, W)
    rows = torch.arange(H, dtype=torch.float32).view(1, 1, H, 1).expand(1, 1, H, W)
    source = torch.cat([cols, rows, cols * rows], 1)
    tx, ty = 0.5, -0.25  # du = fx tx / Z = 2 px, dv = fy ty / Z = -1.2 px
    T = translation_matrix(torch.tensor([[tx, ty, 0.0]]))
    warped, valid = warp_image(source, depth, K, inv_K, T)
    du, dv = fx * tx / Z, fy * ty / Z
    inside = (cols + du <= W - 1) & (rows + dv >= 0)
    torch.testing.assert_close(warped[:, 0][inside[:, 0]], (cols + du)[inside], atol=1e-4, rtol=0)
    torch.testing.assert_close(warped[:, 1][inside[:, 0]], (rows + dv)[inside], atol=1e-4, rtol=0)
    torch.testing.assert_close(warped[:, 2][inside[:, 0]], ((cols + du) * (rows + dv))[inside], atol=1e-3, rtol=0)
    assert torch.equal(valid.bool(), inside)
    # an integer shift moves the pixels exactly
    T2 = translation_matrix(torch.tensor([[tx, 0.0, 0.0]]))
    image = torch.rand(1, 3, H, W)
    shifted, _ = warp_image(image, depth, K, inv_K, T2)
    torch.testing.assert_close(shifted[..., : W - 2], image[..., 2:], atol=1e-5, rtol=0)


def test_warp_gradients_reach_depth_and_pose() -> None:
    K, inv_K = _camera()
    depth = (torch.rand(1, 1, H, W) + 1).requires_grad_()
    t = torch.tensor([[0.1, 0.05, 0.02]], requires_grad=True)
    w = torch.tensor([[0.01, -0.02, 0.03]], requires_grad=True)
    T = transformation_from_parameters(w, t)
    warped, _ = warp_image(torch.rand(1, 3, H, W), depth, K, inv_K, T)
    warped.sum().backward()
    for tensor in (depth, t, w):
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all() and tensor.grad.abs().sum() > 0


def test_flow_warp_with_constant_integer_flow_shifts_the_image() -> None:
    image = torch.rand(2, 3, H, W)
    torch.testing.assert_close(flow_warp(image, torch.zeros(2, 2, H, W)), image)
    flow = torch.zeros(2, 2, H, W)
    flow[:, 0] = 1.0  # row offset
    flow[:, 1] = 2.0  # column offset
    out = flow_warp(image, flow)
    torch.testing.assert_close(out[:, :, : H - 1, : W - 2], image[:, :, 1:, 2:], atol=1e-5, rtol=0)
    # border padding: the last column samples the clamped edge
    torch.testing.assert_close(out[:, :, : H - 1, W - 1], image[:, :, 1:, W - 1], atol=1e-5, rtol=0)


def test_occlusion_mask_of_zero_flow_is_all_ones() -> None:
    mask, occupancy = occlusion_mask_from_flow(torch.zeros(2, 2, H, W))
    assert mask.shape == (2, 1, H, W)
    torch.testing.assert_close(occupancy, torch.ones(2, 1, H, W))
    assert torch.all(mask == 1)


def test_occlusion_mask_marks_the_pixel_two_flows_vacate() -> None:
    flow = torch.zeros(1, 2, H, W)
    flow[0, 1, 3, 6] = -1.0  # pixel (3, 6) lands on (3, 5), which already holds itself
    mask, occupancy = occlusion_mask_from_flow(flow)
    expected = torch.ones(1, 1, H, W)
    expected[0, 0, 3, 5] = 2.0
    expected[0, 0, 3, 6] = 0.0
    torch.testing.assert_close(occupancy, expected)
    expected_mask = torch.ones(1, 1, H, W)
    expected_mask[0, 0, 3, 6] = 0.0
    torch.testing.assert_close(mask, expected_mask)


def test_occlusion_half_pixel_flow_splits_weights_and_drops_outside() -> None:
    flow = torch.zeros(1, 2, H, W)
    flow[:, 1] = 0.5  # every pixel splits half to itself, half to its right neighbour
    mask, occupancy = occlusion_mask_from_flow(flow)
    expected = torch.ones(1, 1, H, W)
    expected[..., 0] = 0.5  # nothing arrives from the left; the last column's right half leaves
    torch.testing.assert_close(occupancy, expected)
    torch.testing.assert_close(mask, (expected > 0.95).float())


def test_shape_errors_name_the_argument() -> None:
    _, inv_K = _camera()
    with pytest.raises(ValueError, match="inv_K"):
        backproject(torch.ones(1, 1, H, W), inv_K[:, :3, :3])
    with pytest.raises(ValueError, match="depth"):
        backproject(torch.ones(1, 3, H, W), inv_K)
    with pytest.raises(ValueError, match="height\\*width"):
        project(torch.ones(1, 4, 10), inv_K, inv_K, H, W)
    with pytest.raises(ValueError, match="upsample the flow"):
        flow_warp(torch.ones(1, 3, H, W), torch.zeros(1, 2, H // 2, W // 2))
    with pytest.raises(ValueError, match="batch size"):
        warp_image(torch.ones(2, 3, H, W), torch.ones(1, 1, H, W), inv_K, inv_K, inv_K)
    with pytest.raises(TypeError, match="axisangle"):
        axis_angle_to_matrix([0.0, 0.0, 1.0])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dimension B"):
        check_shape(torch.zeros(2, 3, 3), "x", ("B", "B", 3))


def test_geometry_runs_in_float32_under_reduced_precision_autocast() -> None:
    K, inv_K = _camera(fx=300.0, fy=300.0, cx=159.5, cy=127.5)
    h, w = 8, 320  # pixel coordinates up to 319: bfloat16 alone would round them to steps of 2
    source = torch.rand(1, 3, h, w).to(torch.bfloat16)
    depth = (torch.rand(1, 1, h, w) + 1).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        warped, valid = warp_image(source, depth, K, inv_K, torch.eye(4)[None])
        shifted = flow_warp(source, torch.full((1, 2, h, w), 0.25, dtype=torch.bfloat16))
    assert warped.dtype == torch.float32 and shifted.dtype == torch.float32
    torch.testing.assert_close(warped, source.float(), atol=1e-4, rtol=0)
    assert torch.all(valid == 1)
    expected = flow_warp(source.float(), torch.full((1, 2, h, w), 0.25))
    torch.testing.assert_close(shifted, expected)
