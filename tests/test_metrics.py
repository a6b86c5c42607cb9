"""Tests of endodac_recipe.metrics against hand-computed values and independent NumPy computations."""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
import torch

from endodac_recipe.metrics import (
    DEPTH_CAPS_MM,
    DepthErrors,
    DepthEvaluation,
    DepthProtocol,
    EvaluationResults,
    FrameEvaluation,
    NoValidDepthError,
    compute_ate,
    compute_depth_errors,
    evaluate_depth_frame,
    evaluate_pose_sequence,
    format_markdown,
    normalise_intrinsics,
    resize_bilinear,
    rotation_error,
    summarise_intrinsics,
    write_report,
)

# ---------------------------------------------------------------------------------------------
# Depth metrics
# ---------------------------------------------------------------------------------------------


def test_depth_errors_hand_computed() -> None:
    gt = np.array([10.0, 10.0, 10.0, 10.0, 10.0])
    pred = np.array([12.0, 15.0, 19.0, 25.0, 8.0])
    e = compute_depth_errors(gt, pred)
    # |g - p| = 2, 5, 9, 15, 2 (each / 10)
    assert e.abs_rel == pytest.approx((0.2 + 0.5 + 0.9 + 1.5 + 0.2) / 5)
    # (g - p)^2 = 4, 25, 81, 225, 4 -> 339
    assert e.sq_rel == pytest.approx(339 / 10 / 5)
    assert e.rmse == pytest.approx(math.sqrt(339 / 5))
    logs = [math.log(1.2), math.log(1.5), math.log(1.9), math.log(2.5), math.log(0.8)]
    assert e.rmse_log == pytest.approx(math.sqrt(sum(v * v for v in logs) / 5))
    # max(g/p, p/g) = 1.2, 1.5, 1.9, 2.5, 1.25: the thresholds are strict (1.25 is not < 1.25)
    assert e.a1 == pytest.approx(1 / 5)
    assert e.a2 == pytest.approx(3 / 5)  # < 1.5625
    assert e.a3 == pytest.approx(4 / 5)  # < 1.953125


def test_depth_errors_perfect_prediction_and_torch_input() -> None:
    gt = torch.linspace(1.0, 100.0, 50)
    e = compute_depth_errors(gt, gt.clone())
    assert e == DepthErrors(0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0)
    assert np.array_equal(e.as_array(), [0, 0, 0, 0, 1, 1, 1])
    assert DepthErrors.from_array(e.as_array()) == e


def test_depth_errors_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="same number"):
        compute_depth_errors(np.ones(3), np.ones(4))
    with pytest.raises(NoValidDepthError):
        compute_depth_errors(np.ones(0), np.ones(0))
    with pytest.raises(ValueError, match="pred must be finite"):
        compute_depth_errors(np.ones(3), np.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="gt must be finite"):
        compute_depth_errors(np.array([1.0, np.nan]), np.ones(2))


# ---------------------------------------------------------------------------------------------
# Per-frame protocol: caps, median scaling, clamping, resizing
# ---------------------------------------------------------------------------------------------


def test_pixels_outside_caps_are_ignored() -> None:
    gt = np.array([[10.0, 0.0, 20.0], [200.0, np.nan, 150.0]])  # 0, NaN, 200 and 150 (exclusive) out
    pred = np.array([[12.0, 1e-2, 20.0], [7.0, 3.0, 99.0]])
    errors, ratio = evaluate_depth_frame(
        gt, pred, min_depth=1e-3, max_depth=150.0, median_scaling=False, pred_kind="depth", resize="depth"
    )
    assert ratio == 1.0
    # only (10, 12) and (20, 20) count
    assert errors.abs_rel == pytest.approx(0.2 / 2)
    assert errors.rmse == pytest.approx(math.sqrt(4 / 2))
    assert errors.a1 == pytest.approx(1.0)


