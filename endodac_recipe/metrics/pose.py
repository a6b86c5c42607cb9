"""Ego-motion metrics (paper Table 2): 5-frame-snippet ATE with least-squares scale and rotation error."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from endodac_recipe.metrics.arrays import ArrayLike, to_numpy


def _check_positions(x: np.ndarray, name: str) -> None:
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name}: expected positions of shape (n, 3), got {tuple(x.shape)}")


def compute_ate(gt_positions: ArrayLike, pred_positions: ArrayLike) -> float:
    """Absolute trajectory error of one snippet with least-squares scale (monodepth2 / SfMLearner).

    The prediction is first shifted so that its first position coincides with the GT's (a no-op for
    chained snippets, which both start at 0). Then s = Σ gt·pred / Σ |pred|² (over all coordinates)
    and ATE = sqrt(Σ_j |s·pred_j − gt_j|²) / n — the root of the *sum* divided by n, as the
    reference; not an RMS.

    Args:
        gt_positions: (n, 3) GT camera positions (mm on SCARED).
        pred_positions: (n, 3) predicted positions, any scale.

    Returns:
        ATE in the GT's units.
    """
    gt = to_numpy(gt_positions, "gt_positions")
    pred = to_numpy(pred_positions, "pred_positions")
    _check_positions(gt, "gt_positions")
    _check_positions(pred, "pred_positions")
    if gt.shape != pred.shape:
        raise ValueError(f"gt_positions {gt.shape} and pred_positions {pred.shape} differ in shape")
    pred = pred + (gt[0] - pred[0])[None, :]
    denom = float(np.sum(pred**2))
    if denom == 0.0:
        raise ValueError("pred_positions are all zero: the least-squares scale is undefined (no predicted motion)")
    scale = float(np.sum(gt * pred)) / denom
    return float(np.sqrt(np.sum((scale * pred - gt) ** 2)) / gt.shape[0])


def rotation_error(R_pred: ArrayLike, R_gt: ArrayLike) -> np.ndarray:
    """Angle of R_pred · R_gt⁻¹ in radians, for one or a batch of rotations.

    θ = atan2(‖(R01 − R10, R12 − R21, R02 − R20)‖, trace(R) − 1) of R = R_pred·R_gt⁻¹; the
    angle is symmetric in the two arguments.

    Args:
        R_pred, R_gt: (..., 3, 3) rotation matrices.

    Returns:
        (...) float64 angles in [0, π] (a 0-d array for single matrices).
    """
    a = to_numpy(R_pred, "R_pred")
    b = to_numpy(R_gt, "R_gt")
    if a.shape[-2:] != (3, 3) or a.shape != b.shape:
        raise ValueError(f"expected two (..., 3, 3) arrays of the same shape, got {a.shape} and {b.shape}")
    r = a @ np.linalg.inv(b)
    s = np.linalg.norm(
        np.stack([r[..., 0, 1] - r[..., 1, 0], r[..., 1, 2] - r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0]], axis=-1),
        axis=-1,
    )
    c = np.trace(r, axis1=-2, axis2=-1) - 1.0
    return np.arctan2(s, c)


def snippet_positions_rotations(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain relative transforms: C_0 = I, C_j = C_{j−1}·T_j (right-multiplying, as ``evaluate_pose.py``).

    Args:
        rel: (m, 4, 4) relative transforms of the snippet.

    Returns:
        positions (m + 1, 3) = translations of C_0..C_m, rotations (m + 1, 3, 3).
    """
    c = np.eye(4)
    xyz = [c[:3, 3].copy()]
    rs = [c[:3, :3].copy()]
    for t in rel:
        c = c @ t
        xyz.append(c[:3, 3].copy())
        rs.append(c[:3, :3].copy())
    return np.stack(xyz), np.stack(rs)


@dataclass(frozen=True)
class PoseSequenceResult:
    """Snippet ATE and rotation error over one sequence."""

    name: str
    ate_mean: float  # GT translation units (mm on SCARED)
    ate_std: float
    re_mean: float  # radians
    re_std: float
    n_transforms: int
    n_snippets: int
    snippet: int  # positions per snippet (5 for the 5-frame protocol)
    ate: np.ndarray = field(repr=False, compare=False)  # (n_snippets,)
    re: np.ndarray = field(repr=False, compare=False)  # (n_snippets,)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "ate_mean": self.ate_mean,
            "ate_std": self.ate_std,
            "re_mean_rad": self.re_mean,
            "re_std_rad": self.re_std,
            "n_transforms": self.n_transforms,
            "n_snippets": self.n_snippets,
            "snippet": self.snippet,
        }


def evaluate_pose_sequence(
    gt_rel: ArrayLike, pred_rel: ArrayLike, snippet: int = 5, *, name: str = "sequence"
) -> PoseSequenceResult:
    """The 5-frame-snippet pose evaluation of AF-SfMLearner / EndoDAC (``evaluate_pose.py``).

    For i = 0 … N−2 the snippet holds transforms [i, i + snippet − 1), truncated at the end
    (so N − 1 snippets, the last ones shorter). Each is chained with
    :func:`snippet_positions_rotations` for GT and prediction separately; ATE is
    :func:`compute_ate` on the positions and RE the mean of :func:`rotation_error` over the
    positions (j = 0 included).

    Args:
        gt_rel: (N, 4, 4) GT relative transforms T_k (frame k → k+1), translation in mm.
        pred_rel: (N, 4, 4) predicted relative transforms, same convention.
        snippet: positions per snippet (≥ 2); 5 in the paper.
        name: sequence label used in reports (e.g. "Seq.1").

    Returns:
        :class:`PoseSequenceResult` with mean and population std over snippets.
    """
    gt = to_numpy(gt_rel, "gt_rel")
    pred = to_numpy(pred_rel, "pred_rel")
    for arr, nm in ((gt, "gt_rel"), (pred, "pred_rel")):
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise ValueError(f"{nm}: expected (N, 4, 4) relative transforms, got {tuple(arr.shape)}")
    if gt.shape != pred.shape:
        raise ValueError(
            f"gt_rel has {gt.shape[0]} transforms and pred_rel {pred.shape[0]}; predict one transform per GT pair"
        )
    if snippet < 2:
        raise ValueError(f"snippet must hold at least 2 positions, got {snippet}")
    n = gt.shape[0]
    if n < 2:
        raise ValueError(f"need at least 2 relative transforms to form a snippet, got {n}")
    ates, res = [], []
    for i in range(n - 1):
        gx, gr = snippet_positions_rotations(gt[i : i + snippet - 1])
        px, pr = snippet_positions_rotations(pred[i : i + snippet - 1])
        ates.append(compute_ate(gx, px))
        res.append(float(np.mean(rotation_error(pr, gr))))
    ate, re = np.asarray(ates), np.asarray(res)
    return PoseSequenceResult(
        name=name,
        ate_mean=float(ate.mean()),
        ate_std=float(ate.std()),
        re_mean=float(re.mean()),
        re_std=float(re.std()),
        n_transforms=n,
        n_snippets=len(ates),
        snippet=snippet,
        ate=ate,
        re=re,
    )
