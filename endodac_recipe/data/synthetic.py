"""Synthetic endoscopic video with exact ground truth, written in the AF-SfMLearner SCARED layout.

A pinhole camera (default: the SCARED normalised K, fx 0.82 W, fy 1.02 H, cx 0.5 W, cy 0.5 H) moves
smoothly over a tissue-like surface and each pixel's ray is cast exactly against it:

* ``heightfield``: the surface z = D + h(x, y) in the scene frame, h a sum of random sinusoids
  (bounded height and slope), seen from above (the camera looks along +z);
* ``tube``: the inside of a tube along the z axis, radius r(z, theta) = R (1 + sum of sinusoids),
  closed by a height-field end wall at z = D, seen from inside looking down the tube.

The ray of pixel (u, v) (pixel centres at integer coordinates, as the reference's back-projection)
is p(t) = o + t R K^-1 [u, v, 1]^T, so the root t of the surface equation *is* the depth (mm). The
root is found by a bracketed, safeguarded Newton iteration (Newton steps, bisection when a step
leaves the bracket) to 1e-4 mm.

Appearance: a solid procedural texture (so it is fixed to the surface) of reddish tissue with
blotches, pale fat patches, two scales of vessels and fine grain, band-limited per pixel against
aliasing; a point light at the camera (optionally offset) with inverse-square falloff, Lambertian
plus Blinn-Phong specular reflection, an ambient term, vignetting, gamma and Gaussian noise.

Everything is drawn from ``SyntheticConfig.seed``: the same config gives the same files.
Poses: "camera-pose" maps world to camera with the world = the sequence's first camera (as SCARED's
keyframe camera), so P_0 = I and T_k = P_{k+1} P_k^-1 maps camera-k points into camera k+1.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import tifffile
import torch
from PIL import Image

from .errors import DataError
from .scared import (
    SPLIT_FILE_NAMES,
    export_gt_depths,
    export_gt_poses,
    frame_data_path,
    image_path,
    scene_points_path,
    write_split_file,
)

__all__ = [
    "GenerationReport",
    "LightConfig",
    "RenderedFrame",
    "SurfaceConfig",
    "SyntheticConfig",
    "SyntheticScene",
    "TextureConfig",
    "TrajectoryConfig",
    "default_synthetic_root",
    "ensure_synthetic_dataset",
    "generate_synthetic_dataset",
    "sequence_layout",
]

_FORMAT_VERSION = 1
_MARKER = "synthetic_config.json"
_CHUNK_FRAMES = 25
# exp() arguments are kept above this: results that underflow into float32 denormals make every
# later operation on them many times slower on x86 (e^-80 ~ 1.8e-35 is still a normal float).
_EXP_FLOOR = -80.0
_CLEARANCE_MM = 30.0
_MIN_FRAMES_FOR_WORKERS = 100


def _pair(value: Any, name: str, positive: bool = True) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not lo <= hi or (positive and lo <= 0):
        raise ValueError(f"{name} must be (low, high) with {'0 < ' if positive else ''}low <= high, got {(lo, hi)}.")
    return (lo, hi)


def _color(value: Any, name: str) -> tuple[float, float, float]:
    c = tuple(float(v) for v in value)
    if len(c) != 3 or not all(0.0 <= v <= 1.0 for v in c):
        raise ValueError(f"{name} must be three linear RGB values in [0, 1], got {value}.")
    return c  # type: ignore[return-value]


@dataclass
class SurfaceConfig:
    """Geometry of the scene (mm)."""

    kind: str = field(default="heightfield", metadata={"help": "'heightfield' (open surface) or 'tube'"})
    distance_mm: float = field(
        default=70.0,
        metadata={"help": "heightfield: mean surface distance ahead of the mean camera; tube: end-wall distance"},
    )
    distance_jitter: float = field(
        default=0.25, metadata={"help": "each sequence scales distance_mm by U(1 - j, 1 + j)"}
    )
    amplitude_mm: float = field(default=10.0, metadata={"help": "max |h| of the height field (and tube end wall)"})
    wavelength_mm: tuple[float, float] = field(default=(20.0, 80.0), metadata={"help": "height-field wavelengths"})
    num_modes: int = field(default=8, metadata={"help": "sinusoids in the height field"})
    max_slope: float = field(default=0.5, metadata={"help": "bound on |grad h| (keeps every ray's root unique)"})
    tube_radius_mm: float = field(default=25.0, metadata={"help": "tube radius R"})
    tube_bump: float = field(default=0.12, metadata={"help": "max relative radius variation of the tube wall"})
    tube_wavelength_mm: tuple[float, float] = field(default=(15.0, 60.0), metadata={"help": "wall bump wavelengths"})

    def __post_init__(self) -> None:
        if self.kind not in ("heightfield", "tube"):
            raise ValueError(f"SurfaceConfig.kind must be 'heightfield' or 'tube', got {self.kind!r}.")
        self.wavelength_mm = _pair(self.wavelength_mm, "SurfaceConfig.wavelength_mm")
        self.tube_wavelength_mm = _pair(self.tube_wavelength_mm, "SurfaceConfig.tube_wavelength_mm")
        if self.distance_mm <= 0 or self.amplitude_mm < 0 or self.tube_radius_mm <= 0:
            raise ValueError("SurfaceConfig distance_mm and tube_radius_mm must be > 0 and amplitude_mm >= 0.")
        if self.amplitude_mm >= self.distance_mm * (1 - self.distance_jitter) / 2:
            raise ValueError(
                f"SurfaceConfig.amplitude_mm ({self.amplitude_mm}) must be below half of the smallest distance "
                f"({self.distance_mm} * (1 - {self.distance_jitter})) so the camera stays clear of the surface."
            )
        if not 0 <= self.distance_jitter < 0.5:
            raise ValueError(f"SurfaceConfig.distance_jitter must be in [0, 0.5), got {self.distance_jitter}.")
        if not 0 <= self.tube_bump < 0.5:
            raise ValueError(f"SurfaceConfig.tube_bump must be in [0, 0.5), got {self.tube_bump}.")
        if not 0 < self.max_slope <= 1.0:
            raise ValueError(f"SurfaceConfig.max_slope must be in (0, 1], got {self.max_slope}.")
        if self.num_modes < 1:
            raise ValueError(f"SurfaceConfig.num_modes must be >= 1, got {self.num_modes}.")


@dataclass
class TextureConfig:
    """Procedural tissue albedo (linear RGB), fixed to the surface."""

    base_color: tuple[float, float, float] = (0.72, 0.30, 0.26)
    dark_color: tuple[float, float, float] = (0.48, 0.11, 0.11)
    fat_color: tuple[float, float, float] = (0.88, 0.66, 0.48)
    vessel_color: tuple[float, float, float] = (0.36, 0.03, 0.06)
    blotch_strength: float = field(default=0.6, metadata={"help": "0 disables the dark blotches"})
    fat_fraction: float = field(default=0.08, metadata={"help": "approximate fraction of pale fat, 0 disables"})
    vessel_strength: float = field(default=0.75, metadata={"help": "0 disables the vessels"})
    grain_strength: float = field(default=0.12, metadata={"help": "relative amplitude of the fine grain"})
    blotch_wavelength_mm: tuple[float, float] = (12.0, 40.0)
    vessel_wavelength_mm: tuple[float, float] = (10.0, 30.0)
    small_vessel_wavelength_mm: tuple[float, float] = (4.0, 10.0)
    grain_wavelength_mm: tuple[float, float] = (1.2, 3.0)
    modes_per_field: int = field(default=8, metadata={"help": "sinusoids per texture field"})

    def __post_init__(self) -> None:
        for name in ("base_color", "dark_color", "fat_color", "vessel_color"):
            setattr(self, name, _color(getattr(self, name), f"TextureConfig.{name}"))
        for name in ("blotch", "vessel", "small_vessel", "grain"):
            name = f"{name}_wavelength_mm"
            setattr(self, name, _pair(getattr(self, name), f"TextureConfig.{name}"))
        if not 0 <= self.fat_fraction < 0.5:
            raise ValueError(f"TextureConfig.fat_fraction must be in [0, 0.5), got {self.fat_fraction}.")
        for name in ("blotch_strength", "vessel_strength", "grain_strength"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"TextureConfig.{name} must be in [0, 1], got {getattr(self, name)}.")
        if self.modes_per_field < 1:
            raise ValueError("TextureConfig.modes_per_field must be >= 1.")


@dataclass
class LightConfig:
    """A point light at the camera with inverse-square falloff; Lambertian + specular reflection."""

    power: float = field(default=1.0, metadata={"help": "exposure: linear radiance scale"})
    reference_distance_mm: float | None = field(
        default=None,
        metadata={"help": "distance (mm) where the falloff is 1; None: the surface's typical depth"},
    )
    ambient: float = field(default=0.03, metadata={"help": "light that does not depend on the geometry"})
    diffuse: float = field(default=0.95, metadata={"help": "Lambertian weight"})
    specular: float = field(default=0.35, metadata={"help": "Blinn-Phong weight (0: no highlights)"})
    shininess: float = field(default=40.0, metadata={"help": "Blinn-Phong exponent"})
    offset_mm: tuple[float, float, float] = field(
        default=(0.0, 0.0, 0.0), metadata={"help": "light position in the camera frame (mm)"}
    )
    gamma: float = field(default=2.2, metadata={"help": "display gamma applied to the linear image (1: none)"})

    def __post_init__(self) -> None:
        self.offset_mm = tuple(float(v) for v in self.offset_mm)  # type: ignore[assignment]
        if len(self.offset_mm) != 3:
            raise ValueError(f"LightConfig.offset_mm must have 3 values, got {self.offset_mm}.")
        if self.reference_distance_mm is not None and self.reference_distance_mm <= 0:
            raise ValueError(
                f"LightConfig.reference_distance_mm must be > 0 or None, got {self.reference_distance_mm}."
            )
        if self.power <= 0 or self.gamma <= 0 or self.shininess <= 0:
            raise ValueError("LightConfig power, gamma and shininess must be > 0.")
        if min(self.ambient, self.diffuse, self.specular) < 0:
            raise ValueError("LightConfig ambient, diffuse and specular must be >= 0.")


@dataclass
class TrajectoryConfig:
    """Smooth camera motion: a sum of slow sinusoids per axis, scaled to the mean motion per frame."""

    speed_mm_per_frame: float = field(default=1.0, metadata={"help": "mean translation per frame (mm)"})
    rotation_deg_per_frame: float = field(default=0.3, metadata={"help": "mean rotation per frame (degrees)"})
    period_frames: tuple[float, float] = field(default=(120.0, 360.0), metadata={"help": "sinusoid periods"})
    max_tilt_deg: float = field(default=25.0, metadata={"help": "bound on the camera's tilt from the z axis"})

    def __post_init__(self) -> None:
        self.period_frames = _pair(self.period_frames, "TrajectoryConfig.period_frames")
        if self.speed_mm_per_frame < 0 or self.rotation_deg_per_frame < 0:
            raise ValueError("TrajectoryConfig speed and rotation per frame must be >= 0.")
        if not 0 < self.max_tilt_deg <= 40:
            raise ValueError(f"TrajectoryConfig.max_tilt_deg must be in (0, 40], got {self.max_tilt_deg}.")


@dataclass
class SyntheticConfig:
    """Everything that defines a synthetic data set; the same config (seed included) gives the same files.

    The frames are split into ``num_sequences`` sequences (``datasetN/keyframe1``); the last
    ``test_sequences`` make the test split (and the pose sequences ``sequence1``, ``sequence2``),
    the ``val_sequences`` before them the val split, the rest the train split.
    """

    width: int = 320
    height: int = 256
    fx: float = field(default=0.82, metadata={"help": "normalised focal length x (times width = pixels)"})
    fy: float = field(default=1.02, metadata={"help": "normalised focal length y (times height = pixels)"})
    cx: float = field(default=0.5, metadata={"help": "normalised principal point x"})
    cy: float = field(default=0.5, metadata={"help": "normalised principal point y"})
    num_frames: int = field(default=360, metadata={"help": "total frames over all sequences"})
    num_sequences: int = field(default=6, metadata={"help": "independent scenes / trajectories"})
    val_sequences: int = 1
    test_sequences: int = 2
    seed: int = 0
    noise_std: float = field(default=0.01, metadata={"help": "Gaussian noise on [0, 1] pixel values; 0 disables"})
    vignetting: float = field(default=0.3, metadata={"help": "relative darkening at the image corners; 0 disables"})
    scene_points: str = field(
        default="eval",
        metadata={"help": "'all': scene_points TIFF for every frame; 'eval': only val/test sequences"},
    )
    png_compress_level: int = field(
        default=0, metadata={"help": "PNG zlib level, lossless either way (0: fastest, 1.5x larger files)"}
    )
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    light: LightConfig = field(default_factory=LightConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)

    def __post_init__(self) -> None:
        nested = (
            ("surface", SurfaceConfig),
            ("texture", TextureConfig),
            ("light", LightConfig),
            ("trajectory", TrajectoryConfig),
        )
        for name, cls in nested:
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, cls(**value))
        if self.width < 8 or self.height < 8:
            raise ValueError(f"SyntheticConfig size must be at least 8x8, got {self.width}x{self.height}.")
        if min(self.fx, self.fy) <= 0:
            raise ValueError("SyntheticConfig fx and fy must be > 0 (normalised: pixels / width or height).")
        if self.num_sequences < 1 or self.val_sequences < 0 or self.test_sequences < 0:
            raise ValueError("SyntheticConfig needs num_sequences >= 1 and val/test_sequences >= 0.")
        if self.val_sequences + self.test_sequences >= self.num_sequences:
            raise ValueError(
                f"SyntheticConfig: val_sequences ({self.val_sequences}) + test_sequences ({self.test_sequences}) must "
                f"leave at least one training sequence out of num_sequences ({self.num_sequences})."
            )
        if self.test_sequences > 2:
            raise ValueError("SyntheticConfig.test_sequences must be 0, 1 or 2 (pose sequences sequence1/2).")
        if self.num_frames < 3 * self.num_sequences:
            raise ValueError(
                f"SyntheticConfig: num_frames ({self.num_frames}) must give every one of the {self.num_sequences} "
                "sequences at least 3 frames (a target and two neighbours)."
            )
        if self.scene_points not in ("all", "eval"):
            raise ValueError(f"SyntheticConfig.scene_points must be 'all' or 'eval', got {self.scene_points!r}.")
        if self.noise_std < 0 or not 0 <= self.vignetting < 1:
            raise ValueError("SyntheticConfig needs noise_std >= 0 and vignetting in [0, 1).")
        if not 0 <= self.png_compress_level <= 9:
            raise ValueError("SyntheticConfig.png_compress_level must be in 0..9.")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 pixel intrinsics at (height, width)."""
        return np.array(
            [
                [self.fx * self.width, 0.0, self.cx * self.width],
                [0.0, self.fy * self.height, self.cy * self.height],
                [0.0, 0.0, 1.0],
            ]
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested dict (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SyntheticConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown SyntheticConfig keys {sorted(unknown)}; valid keys: {sorted(names)}.")
        return cls(**data)

    def sequence_lengths(self) -> list[int]:
        """Frames per sequence (the remainder goes to the first sequences)."""
        base, extra = divmod(self.num_frames, self.num_sequences)
        return [base + (1 if i < extra else 0) for i in range(self.num_sequences)]

    def sequence_roles(self) -> list[str]:
        """'train', 'val' or 'test' per sequence."""
        n_train = self.num_sequences - self.val_sequences - self.test_sequences
        return ["train"] * n_train + ["val"] * self.val_sequences + ["test"] * self.test_sequences


@dataclass
class RenderedFrame:
    """One rendered view.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 depth (camera z) in mm.
        points: (H, W, 3) float32 X, Y, Z in the camera frame (mm), the scene_points content.
    """

    image: np.ndarray
    depth: np.ndarray
    points: np.ndarray


def _rodrigues(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    axis = rotvec / angle
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Column-wise dot product of (3, N) tensors, as (1, N)."""
    return (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).unsqueeze(0)


def _normalise(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(unit columns, lengths (1, N)) of a (3, N) tensor."""
    length = _dot(a, a).sqrt_().clamp_min_(1e-9)
    return a / length, length


def _rotation_angle(rot: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)))


def _solve_bracketed(
    fn: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    lo: torch.Tensor,
    hi: torch.Tensor,
    start: torch.Tensor | None = None,
    tol: float = 1e-4,
    ftol: float = 2e-5,
    max_iter: int = 60,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Root of f on [lo, hi] with f(lo) <= 0 <= f(hi), vectorised: Newton steps, and bisection when a
    step would leave the bracket (non-finite steps fail that test too).

    ``fn(t)`` returns (f, df/dt, extra); returns (t, extra at the last evaluation). A pixel stops
    once |f| <= ``ftol`` (mm, about float32 resolution at 100 mm); the loop ends when every pixel's
    last step is below ``tol`` (mm).
    """
    t = 0.5 * (lo + hi) if start is None else torch.minimum(torch.maximum(start, lo), hi)
    extra = None
    change = torch.tensor(float("inf"))
    for _ in range(max_iter):
        f, df, extra = fn(t)
        below = f < 0
        lo = torch.where(below, t, lo)
        hi = torch.where(below, hi, t)
        step = t - f / df
        t_new = torch.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        t_new = torch.where(f.abs() <= ftol, t, t_new)
        change = (t_new - t).abs().max()
        t = t_new
        if change < tol:
            break
    else:
        raise RuntimeError(f"ray casting did not converge (last change {float(change):.3g} mm); report this config.")
    return t, extra


def sequence_layout(config: SyntheticConfig) -> list[tuple[str, str, int]]:
    """(folder, role, frames) per sequence: ``("dataset1/keyframe1", "train", 60)``, ..."""
    return [
        (f"dataset{i + 1}/keyframe1", role, length)
        for i, (role, length) in enumerate(zip(config.sequence_roles(), config.sequence_lengths()))
    ]


class SyntheticScene:
    """One random scene (surface, texture, trajectory) and its renderer.

    Scene frame: the camera wanders around the origin (kept at least 30 mm in front of the surface)
    and looks along +z; the
    height field's mean plane is z = :attr:`surface_distance_mm` (``surface.distance_mm`` times a
    per-scene factor); the tube's axis is the z axis and its end wall lies at that z.

    Args:
        config: the data set config (size, intrinsics and all parameters).
        seed: seeds the scene; ``SyntheticConfig.seed`` and the sequence number give it in the generator.
        num_frames: trajectory length.
    """

    def __init__(self, config: SyntheticConfig, seed: int | tuple[int, ...], num_frames: int) -> None:
        self.config = config
        self.num_frames = int(num_frames)
        self._buffers: dict[str, torch.Tensor] = {}
        rng = np.random.default_rng(seed)
        sc, tx = config.surface, config.texture
        #: this scene's surface distance (mm): the height field's mean plane / the tube's end wall is z = this.
        self.surface_distance_mm = sc.distance_mm * float(rng.uniform(1 - sc.distance_jitter, 1 + sc.distance_jitter))
        typical = self.surface_distance_mm if sc.kind == "heightfield" else 1.5 * sc.tube_radius_mm
        self._light_reference = config.light.reference_distance_mm or typical
        # Height field: amplitudes proportional to wavelength (similar slope per mode), then scaled to the
        # height bound and the slope bound; sum |a| bounds |h| and sum |a||k| bounds |grad h|.
        lam = np.exp(rng.uniform(np.log(sc.wavelength_mm[0]), np.log(sc.wavelength_mm[1]), sc.num_modes))
        ang = rng.uniform(0, 2 * np.pi, sc.num_modes)
        k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        amp = lam * rng.uniform(0.5, 1.0, sc.num_modes)
        amp *= sc.amplitude_mm / amp.sum() if amp.sum() > 0 else 0.0
        slope = float(np.sum(np.abs(amp) * np.linalg.norm(k, axis=1)))
        if slope > sc.max_slope:
            amp *= sc.max_slope / slope
        self._h_k = torch.tensor(k, dtype=torch.float32)  # (M, 2)
        self._h_phi = torch.tensor(rng.uniform(0, 2 * np.pi, (sc.num_modes, 1)), dtype=torch.float32)
        self._h_a = torch.tensor(amp[None, :], dtype=torch.float32)  # (1, M)
        self._h_ak = torch.tensor((amp[:, None] * k).T, dtype=torch.float32)  # (2, M): gradient weights
        self._h_bound = float(np.abs(amp).sum())
        # Tube wall: r = R (1 + sum b cos(kappa z + m theta + psi)), m integer so theta wraps.
        n_t = sc.num_modes
        t_lam = np.exp(rng.uniform(np.log(sc.tube_wavelength_mm[0]), np.log(sc.tube_wavelength_mm[1]), n_t))
        b = rng.uniform(0.5, 1.0, n_t)
        b *= sc.tube_bump / b.sum()
        kappa = 2 * np.pi / t_lam * rng.choice([-1.0, 1.0], n_t)
        m_theta = rng.integers(1, 6, n_t).astype(np.float64)
        self._t_kappa = torch.tensor(kappa[:, None], dtype=torch.float32)  # (M, 1)
        self._t_m = torch.tensor(m_theta[:, None], dtype=torch.float32)
        self._t_psi = torch.tensor(rng.uniform(0, 2 * np.pi, (n_t, 1)), dtype=torch.float32)
        self._t_b = torch.tensor(b[None, :], dtype=torch.float32)  # (1, M)
        self._t_bk = torch.tensor(np.stack([b * kappa, b * m_theta]), dtype=torch.float32)  # (2, M)
        # Texture: 5 unit-variance solid fields (blotch, fat, vessels, small vessels, grain).
        m = tx.modes_per_field
        ranges = [
            tx.blotch_wavelength_mm,
            tx.blotch_wavelength_mm,
            tx.vessel_wavelength_mm,
            tx.small_vessel_wavelength_mm,
            tx.grain_wavelength_mm,
        ]
        dirs, lams = [], []
        for lo, hi in ranges:
            d = rng.normal(size=(m, 3))
            dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
            lams.append(np.exp(rng.uniform(np.log(lo), np.log(hi), m)))
        knorm = 2 * np.pi / np.concatenate(lams)
        kvec = np.concatenate(dirs) * knorm[:, None]
        self._x_k = torch.tensor(kvec, dtype=torch.float32)  # (5m, 3)
        self._x_phi = torch.tensor(rng.uniform(0, 2 * np.pi, (5 * m, 1)), dtype=torch.float32)
        mix = np.zeros((5, 5 * m))
        for f in range(5):
            mix[f, f * m : (f + 1) * m] = np.sqrt(2.0 / m)
        self._x_mix = torch.tensor(mix, dtype=torch.float32)  # (5, 5m): sums of unit variance
        self._x_mean = torch.full((1, m), 1.0 / m)
        # exp(-sigma^2 |k|^2 / 2) with sigma = footprint / 2, for the 2m fine modes.
        self._x_fine_k2 = torch.tensor(-0.125 * knorm[3 * m :, None] ** 2, dtype=torch.float32)  # (2m, 1)
        self._base, self._dark, self._fat, self._vessel = (
            torch.tensor(c, dtype=torch.float32)[:, None]
            for c in (tx.base_color, tx.dark_color, tx.fat_color, tx.vessel_color)
        )
        self._fat_threshold = math.sqrt(2) * _erfinv(1 - 2 * tx.fat_fraction) if tx.fat_fraction > 0 else 0.0
        self._trajectory(rng)
        # Camera rays (camera frame, z = 1) for pixel centres at integer coordinates.
        kk = config.K
        v, u = np.meshgrid(np.arange(config.height), np.arange(config.width), indexing="ij")
        rays = np.stack([(u - kk[0, 2]) / kk[0, 0], (v - kk[1, 2]) / kk[1, 1], np.ones_like(u, dtype=float)], -1)
        # All per-pixel tensors are channels-first (C, N): contiguous rows make the elementwise work fast.
        self._rays = torch.tensor(rays.reshape(-1, 3).T.copy(), dtype=torch.float32)  # (3, N)
        self._ray_len = self._rays.norm(dim=0, keepdim=True)  # (1, N)
        self._unit_rays = self._rays / self._ray_len
        half_diag = np.hypot(config.width / 2, config.height / 2)
        radius2 = ((u + 0.5 - config.width / 2) ** 2 + (v + 0.5 - config.height / 2) ** 2) / half_diag**2
        self._vignette = torch.tensor((1.0 - config.vignetting * radius2).reshape(1, -1), dtype=torch.float32)

    # ----------------------------------------------------------------- trajectory
    def _trajectory(self, rng: np.random.Generator) -> None:
        tr, sc = self.config.trajectory, self.config.surface
        n = self.num_frames
        t = np.arange(n, dtype=np.float64)

        def wander(weights: tuple[float, float, float]) -> np.ndarray:
            out = np.zeros((n, 3))
            for axis in range(3):
                for _ in range(2):
                    omega = 2 * np.pi / rng.uniform(*tr.period_frames)
                    out[:, axis] += weights[axis] * rng.normal() * np.sin(omega * t + rng.uniform(0, 2 * np.pi))
            return out

        tube = sc.kind == "tube"
        pos = wander((0.3, 0.3, 1.0) if tube else (1.0, 1.0, 0.35))
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1).mean() if n > 1 else 0.0
        pos *= tr.speed_mm_per_frame / steps if steps > 0 else 0.0
        pos -= pos.mean(axis=0)
        # Keep the camera at least _CLEARANCE_MM in front of the surface's highest point (a shift, so
        # the speed stays exact).
        limit = self.surface_distance_mm - self._h_bound - _CLEARANCE_MM
        if pos[:, 2].max() > limit:
            pos[:, 2] -= pos[:, 2].max() - limit
        if tube:
            lateral = np.linalg.norm(pos[:, :2], axis=1).max()
            limit = 0.35 * sc.tube_radius_mm * (1 - sc.tube_bump)
            if lateral > limit:
                pos[:, :2] *= limit / lateral
        angles = wander((1.0, 1.0, 1.0))
        target = math.radians(tr.rotation_deg_per_frame)
        for _ in range(4):  # rotation angle is nearly linear in the scale: a few fixed-point steps
            rots = [_rodrigues(a) for a in angles]
            rel = np.mean([_rotation_angle(rots[i].T @ rots[i + 1]) for i in range(n - 1)]) if n > 1 else 0.0
            if rel <= 0:
                break
            angles *= target / rel
        tilt_limit = math.radians(tr.max_tilt_deg)
        for _ in range(3):  # tilt = angle between the optical axis and the scene's z axis
            rots = np.stack([_rodrigues(a) for a in angles])
            tilt = float(np.arccos(np.clip(rots[:, 2, 2], -1, 1)).max())
            if tilt <= tilt_limit:
                break
            angles[:, :2] *= 0.98 * tilt_limit / tilt
        self._positions = pos
        self._rotations = np.stack([_rodrigues(a) for a in angles])

    def camera_to_scene(self, frame: int) -> np.ndarray:
        """(4, 4) float64 camera-to-scene transform of trajectory frame ``frame``."""
        out = np.eye(4)
        out[:3, :3] = self._rotations[frame]
        out[:3, 3] = self._positions[frame]
        return out

    def world_to_camera(self, frame: int) -> np.ndarray:
        """SCARED "camera-pose" of ``frame``: (4, 4) world-to-camera, world = the first camera (P_0 = I)."""
        return np.linalg.inv(self.camera_to_scene(frame)) @ self.camera_to_scene(0)

    # ----------------------------------------------------------------- geometry
    # Shapes: origin (3, 1), dirs (3, N) with camera-frame z = 1, t (N,), points (3, N), normals (3, N).
    def _buffer(self, name: str, rows: int, cols: int) -> torch.Tensor:
        # Large intermediates are reused across frames: a fresh 10 MB tensor per operation costs more
        # in page faults than the arithmetic itself.
        buf = self._buffers.get(name)
        if buf is None or buf.shape != (rows, cols):
            buf = self._buffers[name] = torch.empty(rows, cols)
        return buf

    def _height(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        m, n = self._h_k.shape[0], xy.shape[1]
        phase = torch.mm(self._h_k, xy, out=self._buffer("h_phase", m, n)).add_(self._h_phi)  # (M, N)
        h = (self._h_a @ torch.sin(phase, out=self._buffer("h_sin", m, n))).squeeze(0)
        grad = self._h_ak @ torch.cos(phase, out=self._buffer("h_cos", m, n))  # (2, N)
        return h, grad

    def _cast_heightfield(
        self, origin: torch.Tensor, dirs: torch.Tensor, plane_z: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        dz = dirs[2]
        if bool((dz <= 1e-6).any()):
            raise DataError("synthetic camera looks away from the surface; lower TrajectoryConfig.max_tilt_deg.")
        oz = float(origin[2, 0])
        top = plane_z - self._h_bound - oz
        if top <= 1.0:
            raise DataError(
                "synthetic camera is inside the surface; increase SurfaceConfig.distance_mm or lower the "
                "trajectory speed."
            )
        lo = top / dz
        hi = (plane_z + self._h_bound - oz) / dz + 1e-3

        def fn(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            xy = origin[:2] + t * dirs[:2]
            h, grad = self._height(xy)
            f = oz + t * dz - plane_z - h
            df = dz - grad[0] * dirs[0] - grad[1] * dirs[1]
            return f, df, grad

        t, grad = _solve_bracketed(fn, lo, hi, start=(plane_z - oz) / dz)
        normal, _ = _normalise(torch.cat([grad, -torch.ones_like(grad[:1])], 0))
        return t, normal

    def _wall(self, p: torch.Tensor, d: torch.Tensor | None = None):
        x, y, z = p[0], p[1], p[2]
        rho = torch.sqrt(x * x + y * y).clamp_min(1e-6)
        theta = torch.atan2(y, x)
        phase = self._t_kappa * z + self._t_m * theta + self._t_psi  # (M, N)
        radius0 = self.config.surface.tube_radius_mm
        r = radius0 * (1 + (self._t_b @ torch.cos(phase)).squeeze(0))
        r_z, r_theta = -radius0 * (self._t_bk @ torch.sin(phase))  # d r / d z, d r / d theta
        f = rho - r
        if d is None:
            return f, rho, r_z, r_theta
        drho = (x * d[0] + y * d[1]) / rho
        dtheta = (x * d[1] - y * d[0]) / (rho * rho)
        df = drho - r_z * d[2] - r_theta * dtheta
        return f, df, (rho, r_z, r_theta)

    def _cast_tube(self, origin: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sc = self.config.surface
        t_cap, n_cap = self._cast_heightfield(origin, dirs, self.surface_distance_mm)
        a = (dirs[0] ** 2 + dirs[1] ** 2).clamp_min(1e-12)
        b = 2 * (origin[0] * dirs[0] + origin[1] * dirs[1])
        c0 = float(origin[0, 0] ** 2 + origin[1, 0] ** 2)

        def exit_time(radius: float) -> torch.Tensor:
            return (-b + torch.sqrt(b * b - 4 * a * (c0 - radius**2))) / (2 * a)

        t_lo = exit_time(sc.tube_radius_mm * (1 - sc.tube_bump))
        t_hi = exit_time(sc.tube_radius_mm * (1 + sc.tube_bump)) + 1e-3
        wall = t_lo < t_cap
        t = t_cap.clone()
        normal = n_cap.clone()
        if bool(wall.any()):
            idx = wall.nonzero().squeeze(1)
            d = dirs[:, idx]
            lo, end = t_lo[idx], torch.minimum(t_hi[idx], t_cap[idx])
            # March to the first sign change, so a grazing ray finds its first hit, not a later one.
            found = torch.zeros_like(lo, dtype=torch.bool)
            b_lo, b_hi = lo.clone(), end.clone()
            prev = lo
            for j in range(1, 9):
                tj = lo + (end - lo) * (j / 8)
                f, *_ = self._wall(origin + tj * d)
                new = (~found) & (f >= 0)
                b_lo = torch.where(new, prev, b_lo)
                b_hi = torch.where(new, tj, b_hi)
                found |= new
                prev = tj
            if bool(found.any()):
                sel = found.nonzero().squeeze(1)
                dd = d[:, sel]

                def fn(tt: torch.Tensor):
                    return self._wall(origin + tt * dd, dd)

                t_wall, (rho, r_z, r_theta) = _solve_bracketed(fn, b_lo[sel], b_hi[sel])
                p = origin + t_wall * dd
                x, y = p[0], p[1]
                grad = torch.stack([x / rho + r_theta * y / rho**2, y / rho - r_theta * x / rho**2, -r_z])
                n_wall, _ = _normalise(-grad)  # F = rho - r grows outwards; the visible side faces inwards
                rows = idx[sel]
                t[rows] = t_wall
                normal[:, rows] = n_wall
        return t, normal

    # ----------------------------------------------------------------- appearance
    def _albedo(self, p: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
        """(3, N) linear albedo at surface points p (3, N) with pixel footprints (N,) in mm."""
        tx = self.config.texture
        m = tx.modes_per_field
        n = p.shape[1]
        s = torch.mm(self._x_k, p, out=self._buffer("x_phase", 5 * m, n)).add_(self._x_phi).sin_()  # (5m, N)
        raw = self._x_mix @ s  # (5, N) unit-variance fields
        # Gaussian pre-filter of the fine sinusoids (small vessels, grain) over the pixel footprint,
        # against aliasing; the coarse fields never alias at 30-150 mm.
        att = torch.mul(self._x_fine_k2, footprint.square(), out=self._buffer("x_att", 2 * m, n))
        att.clamp_min_(_EXP_FLOOR).exp_()  # (2m, N)
        grain = self._x_mix[4:5, 4 * m :] @ (s[4 * m :] * att[m:])
        small_contrast = self._x_mean @ att[:m]
        blotch, fatf, large_f, small_f = raw[0:1], raw[1:2], raw[2:3], raw[3:4]
        albedo = self._base * (1 + 0.25 * tx.blotch_strength * blotch)
        albedo = torch.lerp(albedo, self._dark, torch.sigmoid(2.5 * (blotch - 1.0)) * tx.blotch_strength)
        if tx.fat_fraction > 0:
            albedo = torch.lerp(albedo, self._fat, torch.sigmoid(5.0 * (fatf - self._fat_threshold)))
        large = torch.exp(-((large_f / 0.16) ** 2).clamp_max_(-_EXP_FLOOR))
        small = 0.6 * torch.exp(-((small_f / 0.12) ** 2).clamp_max_(-_EXP_FLOOR)) * small_contrast
        vessel = (tx.vessel_strength * torch.maximum(large, small)).clamp(0, 1)
        albedo = torch.lerp(albedo, self._vessel, vessel)
        return (albedo * (1 + tx.grain_strength * grain)).clamp(0, 1)

    def render(self, camera_to_scene: np.ndarray, noise_seed: int | tuple[int, ...] | None = None) -> RenderedFrame:
        """Ray-cast and shade one view.

        Args:
            camera_to_scene: (4, 4) camera-to-scene transform (e.g. :meth:`camera_to_scene`).
            noise_seed: seeds the sensor noise of this frame (None: no noise).
        """
        cfg = self.config
        with torch.no_grad():
            c2s = torch.tensor(camera_to_scene, dtype=torch.float32)
            rot, origin = c2s[:3, :3], c2s[:3, 3:]
            dirs = rot @ self._rays  # (3, N); camera-frame z is 1, so the ray parameter t is the depth
            if cfg.surface.kind == "heightfield":
                depth, normal = self._cast_heightfield(origin, dirs, self.surface_distance_mm)
            else:
                depth, normal = self._cast_tube(origin, dirs)
            p = origin + depth * dirs
            # The view direction does not depend on the hit: -R r / |r|; the camera distance is depth |r|.
            view = -(rot @ self._unit_rays)
            lc = cfg.light
            n_dot_v = _dot(normal, view)
            if any(lc.offset_mm):
                light_pos = origin + rot @ torch.tensor(lc.offset_mm, dtype=torch.float32)[:, None]
                light_dir, dist_light = _normalise(light_pos - p)
                diffuse = _dot(normal, light_dir).clamp_min(0)
                half, _ = _normalise(light_dir + view)
                n_dot_h = _dot(normal, half).clamp_min(1e-30)
            else:  # light at the camera centre: light direction = view = half vector
                dist_light = depth * self._ray_len
                diffuse = n_dot_v.clamp_min(0)
                n_dot_h = n_dot_v.clamp_min(1e-30)
            footprint = depth / float(cfg.K[0, 0]) / n_dot_v.squeeze(0).abs().clamp_min(0.25)
            albedo = self._albedo(p, footprint)
            # Point light: inverse-square falloff, Lambertian + Blinn-Phong (highlights), ambient.
            falloff = (self._light_reference / dist_light.clamp_min(1e-3)) ** 2
            spec = torch.exp((lc.shininess * n_dot_h.log()).clamp_min_(_EXP_FLOOR))
            radiance = albedo * (lc.ambient + lc.diffuse * diffuse * falloff) + lc.specular * spec * falloff
            linear = (lc.power * radiance * self._vignette).clamp(0, 1)
            image = linear ** (1.0 / lc.gamma)
            if noise_seed is not None and cfg.noise_std > 0:
                gen = torch.Generator().manual_seed(int(np.random.default_rng(noise_seed).integers(2**62)))
                image = image + cfg.noise_std * torch.randn(image.shape, generator=gen)
            image8 = (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8)
            points = self._rays * depth
        h, w = cfg.height, cfg.width
        return RenderedFrame(
            image=image8.T.reshape(h, w, 3).numpy(),
            depth=depth.reshape(h, w).numpy().astype(np.float32),
            points=points.T.reshape(h, w, 3).numpy().astype(np.float32),
        )

    def frames(self, noise_seed: int | tuple[int, ...] | None = None) -> Iterator[RenderedFrame]:
        """Render the whole trajectory in order; frame i's noise is seeded by (noise_seed, i)."""
        for i in range(self.num_frames):
            seed = None if noise_seed is None else (*np.atleast_1d(noise_seed).tolist(), i)
            yield self.render(self.camera_to_scene(i), seed)  # type: ignore[arg-type]


def _erfinv(y: float) -> float:
    return float(torch.erfinv(torch.tensor(y, dtype=torch.float64)))


@dataclass
class GenerationReport:
    """What :func:`generate_synthetic_dataset` wrote and how fast."""

    root: Path
    frames: int
    seconds: float
    frames_per_second: float
    folders: list[str]


def _frame_json(config: SyntheticConfig, pose: np.ndarray, index: int) -> str:
    k = config.K.tolist()
    data = {
        "camera-calibration": {
            "KL": k,
            "KR": k,
            "DL": [[0.0] * 5],
            "DR": [[0.0] * 5],
            "R": np.eye(3).tolist(),
            "T": [[0.0], [0.0], [0.0]],
        },
        "camera-pose": pose.tolist(),
        "timestamp": int(round(index * 1e6 / 30)),
    }
    return json.dumps(data)


@dataclass(frozen=True)
class _Chunk:
    """Frames [start, stop) of sequence ``number`` (a unit of work for one process)."""

    number: int
    folder: str
    length: int
    start: int
    stop: int
    with_points: bool


def _render_chunk(root: str, config: SyntheticConfig, chunk: _Chunk) -> int:
    # The scene is rebuilt from its seed in every chunk, so chunks are independent and identical to
    # rendering the sequence in one go.
    scene = SyntheticScene(config, (config.seed, chunk.number), chunk.length)
    for i in range(chunk.start, chunk.stop):
        frame = scene.render(scene.camera_to_scene(i), (config.seed, chunk.number, 1, i))
        png = image_path(root, chunk.folder, i + 1)
        Image.fromarray(frame.image).save(png, compress_level=config.png_compress_level)
        frame_data_path(root, chunk.folder, i + 1).write_text(_frame_json(config, scene.world_to_camera(i), i))
        if chunk.with_points:
            # Interleaved RGB-style samples, as SCARED's files (OpenCV then reads them as Z, Y, X).
            tifffile.imwrite(scene_points_path(root, chunk.folder, i + 1), frame.points, photometric="rgb")
    return chunk.stop - chunk.start


def _init_worker() -> None:
    # One intra-op thread per worker process: the processes share the cores, and OpenMP threads that
    # spin against other processes' threads are many times slower on a busy machine.
    torch.set_num_threads(1)


def generate_synthetic_dataset(
    output: Path | str,
    config: SyntheticConfig | None = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
    workers: int | None = None,
) -> GenerationReport:
    """Render ``config`` into ``output`` in the AF-SfMLearner SCARED layout, with split files and
    ground-truth exports (``splits/gt_depths.npz``, ``splits/gt_poses_sequence{1,2}.npz``).

    Args:
        output: data root to create.
        config: what to render (default :class:`SyntheticConfig`).
        overwrite: replace a non-empty ``output``.
        progress: print frames and frames/s to stderr.
        workers: rendering processes (spawned; each with one torch thread). None: one per CPU core,
            capped by the number of chunks, and in-process for small jobs (< 100 frames); 0: render in
            this process with its own threads.

    Raises:
        DataError: ``output`` exists and is not empty (pass ``overwrite=True`` to replace it).
    """
    config = config or SyntheticConfig()
    root = Path(output)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise DataError(
                f"{root} exists and is not empty; pass overwrite=True (--overwrite) or choose another folder."
            )
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    layout = sequence_layout(config)
    total = sum(n for *_, n in layout)
    chunks = []
    for number, (folder, role, length) in enumerate(layout):
        with_points = config.scene_points == "all" or role != "train"
        folder_dir = image_path(root, folder, 1).parent
        (folder_dir / "frame_data").mkdir(parents=True, exist_ok=True)
        if with_points:
            (folder_dir / "groundtruth").mkdir(parents=True, exist_ok=True)
        for first in range(0, length, _CHUNK_FRAMES):
            chunks.append(_Chunk(number, folder, length, first, min(first + _CHUNK_FRAMES, length), with_points))
    if workers is None:
        workers = min(os.cpu_count() or 1, len(chunks)) if total >= _MIN_FRAMES_FOR_WORKERS else 0
    done = 0

    def report(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            rate = done / (time.perf_counter() - start)
            print(f"\r  rendered {done}/{total} frames ({rate:.1f} frames/s)", end="", file=sys.stderr, flush=True)

    if workers <= 0:
        for chunk in chunks:
            report(_render_chunk(str(root), config, chunk))
    else:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker) as pool:
            for future in as_completed([pool.submit(_render_chunk, str(root), config, c) for c in chunks]):
                report(future.result())
    if progress:
        print(file=sys.stderr)
    _write_splits(root, config, layout)
    seconds = time.perf_counter() - start
    (root / _MARKER).write_text(
        json.dumps({"format": _FORMAT_VERSION, "frames": total, "config": config.to_dict()}, indent=2)
    )
    return GenerationReport(root, total, seconds, total / seconds, [f for f, *_ in layout])


def _write_splits(root: Path, config: SyntheticConfig, layout: list[tuple[str, str, int]]) -> None:
    splits = root / "splits"
    rng = np.random.default_rng((config.seed, 1_000_003))
    by_role: dict[str, list[tuple[str, int]]] = {"train": [], "val": [], "test": []}
    test_folders = []
    for folder, role, length in layout:
        # Interior frames only, so frame_index - 1 and + 1 exist (as the reference's splits).
        by_role[role] += [(folder, i) for i in range(2, length)]
        if role == "test":
            test_folders.append((folder, length))
    for role in ("train", "test"):  # shuffled like SCARED's; gt_depths.npz follows this order
        order = rng.permutation(len(by_role[role]))
        by_role[role] = [by_role[role][i] for i in order]
    for role, lines in by_role.items():
        if lines:
            write_split_file(splits / SPLIT_FILE_NAMES[role], lines)
    for j, (folder, length) in enumerate(test_folders, start=1):
        write_split_file(splits / SPLIT_FILE_NAMES[f"sequence{j}"], [(folder, i) for i in range(1, length)])
        export_gt_poses(root, sequence=f"sequence{j}", splits_dir=splits)
    if by_role["test"]:
        # Stored, not deflated: float depth maps shrink by only ~20% and deflating costs seconds.
        export_gt_depths(root, split="test", splits_dir=splits, compress=False)


def default_synthetic_root() -> Path:
    """Where the default synthetic data lives: ``$ENDODAC_DATA_DIR/synthetic`` or
    ``~/.cache/endodac_recipe/synthetic``."""
    base = os.environ.get("ENDODAC_DATA_DIR")
    if base:
        return Path(base) / "synthetic"
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "endodac_recipe" / "synthetic"


def ensure_synthetic_dataset(root: Path | str | None = None, config: SyntheticConfig | None = None) -> Path:
    """Return ``root`` holding the synthetic data of ``config``, generating it on first use.

    Idempotent: a complete data set with the same config is reused (its ``synthetic_config.json``
    is written last, so an interrupted generation is redone). Safe against concurrent calls (each
    renders into its own temporary folder, then renames it into place).

    Raises:
        DataError: ``root`` holds something else (another config, or unrelated files).
    """
    config = config or SyntheticConfig()
    root = Path(root) if root is not None else default_synthetic_root()
    wanted = config.to_dict()
    marker = root / _MARKER
    if marker.is_file():
        found = json.loads(marker.read_text())
        if found.get("config") == wanted and found.get("format") == _FORMAT_VERSION:
            return root
        raise DataError(
            f"{root} holds synthetic data generated with another config; delete it or choose another folder."
        )
    if root.exists() and any(root.iterdir()):
        raise DataError(
            f"{root} exists, is not empty and holds no complete synthetic data set ({_MARKER} missing); "
            "delete it or choose another folder."
        )
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.partial-{os.getpid()}-{time.monotonic_ns()}"
    try:
        generate_synthetic_dataset(tmp, config)
        try:
            if root.exists():
                root.rmdir()  # empty (checked above); rename needs it gone
            tmp.rename(root)
        except OSError:
            # Another process finished first: accept its result if it matches.
            if not (marker.is_file() and json.loads(marker.read_text()).get("config") == wanted):
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root