def test_median_ratio_is_median_gt_over_median_pred() -> None:
    gt = np.array([[10.0, 20.0, 30.0]])
    pred = np.array([[1.0, 2.0, 4.0]])
    errors, ratio = evaluate_depth_frame(gt, pred, min_depth=1e-3, max_depth=150.0, pred_kind="depth", resize="depth")
    assert ratio == pytest.approx(20.0 / 2.0)
    # scaled prediction 10, 20, 40
    assert errors.abs_rel == pytest.approx((0 + 0 + 10 / 30) / 3)


def test_clamp_is_applied_after_median_scaling() -> None:
    gt = np.array([[100.0, 100.0, 140.0]])
    pred = np.array([[1.0, 1.0, 2.0]])  # ratio 100 -> 100, 100, 200 -> clamp to 150
    errors, ratio = evaluate_depth_frame(gt, pred, min_depth=1e-3, max_depth=150.0, pred_kind="depth", resize="depth")
    assert ratio == pytest.approx(100.0)
    assert errors.abs_rel == pytest.approx((10 / 140) / 3)  # a clamp before scaling would give 60/140/3
    assert errors.rmse == pytest.approx(math.sqrt(100 / 3))

    gt = np.array([[10.0, 10.0, 10.0]])
    pred = np.array([[1.0, 1.0, 0.1]])  # ratio 10 -> 10, 10, 1 -> clamp up to min_depth 5
    errors, _ = evaluate_depth_frame(gt, pred, min_depth=5.0, max_depth=150.0, pred_kind="depth", resize="depth")
    assert errors.abs_rel == pytest.approx(0.5 / 3)


def test_median_scaling_gives_scale_invariance() -> None:
    rng = np.random.default_rng(0)
    gt = rng.uniform(1.0, 40.0, size=(6, 7))
    disp = 1.0 / (3.0 * gt)  # a prediction three times too deep, given as disparity
    errors, ratio = evaluate_depth_frame(gt, disp, min_depth=1e-3, max_depth=150.0)
    assert ratio == pytest.approx(1 / 3)
    assert errors.abs_rel == pytest.approx(0.0, abs=1e-12)
    assert errors.rmse == pytest.approx(0.0, abs=1e-9)
    assert errors.a1 == 1.0
    errors, ratio = evaluate_depth_frame(gt, disp, min_depth=1e-3, max_depth=150.0, median_scaling=False)
    assert ratio == 1.0
    assert errors.abs_rel == pytest.approx(2.0)  # |g - 3g| / g
    assert errors.a3 == 0.0


