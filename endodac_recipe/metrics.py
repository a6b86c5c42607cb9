"""Evaluation metrics for depth, ego-motion and intrinsics, and the report writers.

The protocols are the ones behind the published tables (AF-SfMLearner / EndoDAC: ``evaluate_depth.py``,
``evaluate_pose.py`` and ``utils/utils.py`` of ShuweiShao/AF-SfMLearner and BeileiCui/EndoDAC):

* Depth (paper Table 1, supplementary Table "Definition of evaluation metrics"): the prediction
  is resized to the ground-truth size, inverted to depth, masked by the ground-truth caps,
  median-scaled per image, clamped to the caps and scored with the seven standard metrics; the
  reported value is the unweighted mean over images.
* Pose (paper Table 2): 5-frame snippets, least-squares scale, ATE = sqrt(sum of squared
  position errors) / n (monodepth2's definition, *not* an RMS), rotation error in radians.
* Intrinsics (paper Table 3): mean ± std of the normalised fx/W, fy/H, cx/W, cy/H and the
  percentage error of the mean against the known values.

Everything is computed in float64 NumPy; torch tensors are accepted and converted. Depth is in
millimetres unless said otherwise.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "DEPTH_CAPS_MM",
    "DEPTH_METRIC_NAMES",
    "DEPTH_METRIC_LABELS",
    "INTRINSICS_NAMES",
    "SCARED_NORMALISED_INTRINSICS",
    "DepthErrors",
    "DepthProtocol",
    "DepthSummary",
    "DepthEvaluation",
    "EvaluationResults",
    "FrameEvaluation",
    "IntrinsicsSummary",
    "NoValidDepthError",
    "PoseSequenceResult",
    "compute_ate",
    "compute_depth_errors",
    "constant_depth_floor",
    "evaluate_depth_frame",
    "evaluate_pose_sequence",
    "format_markdown",
    "normalise_intrinsics",
    "resize_bilinear",
    "rotation_error",
    "snippet_positions_rotations",
    "summarise_intrinsics",
    "write_report",
]

ArrayLike = np.ndarray | torch.Tensor | Sequence[float]

#: Ground-truth depth caps (min, max) in mm per data set, exclusive on both ends (``evaluate_depth.py``
#: of AF-SfMLearner and EndoDAC; C3VD's 100 mm is EndoDAC's). Hamlyn uses EndoDAC's evaluator (150 mm), not EDaM's
#: 1-300 mm: numbers with other caps are not comparable to the paper's Table 1.
DEPTH_CAPS_MM: dict[str, tuple[float, float]] = {
    "scared": (1e-3, 150.0),
    "hamlyn": (1e-3, 150.0),
    "c3vd": (1e-3, 100.0),
}

#: Field order of :class:`DepthErrors`, the reference's output order.
DEPTH_METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
#: Column headers in the paper's order (Table 1; δ columns as monodepth2's a1, a2, a3).
DEPTH_METRIC_LABELS: tuple[str, ...] = (
    "Abs Rel ↓",
    "Sq Rel ↓",
    "RMSE ↓",
    "RMSE log ↓",
    "δ<1.25 ↑",
    "δ<1.25² ↑",
    "δ<1.25³ ↑",
)

INTRINSICS_NAMES: tuple[str, ...] = ("fx", "fy", "cx", "cy")
#: The normalised SCARED intrinsics of the reference loader, (fx/W, fy/H, cx/W, cy/H) (``datasets/scared_dataset.py``);
#: the "Ground Truth" column of the paper's Table 3.
SCARED_NORMALISED_INTRINSICS: tuple[float, float, float, float] = (0.82, 1.02, 0.5, 0.5)


class NoValidDepthError(ValueError):
    """Raised when a frame has no ground-truth pixel inside the depth caps."""


def _to_numpy(x: ArrayLike, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr


def _squeeze_to_2d(x: np.ndarray, name: str) -> np.ndarray:
    """Accept (H, W), (1, H, W) or (1, 1, H, W); anything else is an error."""
    if x.ndim < 2 or any(s != 1 for s in x.shape[:-2]):
        raise ValueError(
            f"{name}: expected one map of shape (H, W) (or (1, H, W), (1, 1, H, W)), got shape "
            f"{tuple(x.shape)}; evaluate one image at a time"
        )
    return x.reshape(x.shape[-2:])


# ----------------------------------------------------------------------------------------------
# Depth
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DepthErrors:
    """The seven depth metrics (reference order). Depth errors in mm; a1-a3 are fractions in [0, 1].

    With g the ground truth and p the prediction over the valid pixels D (paper supplementary):
    abs_rel = mean(|g − p| / g), sq_rel = mean((g − p)² / g), rmse = sqrt(mean((g − p)²)),
    rmse_log = sqrt(mean((ln g − ln p)²)), a_k = mean(max(g/p, p/g) < 1.25^k).
    """

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    a1: float
    a2: float
    a3: float

    def as_array(self) -> np.ndarray:
        """(7,) float64 in :data:`DEPTH_METRIC_NAMES` order."""
        return np.array([getattr(self, n) for n in DEPTH_METRIC_NAMES], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        return {n: float(getattr(self, n)) for n in DEPTH_METRIC_NAMES}

    @classmethod
    def from_array(cls, values: np.ndarray) -> DepthErrors:
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if values.shape != (len(DEPTH_METRIC_NAMES),):
            raise ValueError(f"expected {len(DEPTH_METRIC_NAMES)} values, got {values.shape}")
        return cls(*(float(v) for v in values))


def compute_depth_errors(gt: ArrayLike, pred: ArrayLike) -> DepthErrors:
    """Seven standard depth metrics over already-selected valid pixels.

    Args:
        gt: ground-truth depth of the valid pixels, any shape (flattened), mm, all > 0.
        pred: predicted depth of the same pixels, same shape, mm, all > 0.

    Returns:
        :class:`DepthErrors` (formulas there); rmse in mm, sq_rel in mm.
    """
    g = _to_numpy(gt, "gt").reshape(-1)
    p = _to_numpy(pred, "pred").reshape(-1)
    if g.shape != p.shape:
        raise ValueError(f"gt and pred must have the same number of pixels, got {g.size} and {p.size}")
    if g.size == 0:
        raise NoValidDepthError("no pixels to evaluate: gt and pred are empty")
    if not (np.all(np.isfinite(g)) and np.all(g > 0)):
        raise ValueError("gt must be finite and > 0 on the evaluated pixels; mask it with the depth caps first")
    if not (np.all(np.isfinite(p)) and np.all(p > 0)):
        raise ValueError("pred must be finite and > 0 on the evaluated pixels; clamp it to the depth caps first")

    thresh = np.maximum(g / p, p / g)
    a1 = np.mean(thresh < 1.25)
    a2 = np.mean(thresh < 1.25**2)
    a3 = np.mean(thresh < 1.25**3)
    diff = g - p
    rmse = np.sqrt(np.mean(diff**2))
    rmse_log = np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))
    abs_rel = np.mean(np.abs(diff) / g)
    sq_rel = np.mean(diff**2 / g)
    return DepthErrors(
        abs_rel=float(abs_rel),
        sq_rel=float(sq_rel),
        rmse=float(rmse),
        rmse_log=float(rmse_log),
        a1=float(a1),
        a2=float(a2),
        a3=float(a3),
    )


def resize_bilinear(x: ArrayLike, height: int, width: int) -> np.ndarray:
    """Bilinear resize of one map with OpenCV's ``cv2.resize`` (INTER_LINEAR) semantics.

    Pixel centres are aligned (half-pixel convention, source coordinate = (dst + 0.5)·in/out − 0.5,
    clamped at the borders), no anti-aliasing when shrinking. This equals torch's
    ``interpolate(mode="bilinear", align_corners=False, antialias=False)``, which is used here
    because OpenCV is not a dependency.

    Args:
        x: (h, w) map (or (1, h, w), (1, 1, h, w)).
        height, width: output size in pixels.

    Returns:
        (height, width) float64 array.
    """
    arr = _squeeze_to_2d(_to_numpy(x, "x"), "x")
    if height <= 0 or width <= 0:
        raise ValueError(f"output size must be positive, got {height}x{width}")
    if arr.shape == (height, width):
        return arr.copy()
    t = torch.from_numpy(np.ascontiguousarray(arr))[None, None]
    out = F.interpolate(t, size=(height, width), mode="bilinear", align_corners=False, antialias=False)
    return out[0, 0].numpy()


class FrameEvaluation(NamedTuple):
    """Result of one frame: its metrics and the median-scaling ratio (1.0 when not scaling)."""

    errors: DepthErrors
    ratio: float


def evaluate_depth_frame(
    gt_depth_mm: ArrayLike,
    pred: ArrayLike,
    *,
    min_depth: float,
    max_depth: float,
    median_scaling: bool = True,
    resize: Literal["disparity", "depth"] = "disparity",
    pred_kind: Literal["disparity", "depth"] = "disparity",
    pred_depth_scale_factor: float = 1.0,
) -> FrameEvaluation:
    """Evaluate one predicted map against its ground truth with the reference protocol (``evaluate_depth.py``).

    Steps, in the reference's order:

    1. Bring the prediction to the GT size (H0, W0) with :func:`resize_bilinear`. With
       ``resize="disparity"`` (the standalone evaluators) the *disparity* is resized and then
       inverted; with ``resize="depth"`` (EndoDAC's in-training evaluation) the depth is.
    2. Valid mask: min_depth < gt < max_depth (exclusive; NaN GT is never valid). No crop.
    3. pred ← pred · pred_depth_scale_factor.
    4. Median scaling (per image): r = median(gt_valid) / median(pred_valid); pred ← r · pred.
    5. Clamp pred to [min_depth, max_depth] (after scaling).
    6. :func:`compute_depth_errors` on the valid pixels.

    Args:
        gt_depth_mm: (H0, W0) ground-truth depth in mm; 0 or NaN where unknown.
        pred: (h, w) prediction: the scaled disparity of ``disp_to_depth`` (``pred_kind=
            "disparity"``, 1 / network depth units) or a depth map (``pred_kind="depth"``).
            Must be finite and > 0.
        min_depth, max_depth: GT caps in mm (see :data:`DEPTH_CAPS_MM`).
        median_scaling: per-image median scaling (the paper's protocol for monocular models).
            Without it the prediction is taken as mm.
        resize: which quantity is interpolated to the GT size.
        pred_kind: what ``pred`` holds.
        pred_depth_scale_factor: fixed factor applied before median scaling (reference default 1).

    Returns:
        :class:`FrameEvaluation` (errors, ratio); ratio is 1.0 when ``median_scaling`` is off.

    Raises:
        NoValidDepthError: no GT pixel lies inside the caps.
    """
    if resize not in ("disparity", "depth"):
        raise ValueError(f"resize must be 'disparity' or 'depth', got {resize!r}")
    if pred_kind not in ("disparity", "depth"):
        raise ValueError(f"pred_kind must be 'disparity' or 'depth', got {pred_kind!r}")
    if not (0 <= min_depth < max_depth):
        raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
    gt = _squeeze_to_2d(_to_numpy(gt_depth_mm, "gt_depth_mm"), "gt_depth_mm")
    p = _squeeze_to_2d(_to_numpy(pred, "pred"), "pred")
    if not (np.all(np.isfinite(p)) and np.all(p > 0)):
        raise ValueError(
            f"pred ({pred_kind}) must be finite and > 0 everywhere; pass the scaled disparity of "
            "disp_to_depth (not a raw sigmoid that can be 0) or a positive depth map"
        )
    h0, w0 = gt.shape
    # Interpolate the requested quantity, inverting before and/or after as needed.
    if pred_kind != resize:
        p = 1.0 / p
    p = resize_bilinear(p, h0, w0)
    pred_depth = 1.0 / p if resize == "disparity" else p

    with np.errstate(invalid="ignore"):
        mask = (gt > min_depth) & (gt < max_depth)
    if not mask.any():
        raise NoValidDepthError(
            f"no ground-truth pixel inside the caps ({min_depth}, {max_depth}) mm; check the GT units "
            "(millimetres expected) and the data set's caps"
        )
    g = gt[mask]
    pv = pred_depth[mask] * pred_depth_scale_factor
    ratio = 1.0
    if median_scaling:
        ratio = float(np.median(g) / np.median(pv))
        pv = pv * ratio
    pv = np.clip(pv, min_depth, max_depth)
    # A clamp at 0 mm would make the log metrics infinite; keep the reference's cap semantics but
    # never below the smallest positive float.
    pv = np.maximum(pv, np.finfo(np.float64).tiny)
    return FrameEvaluation(compute_depth_errors(g, pv), ratio)


def constant_depth_floor(gt_depth_mm: ArrayLike, *, min_depth: float, max_depth: float) -> DepthErrors:
    """The metrics of a constant depth after median scaling: every valid pixel at median(gt_valid).

    Any constant prediction becomes exactly this after step 4 of :func:`evaluate_depth_frame`, so it is
    the score a model that has learnt no depth structure gets; a model is only useful below it.

    Raises:
        NoValidDepthError: no GT pixel lies inside the caps (min_depth, max_depth) mm.
    """
    gt = _squeeze_to_2d(_to_numpy(gt_depth_mm, "gt_depth_mm"), "gt_depth_mm")
    with np.errstate(invalid="ignore"):
        g = gt[(gt > min_depth) & (gt < max_depth)]
    if g.size == 0:
        raise NoValidDepthError(f"no ground-truth pixel inside the caps ({min_depth}, {max_depth}) mm")
    return compute_depth_errors(g, np.clip(np.full_like(g, np.median(g)), min_depth, max_depth))


@dataclass(frozen=True)
class DepthProtocol:
    """What was done to produce a depth number, so that a report can state it exactly."""

    dataset: str
    split: str
    min_depth: float  # mm, exclusive
    max_depth: float  # mm, exclusive
    median_scaling: bool = True
    resize: Literal["disparity", "depth"] = "disparity"
    pred_depth_scale_factor: float = 1.0

    def __post_init__(self) -> None:
        if not (0 <= self.min_depth < self.max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.resize not in ("disparity", "depth"):
            raise ValueError(f"resize must be 'disparity' or 'depth', got {self.resize!r}")

    @classmethod
    def for_dataset(
        cls,
        dataset: str,
        split: str = "test",
        *,
        median_scaling: bool = True,
        resize: Literal["disparity", "depth"] = "disparity",
    ) -> DepthProtocol:
        """The published caps for ``dataset`` (one of :data:`DEPTH_CAPS_MM`)."""
        key = dataset.lower()
        if key not in DEPTH_CAPS_MM:
            raise ValueError(
                f"no published depth caps for data set {dataset!r} (known: {sorted(DEPTH_CAPS_MM)}); "
                "build DepthProtocol(dataset, split, min_depth=..., max_depth=...) with explicit caps"
            )
        lo, hi = DEPTH_CAPS_MM[key]
        return cls(key, split, lo, hi, median_scaling=median_scaling, resize=resize)

    def describe(self) -> str:
        """One sentence giving the caps, scaling, resizing and split."""
        scaling = "per-image median scaling" if self.median_scaling else "no median scaling (prediction taken as mm)"
        resize = (
            "predicted disparity resized bilinearly to the GT size, then inverted"
            if self.resize == "disparity"
            else "predicted depth resized bilinearly to the GT size"
        )
        factor = "" if self.pred_depth_scale_factor == 1.0 else f", prediction × {self.pred_depth_scale_factor:g}"
        return (
            f"{self.dataset} / {self.split}: GT caps {self.min_depth:g} < d < {self.max_depth:g} mm, "
            f"{resize}{factor}, {scaling}, prediction clamped to [{self.min_depth:g}, {self.max_depth:g}] mm "
            "after scaling, metrics averaged over images"
        )

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["description"] = self.describe()
        return d


@dataclass(frozen=True)
class DepthSummary:
    """Mean metrics over the evaluated images and the median-scaling statistics."""

    protocol: DepthProtocol
    errors: DepthErrors  # unweighted mean over images
    n_frames: int  # frames that entered the mean
    n_skipped: int  # frames without any valid GT pixel
    ratio_median: float | None  # median of the per-image ratios (None without median scaling)
    ratio_std: float | None  # std(ratio / median), population std as the reference
    floor: DepthErrors | None = None  # :func:`constant_depth_floor`, mean over the same images

    def to_dict(self) -> dict[str, Any]:
        out = {
            "protocol": self.protocol.to_dict(),
            "metrics": self.errors.to_dict(),
            "n_frames": self.n_frames,
            "n_skipped": self.n_skipped,
            "ratio_median": self.ratio_median,
            "ratio_std": self.ratio_std,
        }
        if self.floor is not None:
            out["constant_depth_floor"] = self.floor.to_dict()
        return out


@dataclass
class DepthEvaluation:
    """Accumulates per-frame results over a split and summarises them (``evaluate_depth.py``: mean over images).

    Frames with no valid GT pixel are skipped and counted, as EndoDAC drops all-NaN rows.
    """

    protocol: DepthProtocol
    _errors: list[np.ndarray] = field(default_factory=list, repr=False)
    _ratios: list[float] = field(default_factory=list, repr=False)
    _floor: list[np.ndarray] = field(default_factory=list, repr=False)
    n_skipped: int = 0

    def __len__(self) -> int:
        return len(self._errors)

    def add(self, result: FrameEvaluation) -> None:
        """Add an already computed frame."""
        self._errors.append(result.errors.as_array())
        # EndoDAC leaves NaN ratios out of the ratio statistics.
        if self.protocol.median_scaling and math.isfinite(result.ratio):
            self._ratios.append(result.ratio)

    def add_frame(
        self,
        gt_depth_mm: ArrayLike,
        pred: ArrayLike,
        *,
        pred_kind: Literal["disparity", "depth"] = "disparity",
    ) -> FrameEvaluation | None:
        """Evaluate one frame with this protocol; returns None (and counts it) if it has no valid GT."""
        try:
            result = evaluate_depth_frame(
                gt_depth_mm,
                pred,
                min_depth=self.protocol.min_depth,
                max_depth=self.protocol.max_depth,
                median_scaling=self.protocol.median_scaling,
                resize=self.protocol.resize,
                pred_kind=pred_kind,
                pred_depth_scale_factor=self.protocol.pred_depth_scale_factor,
            )
        except NoValidDepthError:
            self.n_skipped += 1
            return None
        self.add(result)
        floor = constant_depth_floor(gt_depth_mm, min_depth=self.protocol.min_depth, max_depth=self.protocol.max_depth)
        self._floor.append(floor.as_array())
        return result

    def summary(self) -> DepthSummary:
        if not self._errors:
            raise ValueError(
                f"no frame was evaluated ({self.n_skipped} skipped without valid GT); check the data "
                "path, the GT units (mm) and the caps"
            )
        mean = np.mean(np.stack(self._errors), axis=0)
        ratio_median = ratio_std = None
        if self._ratios:
            ratios = np.asarray(self._ratios)
            med = float(np.median(ratios))
            ratio_median, ratio_std = med, float(np.std(ratios / med))
        return DepthSummary(
            protocol=self.protocol,
            errors=DepthErrors.from_array(mean),
            n_frames=len(self._errors),
            n_skipped=self.n_skipped,
            ratio_median=ratio_median,
            ratio_std=ratio_std,
            # Frames given through add() carry no ground truth: then there is no floor on the same frames.
            floor=DepthErrors.from_array(np.mean(np.stack(self._floor), axis=0))
            if len(self._floor) == len(self._errors)
            else None,
        )


# ----------------------------------------------------------------------------------------------
# Pose
# ----------------------------------------------------------------------------------------------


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
    gt = _to_numpy(gt_positions, "gt_positions")
    pred = _to_numpy(pred_positions, "pred_positions")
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
    a = _to_numpy(R_pred, "R_pred")
    b = _to_numpy(R_gt, "R_gt")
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
    gt = _to_numpy(gt_rel, "gt_rel")
    pred = _to_numpy(pred_rel, "pred_rel")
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


# ----------------------------------------------------------------------------------------------
# Intrinsics
# ----------------------------------------------------------------------------------------------


def normalise_intrinsics(K: ArrayLike, width: int, height: int) -> np.ndarray:
    """Pixel intrinsics to the normalised (fx/W, fy/H, cx/W, cy/H).

    Args:
        K: (N, 3, 3) or (N, 4, 4) (or a single (3, 3) / (4, 4)) pixel intrinsics for images of
            ``width`` × ``height`` pixels.

    Returns:
        (N, 4) float64.
    """
    k = _to_numpy(K, "K")
    if k.ndim == 2:
        k = k[None]
    if k.ndim != 3 or k.shape[1:] not in ((3, 3), (4, 4)):
        raise ValueError(f"K: expected (N, 3, 3) or (N, 4, 4), got {tuple(k.shape)}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    return np.stack([k[:, 0, 0] / width, k[:, 1, 1] / height, k[:, 0, 2] / width, k[:, 1, 2] / height], axis=1)


@dataclass(frozen=True)
class IntrinsicsSummary:
    """Mean ± std of the normalised intrinsics and the percentage error of the mean (Table 3)."""

    n_frames: int
    mean: tuple[float, float, float, float]  # fx/W, fy/H, cx/W, cy/H
    std: tuple[float, float, float, float]
    reference: tuple[float, float, float, float] | None
    percentage_error: tuple[float, float, float, float] | None  # |mean − ref| / ref · 100
    mean_abs_percentage_error: tuple[float, float, float, float] | None  # mean_i |k_i − ref| / ref · 100

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"n_frames": self.n_frames, "parameters": {}}
        for j, nm in enumerate(INTRINSICS_NAMES):
            out["parameters"][nm] = {
                "mean": self.mean[j],
                "std": self.std[j],
                "reference": None if self.reference is None else self.reference[j],
                "percentage_error": None if self.percentage_error is None else self.percentage_error[j],
                "mean_abs_percentage_error": (
                    None if self.mean_abs_percentage_error is None else self.mean_abs_percentage_error[j]
                ),
            }
        return out


def summarise_intrinsics(
    pred_K_normalised: ArrayLike,
    reference: Sequence[float] | None = SCARED_NORMALISED_INTRINSICS,
) -> IntrinsicsSummary:
    """Summarise learned intrinsics over frames (paper Table 3).

    Args:
        pred_K_normalised: (N, 4) predictions (fx/W, fy/H, cx/W, cy/H), e.g. both SCARED pose
            sequences concatenated (so the mean is weighted by frame count).
        reference: the known normalised values, or None when unknown (no errors then).

    Returns:
        :class:`IntrinsicsSummary`; ``percentage_error`` = |mean − ref| / ref · 100 per parameter,
        and, for information, the mean per-frame absolute percentage error.
    """
    k = _to_numpy(pred_K_normalised, "pred_K_normalised")
    if k.ndim != 2 or k.shape[1] != 4 or k.shape[0] == 0:
        raise ValueError(
            f"pred_K_normalised: expected (N, 4) rows fx/W, fy/H, cx/W, cy/H with N >= 1, got {tuple(k.shape)}; "
            "use normalise_intrinsics() for pixel matrices"
        )
    mean = k.mean(axis=0)
    std = k.std(axis=0)
    ref_t = pe = mape = None
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64).reshape(-1)
        if ref.shape != (4,) or np.any(ref == 0):
            raise ValueError(f"reference must be 4 non-zero values (fx/W, fy/H, cx/W, cy/H), got {reference}")
        ref_t = tuple(float(v) for v in ref)
        pe = tuple(float(v) for v in np.abs(mean - ref) / np.abs(ref) * 100.0)
        mape = tuple(float(v) for v in np.mean(np.abs(k - ref) / np.abs(ref), axis=0) * 100.0)
    return IntrinsicsSummary(
        n_frames=int(k.shape[0]),
        mean=tuple(float(v) for v in mean),  # type: ignore[arg-type]
        std=tuple(float(v) for v in std),  # type: ignore[arg-type]
        reference=ref_t,  # type: ignore[arg-type]
        percentage_error=pe,  # type: ignore[arg-type]
        mean_abs_percentage_error=mape,  # type: ignore[arg-type]
    )


# ----------------------------------------------------------------------------------------------
# Reports
# ----------------------------------------------------------------------------------------------

POSE_PROTOCOL = (
    "{snippet}-frame snippets (one per transform but the last, truncated at the end), relative "
    "transforms chained as C_j = C_(j-1)·T_j; ATE = sqrt(Σ|s·x_pred − x_gt|²)/n with the least-squares "
    "scale s per snippet, in GT translation units (mm on SCARED); RE = mean angle of R_pred·R_gt⁻¹ "
    "over the snippet's positions, in radians; mean ± std over snippets"
)


@dataclass(frozen=True)
class EvaluationResults:
    """Everything one evaluation produced; any part may be missing."""

    depth: tuple[DepthSummary, ...] = ()
    pose: tuple[PoseSequenceResult, ...] = ()
    intrinsics: IntrinsicsSummary | None = None
    label: str = "this run"  # row label in the Markdown tables
    meta: dict[str, str] = field(default_factory=dict)  # e.g. run directory, command, checkpoint
    notes: tuple[str, ...] = ()  # sentences a reader must see before the numbers

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"label": self.label, "meta": dict(self.meta), "notes": list(self.notes)}
        out["depth"] = [d.to_dict() for d in self.depth]
        out["pose"] = [p.to_dict() for p in self.pose]
        if self.pose:
            out["pose_protocol"] = POSE_PROTOCOL.format(snippet=self.pose[0].snippet)
        out["intrinsics"] = None if self.intrinsics is None else self.intrinsics.to_dict()
        return out


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows)]


def format_markdown(results: EvaluationResults) -> str:
    """The report as Markdown: the paper's tables, in its column order, each with its protocol."""
    lines = [f"# Evaluation: {results.label}", ""]
    for key, value in results.meta.items():
        lines.append(f"- {key}: `{value}`")
    if results.meta:
        lines.append("")
    lines += [*results.notes, ""] if results.notes else []
    if results.depth:
        lines += ["## Depth", ""]
        rows = []
        for d in results.depth:
            label = f"{d.protocol.dataset} ({d.protocol.split})"
            rows.append([label, *(f"{v:.3f}" for v in d.errors.as_array())])
            if d.floor is not None:
                rows.append([f"constant depth floor, {label}", *(f"{v:.3f}" for v in d.floor.as_array())])
        lines += _table(["Data", *DEPTH_METRIC_LABELS], rows)
        lines.append("")
        if any(d.floor is not None for d in results.depth):
            lines.append(
                "- Constant depth floor: a constant depth, median-scaled (every pixel at the frame's median ground "
                "truth), on the same frames with the same protocol; a model that learnt depth scores better."
            )
        for d in results.depth:
            ratio = (
                f"; median ratio {d.ratio_median:.4g}, std(ratio/median) {d.ratio_std:.4g}"
                if d.ratio_median is not None
                else ""
            )
            skipped = f" ({d.n_skipped} without valid GT skipped)" if d.n_skipped else ""
            lines.append(f"- Protocol, {d.protocol.describe()}; {d.n_frames} frames{skipped}{ratio}.")
        lines.append("")
    if results.pose:
        lines += ["## Pose", ""]
        header = [
            "Method",
            *(f"ATE ↓ ({p.name})" for p in results.pose),
            *(f"RE ↓ ({p.name}, rad)" for p in results.pose),
        ]
        row = [
            results.label,
            *(f"{p.ate_mean:.4f} ± {p.ate_std:.4f}" for p in results.pose),
            *(f"{p.re_mean:.4f} ± {p.re_std:.4f}" for p in results.pose),
        ]
        lines += _table(header, [row])
        lines.append("")
        lines.append(f"- Protocol: {POSE_PROTOCOL.format(snippet=results.pose[0].snippet)}.")
        for p in results.pose:
            lines.append(f"- {p.name}: {p.n_transforms} transforms, {p.n_snippets} snippets.")
        lines.append("")
    if results.intrinsics is not None:
        it = results.intrinsics
        lines += ["## Intrinsics", ""]
        rows = []
        for j, nm in enumerate(INTRINSICS_NAMES):
            ref = "-" if it.reference is None else f"{it.reference[j]:g}"
            pe = "-" if it.percentage_error is None else f"{it.percentage_error[j]:.2f}"
            rows.append([nm, ref, f"{it.mean[j]:.4f} ± {it.std[j]:.4f}", pe])
        lines += _table(["Intrinsics", "Ground Truth", "Estimated (mean ± std)", "Percentage Error ↓ (%)"], rows)
        lines.append("")
        lines.append(
            f"- Protocol: normalised fx/W, fy/H, cx/W, cy/H over {it.n_frames} frames; percentage error = "
            "|mean − ground truth| / ground truth · 100."
        )
        lines.append("")
    return "\n".join(lines)


def write_report(path_json: str | Path, path_md: str | Path, results: EvaluationResults) -> None:
    """Write ``results`` as JSON (full precision) and as Markdown (:func:`format_markdown`)."""
    pj, pm = Path(path_json), Path(path_md)
    pj.parent.mkdir(parents=True, exist_ok=True)
    pm.parent.mkdir(parents=True, exist_ok=True)
    pj.write_text(json.dumps(results.to_dict(), indent=2, allow_nan=True) + "\n", encoding="utf-8")
    pm.write_text(format_markdown(results), encoding="utf-8")
