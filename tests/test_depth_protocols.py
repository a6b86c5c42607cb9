"""The scale-and-shift aligned depth protocol beside EndoDAC's median scaling, and the motion a step reports."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from endodac_recipe.metrics import DepthEvaluation, DepthProtocol
from endodac_recipe.training.system import _motion


def _gt(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(20.0, 90.0, size=(24, 32))


def test_an_affine_disparity_is_exact_when_aligned_and_not_when_median_scaled() -> None:
    gt = _gt()
    disparity = 3.0 / gt + 0.05  # right up to a scale and a shift (the shift about the mean disparity)
    aligned = DepthEvaluation(
        DepthProtocol("synthetic", "test", 1e-3, 150.0, median_scaling=False, scale_and_shift=True)
    )
    median = DepthEvaluation(DepthProtocol("synthetic", "test", 1e-3, 150.0))
    aligned.add_frame(gt, disparity)
    median.add_frame(gt, disparity)
    assert aligned.summary().errors.abs_rel < 1e-9
    assert median.summary().errors.abs_rel > 0.1  # the shift distorts the inverted depth


def test_the_aligned_constant_is_the_harmonic_mean_of_the_ground_truth() -> None:
    gt = _gt(1)
    evaluation = DepthEvaluation(
        DepthProtocol("synthetic", "test", 1e-3, 150.0, median_scaling=False, scale_and_shift=True)
    )
    evaluation.add_frame(gt, np.full_like(gt, 0.5))
    summary = evaluation.summary()
    harmonic = 1.0 / np.mean(1.0 / gt)
    by_hand = np.mean(np.abs(gt - harmonic) / gt)
    assert summary.errors.abs_rel == pytest.approx(by_hand, rel=1e-9)
    assert summary.floor.abs_rel == pytest.approx(by_hand, rel=1e-9)  # the floor is the same constant
    assert "scale and shift" in summary.protocol.describe()


def test_the_aligned_protocol_refuses_what_it_cannot_mean() -> None:
    with pytest.raises(ValueError, match="median_scaling=False"):
        DepthProtocol("synthetic", "test", 1e-3, 150.0, scale_and_shift=True)
    evaluation = DepthEvaluation(
        DepthProtocol("synthetic", "test", 1e-3, 150.0, median_scaling=False, scale_and_shift=True)
    )
    with pytest.raises(ValueError, match="disparity"):
        evaluation.add_frame(_gt(), _gt(), pred_kind="depth")
    assert evaluation.add_frame(np.zeros((4, 4)), np.ones((4, 4))) is None and evaluation.n_skipped == 1


def test_motion_is_translation_over_the_median_depth_mean_over_pairs() -> None:
    T = torch.eye(4).repeat(4, 1, 1)  # two sources of a batch of two
    T[:, :3, 3] = torch.tensor([[0.0, 0.0, 0.1], [0.3, 0.4, 0.0], [0.0, 0.0, 0.0], [0.0, 0.2, 0.0]])
    depth = torch.stack([torch.full((1, 3, 3), 2.0), torch.full((1, 3, 3), 5.0)])
    expected = np.mean([0.1 / 2, 0.5 / 5, 0.0 / 2, 0.2 / 5])
    assert float(_motion(T, depth)) == pytest.approx(expected)