def _cv2_linear_reference(src: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """OpenCV INTER_LINEAR, written from its definition: per output pixel, half-pixel centres, clamped."""

    def taps(i: int, n_in: int, n_out: int) -> tuple[int, int, float]:
        f = (i + 0.5) * n_in / n_out - 0.5
        i0 = int(math.floor(f))
        w = f - i0
        if i0 < 0:
            i0, w = 0, 0.0
        if i0 >= n_in - 1:
            i0, w = n_in - 1, 0.0
        return i0, min(i0 + 1, n_in - 1), w

    out = np.empty((out_h, out_w))
    for y in range(out_h):
        y0, y1, wy = taps(y, src.shape[0], out_h)
        for x in range(out_w):
            x0, x1, wx = taps(x, src.shape[1], out_w)
            top = (1 - wx) * src[y0, x0] + wx * src[y0, x1]
            bottom = (1 - wx) * src[y1, x0] + wx * src[y1, x1]
            out[y, x] = (1 - wy) * top + wy * bottom
    return out


@pytest.mark.parametrize("size_in,size_out", [((3, 4), (5, 7)), ((6, 8), (4, 5)), ((4, 5), (8, 10))])
def test_resize_matches_half_pixel_bilinear(size_in: tuple[int, int], size_out: tuple[int, int]) -> None:
    rng = np.random.default_rng(1)
    src = rng.uniform(0.1, 1.0, size=size_in)
    np.testing.assert_allclose(resize_bilinear(src, *size_out), _cv2_linear_reference(src, *size_out), atol=1e-12)


def _protocol_by_hand(gt: np.ndarray, pred_depth_full: np.ndarray, lo: float, hi: float) -> DepthErrors:
    m = (gt > lo) & (gt < hi)
    g, p = gt[m], pred_depth_full[m]
    p = np.clip(p * np.median(g) / np.median(p), lo, hi)
    return compute_depth_errors(g, p)


def test_frame_resizes_disparity_or_depth_as_requested() -> None:
    rng = np.random.default_rng(2)
    gt = rng.uniform(20.0, 120.0, size=(10, 13))
    gt[0, :4] = 0.0  # unknown GT pixels
    disp = rng.uniform(0.02, 1.0, size=(4, 5))
    got_disp, _ = evaluate_depth_frame(gt, disp, min_depth=1e-3, max_depth=150.0, resize="disparity")
    want_disp = _protocol_by_hand(gt, 1.0 / _cv2_linear_reference(disp, 10, 13), 1e-3, 150.0)
    np.testing.assert_allclose(got_disp.as_array(), want_disp.as_array(), rtol=1e-10)

    got_depth, _ = evaluate_depth_frame(gt, disp, min_depth=1e-3, max_depth=150.0, resize="depth")
    want_depth = _protocol_by_hand(gt, _cv2_linear_reference(1.0 / disp, 10, 13), 1e-3, 150.0)
    np.testing.assert_allclose(got_depth.as_array(), want_depth.as_array(), rtol=1e-10)
    # The two conventions really differ (standalone `evaluate_depth.py` vs EndoDAC's in-training evaluation).
    assert abs(got_disp.abs_rel - got_depth.abs_rel) > 1e-6

    # A depth-valued prediction resized as disparity gives the same as its inverse given as disparity.
    got_from_depth, _ = evaluate_depth_frame(gt, 1.0 / disp, min_depth=1e-3, max_depth=150.0, pred_kind="depth")
    np.testing.assert_allclose(got_from_depth.as_array(), got_disp.as_array(), rtol=1e-12)


def test_frame_rejects_bad_input() -> None:
    gt = np.full((4, 4), 50.0)
    with pytest.raises(ValueError, match="finite and > 0"):
        evaluate_depth_frame(gt, np.zeros((2, 2)), min_depth=1e-3, max_depth=150.0)
    with pytest.raises(ValueError, match="one map"):
        evaluate_depth_frame(gt, np.ones((2, 2, 2)), min_depth=1e-3, max_depth=150.0)
    with pytest.raises(NoValidDepthError, match="caps"):
        evaluate_depth_frame(np.zeros((4, 4)), np.ones((2, 2)), min_depth=1e-3, max_depth=150.0)
    with pytest.raises(ValueError, match="resize"):
        evaluate_depth_frame(gt, np.ones((2, 2)), min_depth=1e-3, max_depth=150.0, resize="nearest")  # type: ignore[arg-type]
    # (1, 1, h, w) network outputs are accepted
    errors, _ = evaluate_depth_frame(gt, torch.full((1, 1, 2, 2), 0.5), min_depth=1e-3, max_depth=150.0)
    assert errors.abs_rel == pytest.approx(0.0)


# ---------------------------------------------------------------------------------------------
# Accumulation over a split
# ---------------------------------------------------------------------------------------------


def test_published_caps() -> None:
    assert DepthProtocol.for_dataset("scared").max_depth == 150.0
    assert DepthProtocol.for_dataset("Hamlyn").max_depth == 150.0
    c3vd = DepthProtocol.for_dataset("c3vd", "all")
    assert (c3vd.min_depth, c3vd.max_depth, c3vd.split) == (1e-3, 100.0, "all")
    assert set(DEPTH_CAPS_MM) == {"scared", "hamlyn", "c3vd"}
    with pytest.raises(ValueError, match="explicit caps"):
        DepthProtocol.for_dataset("synthetic")
    with pytest.raises(ValueError, match="min_depth"):
        DepthProtocol("x", "test", 10.0, 5.0)


def test_accumulator_unweighted_mean_ratio_stats_and_skips() -> None:
    ev = DepthEvaluation(DepthProtocol("synthetic", "test", 1e-3, 150.0, median_scaling=False))
    ev.add_frame(np.full((1, 2), 10.0), np.full((1, 2), 12.0), pred_kind="depth")  # abs_rel 0.2, 2 pixels
    ev.add_frame(np.full((2, 2), 10.0), np.full((2, 2), 15.0), pred_kind="depth")  # abs_rel 0.5, 4 pixels
    assert ev.add_frame(np.zeros((2, 2)), np.ones((2, 2)), pred_kind="depth") is None
    s = ev.summary()
    assert s.errors.abs_rel == pytest.approx(0.35)  # per image, not per pixel (which would be 0.4)
    assert (s.n_frames, s.n_skipped, s.ratio_median, s.ratio_std) == (2, 1, None, None)

    ev = DepthEvaluation(DepthProtocol.for_dataset("scared"))
    gt = np.full((3, 3), 60.0)
    for r in (2.0, 3.0, 4.0):
        out = ev.add_frame(gt, r / gt)  # disparity r/gt -> depth gt/r -> ratio r
        assert isinstance(out, FrameEvaluation) and out.ratio == pytest.approx(r)
    s = ev.summary()
    assert len(ev) == 3 and s.n_frames == 3
    assert s.ratio_median == pytest.approx(3.0)
    assert s.ratio_std == pytest.approx(math.sqrt(((1 / 3) ** 2 + 0 + (1 / 3) ** 2) / 3))

    with pytest.raises(ValueError, match="no frame"):
        DepthEvaluation(DepthProtocol.for_dataset("c3vd")).summary()


# ---------------------------------------------------------------------------------------------
# Pose
# ---------------------------------------------------------------------------------------------


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _lstsq_ate(gt: np.ndarray, pred: np.ndarray) -> float:
    pred = pred - pred[0] + gt[0]
    s = np.linalg.lstsq(pred.reshape(-1, 1), gt.reshape(-1), rcond=None)[0][0]
    return float(np.linalg.norm(s * pred - gt)) / len(gt)


def _circle(n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.5 * np.pi, n)
    return np.stack([5 * np.sin(t), 5 * (1 - np.cos(t)), 0.3 * t], axis=1)  # starts at the origin


def test_ate_hand_example_is_root_of_sum_over_n() -> None:
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    pred = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # orthogonal: least-squares scale 0
    assert compute_ate(gt, pred) == pytest.approx(0.5)  # sqrt(1) / 2, not an RMS


def test_ate_on_scaled_noisy_circle() -> None:
    rng = np.random.default_rng(3)
    gt = _circle(12)
    pred = gt / 7.3 + rng.normal(scale=0.02, size=gt.shape)
    got = compute_ate(gt, pred)
    assert got == pytest.approx(_lstsq_ate(gt, pred), rel=1e-10)
    assert 0 < got < 0.3  # noise of 0.02 · 7.3 per coordinate, over 12 positions
    assert compute_ate(gt, gt * 0.123) == pytest.approx(0.0, abs=1e-12)
    shifted = gt * 0.5 + np.array([1.0, -2.0, 3.0])  # first positions are aligned before scaling
    assert compute_ate(gt, shifted) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="undefined"):
        compute_ate(gt, np.zeros_like(gt))
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        compute_ate(gt[:, :2], pred[:, :2])


def test_rotation_error_of_known_rotation() -> None:
    r = _rodrigues(np.array([1.0, 2.0, 3.0]), math.radians(10))
    assert float(rotation_error(r, np.eye(3))) == pytest.approx(0.17453292519943295, abs=1e-12)
    rng = np.random.default_rng(4)
    base = np.stack([_rodrigues(rng.normal(size=3), rng.uniform(0, 3)) for _ in range(5)])
    angles = np.array([0.0, 0.01, 0.5, 1.5, 3.0])
    pred = np.stack([_rodrigues(rng.normal(size=3), a) @ b for a, b in zip(angles, base)])
    np.testing.assert_allclose(rotation_error(pred, base), angles, atol=1e-9)
    np.testing.assert_allclose(rotation_error(base, pred), angles, atol=1e-9)
    with pytest.raises(ValueError, match="3, 3"):
        rotation_error(np.eye(4), np.eye(4))


def _camera_poses_on_circle(n: int) -> np.ndarray:
    """World-to-camera poses (n, 4, 4) of a camera moving along a circle and turning."""
    centres = _circle(n)
    poses = []
    for i, c in enumerate(centres):
        r = _rodrigues(np.array([0.2, 0.1, 1.0]), 0.05 * i)  # camera-to-world rotation
        p = np.eye(4)
        p[:3, :3] = r.T
        p[:3, 3] = -r.T @ c
        poses.append(p)
    return np.stack(poses)


def _relative(poses: np.ndarray) -> np.ndarray:
    return np.stack([poses[k + 1] @ np.linalg.inv(poses[k]) for k in range(len(poses) - 1)])


def _independent_snippets(gt_rel: np.ndarray, pred_rel: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
    ates, res = [], []
    n = len(gt_rel)
    for i in range(n - 1):
        idx = list(range(i, min(i + length - 1, n)))

        def chain(rel: np.ndarray, idx: list[int] = idx) -> list[np.ndarray]:
            return [functools.reduce(np.matmul, [rel[k] for k in idx[:j]], np.eye(4)) for j in range(len(idx) + 1)]

        cg, cp = chain(gt_rel), chain(pred_rel)
        ates.append(_lstsq_ate(np.stack([c[:3, 3] for c in cg]), np.stack([c[:3, 3] for c in cp])))
        cos = [(np.trace(p[:3, :3].T @ g[:3, :3]) - 1) / 2 for p, g in zip(cp, cg)]
        res.append(np.mean(np.arccos(np.clip(cos, -1, 1))))
    return np.array(ates), np.array(res)


def test_pose_sequence_scaled_copy_is_zero() -> None:
    gt_rel = _relative(_camera_poses_on_circle(15))
    pred_rel = gt_rel.copy()
    pred_rel[:, :3, 3] *= 0.37  # monocular scale ambiguity
    out = evaluate_pose_sequence(gt_rel, pred_rel, name="Seq.1")
    assert out.n_transforms == 14 and out.n_snippets == 13 and out.snippet == 5
    assert out.ate_mean == pytest.approx(0.0, abs=1e-12)
    assert out.re_mean == pytest.approx(0.0, abs=1e-7)


def test_pose_sequence_matches_independent_computation() -> None:
    rng = np.random.default_rng(5)
    gt_rel = _relative(_camera_poses_on_circle(20))
    pred_rel = gt_rel.copy()
    for t in pred_rel:
        t[:3, :3] = _rodrigues(rng.normal(size=3), 0.01) @ t[:3, :3]
        t[:3, 3] = 0.5 * t[:3, 3] + rng.normal(scale=0.02, size=3)
    out = evaluate_pose_sequence(torch.from_numpy(gt_rel), torch.from_numpy(pred_rel))
    ate, re = _independent_snippets(gt_rel, pred_rel, 5)
    np.testing.assert_allclose(out.ate, ate, rtol=1e-9)
    np.testing.assert_allclose(out.re, re, atol=1e-7)
    assert out.ate_mean == pytest.approx(ate.mean()) and out.ate_std == pytest.approx(ate.std())
    assert out.re_mean == pytest.approx(re.mean(), abs=1e-7)
    assert out.ate_mean > 0 and out.re_mean > 0


def test_pose_snippets_are_truncated_windows() -> None:
    n = 8
    gt_rel = np.tile(np.eye(4), (n, 1, 1))
    gt_rel[:, 0, 3] = 1.0
    pred_rel = gt_rel.copy()
    pred_rel[-1, 1, 3] = 0.5  # only the last transform is wrong
    out = evaluate_pose_sequence(gt_rel, pred_rel)
    assert out.n_snippets == n - 1
    # windows [i, i+4) contain transform n-1 only for i = n-4, n-3, n-2
    assert np.all(out.ate[: n - 4] == 0.0)
    assert np.all(out.ate[n - 4 :] > 0.0)
    with pytest.raises(ValueError, match="one transform per GT pair"):
        evaluate_pose_sequence(gt_rel, pred_rel[:-1])
    with pytest.raises(ValueError, match="at least 2"):
        evaluate_pose_sequence(gt_rel[:1], pred_rel[:1])


# ---------------------------------------------------------------------------------------------
# Intrinsics
# ---------------------------------------------------------------------------------------------


def test_intrinsics_summary_by_hand() -> None:
    k = np.array([[0.80, 1.00, 0.50, 0.52], [0.84, 1.08, 0.52, 0.50]])
    s = summarise_intrinsics(k)
    np.testing.assert_allclose(s.mean, [0.82, 1.04, 0.51, 0.51])
    np.testing.assert_allclose(s.std, [0.02, 0.04, 0.01, 0.01])
    np.testing.assert_allclose(s.percentage_error, [0.0, 0.02 / 1.02 * 100, 2.0, 2.0], atol=1e-10)
    np.testing.assert_allclose(s.mean_abs_percentage_error[:2], [0.02 / 0.82 * 100, 0.04 / 1.02 * 100])
    assert s.reference == (0.82, 1.02, 0.5, 0.5) and s.n_frames == 2
    none = summarise_intrinsics(k, reference=None)
    assert none.percentage_error is None and none.reference is None
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        summarise_intrinsics(np.ones((3, 3)))


def test_implausible_learned_intrinsics_are_named_in_the_report() -> None:
    from endodac_recipe.metrics import implausible_intrinsics

    assert implausible_intrinsics([0.82, 1.02, 0.5, 0.5]) == []  # SCARED's K
    assert implausible_intrinsics([0.13, 1.87, 0.001, 0.999]) == []  # the bounds are inside
    problems = implausible_intrinsics([0.82, 2.5, -0.43, 0.5])
    assert len(problems) == 2
    assert "cx = -0.430 W lies outside the image" in problems[0] and "--principal-point bounded" in problems[0]
    assert "fy = 2.500 H is outside what an endoscope has" in problems[1]
    assert len(implausible_intrinsics([0.1, 1.0, 0.5, 1.2])) == 2  # fx too short, cy below the image
    summary = summarise_intrinsics(np.array([[0.8, 1.0, -0.4, 0.5], [0.8, 1.0, -0.46, 0.5]]))
    assert summary.to_dict()["implausible"] == summary.implausible and len(summary.implausible) == 1
    md = format_markdown(EvaluationResults(intrinsics=summary))
    assert "- **Implausible:** the learned cx = -0.430 W lies outside the image" in md
    assert "Implausible" not in format_markdown(
        EvaluationResults(intrinsics=summarise_intrinsics(np.ones((2, 4)) * 0.5))
    )
    with pytest.raises(ValueError, match="four normalised values"):
        implausible_intrinsics([0.5, 0.5])


def test_normalise_intrinsics() -> None:
    k = np.eye(4)
    k[0, 0], k[1, 1], k[0, 2], k[1, 2] = 262.4, 261.12, 160.0, 128.0  # SCARED at 320 x 256
    np.testing.assert_allclose(normalise_intrinsics(k, 320, 256), [[0.82, 1.02, 0.5, 0.5]])
    np.testing.assert_allclose(normalise_intrinsics(np.stack([k[:3, :3]] * 2), 320, 256)[1], [0.82, 1.02, 0.5, 0.5])


# ---------------------------------------------------------------------------------------------
# Reports
# ---------------------------------------------------------------------------------------------


def _results() -> EvaluationResults:
    rng = np.random.default_rng(6)
    ev = DepthEvaluation(DepthProtocol.for_dataset("scared"))
    for _ in range(3):
        gt = rng.uniform(10.0, 140.0, size=(8, 10))
        ev.add_frame(gt, 1.0 / (gt * rng.uniform(0.8, 1.2, size=gt.shape)))
    gt_rel = _relative(_camera_poses_on_circle(9))
    pred_rel = gt_rel.copy()
    pred_rel[:, :3, 3] += rng.normal(scale=0.05, size=(8, 3))
    pose = (
        evaluate_pose_sequence(gt_rel, pred_rel, name="Seq.1"),
        evaluate_pose_sequence(gt_rel, gt_rel, name="Seq.2"),
    )
    intr = summarise_intrinsics(np.array([[0.80, 1.00, 0.50, 0.52], [0.84, 1.08, 0.52, 0.50]]))
    return EvaluationResults(depth=(ev.summary(),), pose=pose, intrinsics=intr, meta={"run": "runs/x"})


def _table_after(lines: list[str], heading: str) -> list[list[str]]:
    start = lines.index(heading)
    rows = []
    for line in lines[start + 1 :]:
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
        elif rows:
            break
    return rows


def test_report_written_and_parsed_back(tmp_path) -> None:
    results = _results()
    write_report(tmp_path / "r" / "metrics.json", tmp_path / "r" / "metrics.md", results)
    data = json.loads((tmp_path / "r" / "metrics.json").read_text())
    depth = data["depth"][0]
    assert depth["n_frames"] == 3 and depth["protocol"]["max_depth"] == 150.0
    assert depth["protocol"]["median_scaling"] is True and depth["protocol"]["split"] == "test"
    assert depth["metrics"]["abs_rel"] == pytest.approx(results.depth[0].errors.abs_rel)
    assert [p["name"] for p in data["pose"]] == ["Seq.1", "Seq.2"]
    assert data["intrinsics"]["parameters"]["fy"]["reference"] == 1.02

    lines = (tmp_path / "r" / "metrics.md").read_text().splitlines()
    depth_rows = _table_after(lines, "## Depth")
    paper_order = ["Abs Rel", "Sq Rel", "RMSE", "RMSE log", "δ<1.25", "δ<1.25²", "δ<1.25³"]
    assert [h.rstrip(" ↑↓") for h in depth_rows[0][1:]] == paper_order
    assert [float(v) for v in depth_rows[2][1:]] == pytest.approx(
        [round(v, 3) for v in results.depth[0].errors.as_array()], abs=5e-4
    )
    protocol_line = next(line for line in lines if line.startswith("- Protocol, scared"))
    for needle in ("150 mm", "median scaling", "test", "3 frames", "clamped"):
        assert needle in protocol_line
    pose_header = _table_after(lines, "## Pose")[0]
    assert pose_header[1:3] == ["ATE ↓ (Seq.1)", "ATE ↓ (Seq.2)"]
    intr_rows = _table_after(lines, "## Intrinsics")
    assert intr_rows[0][0] == "Intrinsics" and intr_rows[0].index("Ground Truth") < intr_rows[0].index(
        "Percentage Error ↓ (%)"
    )
    assert [r[0] for r in intr_rows[2:]] == ["fx", "fy", "cx", "cy"]
    assert float(intr_rows[3][-1]) == pytest.approx(0.02 / 1.02 * 100, abs=5e-3)


def test_markdown_leaves_out_missing_parts() -> None:
    md = format_markdown(EvaluationResults(intrinsics=summarise_intrinsics(np.ones((2, 4)), reference=None)))
    assert "## Depth" not in md and "## Pose" not in md and "## Intrinsics" in md
