"""Appearance of the synthetic tissue: a solid procedural albedo, the scope's light and the sensor.

The albedo is a solid texture (fixed to the surface, so it moves with the geometry) of reddish
tissue with blotches, pale fat patches, two scales of vessels and fine grain, band-limited per pixel
against aliasing. The light is a point source at (or near) the camera: inverse-square falloff, an
optional cone fall-off away from the scope's axis, Lambertian plus Blinn-Phong specular reflection and
an ambient term; the sensor adds vignetting around the principal point, gamma and Gaussian noise.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch

from .configs import LightConfig, TextureConfig
from .surfaces import Buffers

__all__ = ["Texture", "vary_appearance"]

# exp() arguments are kept above this: results that underflow into float32 denormals make every
# later operation on them many times slower on x86 (e^-80 ~ 1.8e-35 is still a normal float).
EXP_FLOOR = -80.0


def _erfinv(y: float) -> float:
    return float(torch.erfinv(torch.tensor(y, dtype=torch.float64)))


def vary_appearance(
    texture: TextureConfig, light: LightConfig, rng: np.random.Generator, amount: float
) -> tuple[TextureConfig, LightConfig]:
    """A sequence's own texture and light drawn around ``texture`` and ``light``.

    ``amount`` in [0, 1] scales every perturbation: tissue colours (a shared tint and per-colour
    changes of up to about +-30 % at 1), the strength and scale of blotches, vessels and fat, the
    exposure, the highlights (weight and sharpness), the ambient light, the light's offset (up to
    3 mm) and its cone fall-off. 0 returns the inputs.
    """
    if amount <= 0:
        return texture, light
    tint = rng.normal(0.0, 0.12, 3)

    def color(c: tuple[float, float, float]) -> tuple[float, float, float]:
        factor = np.exp(amount * (tint + rng.normal(0.0, 0.06, 3)))
        return tuple(float(v) for v in np.clip(np.asarray(c) * factor, 0.0, 1.0))  # type: ignore[return-value]

    def scaled(pair: tuple[float, float], factor: float) -> tuple[float, float]:
        return (pair[0] * factor, pair[1] * factor)

    def strength(v: float) -> float:
        return float(np.clip(v * rng.uniform(1 - 0.5 * amount, 1 + 0.3 * amount), 0.0, 1.0))

    size = float(np.exp(amount * rng.uniform(-0.35, 0.35)))
    texture = replace(
        texture,
        base_color=color(texture.base_color),
        dark_color=color(texture.dark_color),
        fat_color=color(texture.fat_color),
        vessel_color=color(texture.vessel_color),
        blotch_strength=strength(texture.blotch_strength),
        vessel_strength=strength(texture.vessel_strength),
        fat_fraction=float(np.clip(texture.fat_fraction * rng.uniform(1 - amount, 1 + amount), 0.0, 0.3)),
        blotch_wavelength_mm=scaled(texture.blotch_wavelength_mm, size),
        vessel_wavelength_mm=scaled(texture.vessel_wavelength_mm, size),
        small_vessel_wavelength_mm=scaled(texture.small_vessel_wavelength_mm, size),
    )
    offset = np.asarray(light.offset_mm) + amount * rng.uniform(-3.0, 3.0, 3) * np.array([1.0, 1.0, 0.0])
    light = replace(
        light,
        power=light.power * float(np.exp(amount * rng.uniform(-0.3, 0.3))),
        specular=light.specular * float(rng.uniform(1 - 0.7 * amount, 1 + 0.8 * amount)),
        shininess=light.shininess * float(np.exp(amount * rng.uniform(-0.5, 0.5))),
        ambient=light.ambient * float(rng.uniform(1 - 0.5 * amount, 1 + amount)),
        offset_mm=tuple(float(v) for v in offset),
        cone_exponent=light.cone_exponent + amount * float(rng.uniform(0.0, 2.0)),
    )
    return texture, light


class Texture:
    """Five unit-variance solid fields (blotch, fat, vessels, small vessels, grain), each a sum of
    ``modes_per_field`` random 3-D sinusoids, mapped to a tissue albedo."""

    def __init__(self, tx: TextureConfig, rng: np.random.Generator, buffers: Buffers | None = None) -> None:
        self.config = tx
        self._buffer = buffers or Buffers()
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
        self._k = torch.tensor(kvec, dtype=torch.float32)  # (5m, 3)
        self._phi = torch.tensor(rng.uniform(0, 2 * np.pi, (5 * m, 1)), dtype=torch.float32)
        mix = np.zeros((5, 5 * m))
        for f in range(5):
            mix[f, f * m : (f + 1) * m] = np.sqrt(2.0 / m)
        self._mix = torch.tensor(mix, dtype=torch.float32)  # (5, 5m): sums of unit variance
        self._mean = torch.full((1, m), 1.0 / m)
        # exp(-sigma^2 |k|^2 / 2) with sigma = footprint / 2, for the 2m fine modes.
        self._fine_k2 = torch.tensor(-0.125 * knorm[3 * m :, None] ** 2, dtype=torch.float32)  # (2m, 1)
        self._base, self._dark, self._fat, self._vessel = (
            torch.tensor(c, dtype=torch.float32)[:, None]
            for c in (tx.base_color, tx.dark_color, tx.fat_color, tx.vessel_color)
        )
        self._fat_threshold = math.sqrt(2) * _erfinv(1 - 2 * tx.fat_fraction) if tx.fat_fraction > 0 else 0.0

    def albedo(self, p: torch.Tensor, footprint: torch.Tensor) -> torch.Tensor:
        """(3, N) linear albedo at surface points p (3, N) with pixel footprints (N,) in mm."""
        tx = self.config
        m = tx.modes_per_field
        n = p.shape[1]
        s = torch.mm(self._k, p, out=self._buffer("x_phase", 5 * m, n)).add_(self._phi).sin_()  # (5m, N)
        raw = self._mix @ s  # (5, N) unit-variance fields
        # Gaussian pre-filter of the fine sinusoids (small vessels, grain) over the pixel footprint,
        # against aliasing; the coarse fields never alias at 30-150 mm.
        att = torch.mul(self._fine_k2, footprint.square(), out=self._buffer("x_att", 2 * m, n))
        att.clamp_min_(EXP_FLOOR).exp_()  # (2m, N)
        grain = self._mix[4:5, 4 * m :] @ (s[4 * m :] * att[m:])
        small_contrast = self._mean @ att[:m]
        blotch, fatf, large_f, small_f = raw[0:1], raw[1:2], raw[2:3], raw[3:4]
        albedo = self._base * (1 + 0.25 * tx.blotch_strength * blotch)
        albedo = torch.lerp(albedo, self._dark, torch.sigmoid(2.5 * (blotch - 1.0)) * tx.blotch_strength)
        if tx.fat_fraction > 0:
            albedo = torch.lerp(albedo, self._fat, torch.sigmoid(5.0 * (fatf - self._fat_threshold)))
        large = torch.exp(-((large_f / 0.16) ** 2).clamp_max_(-EXP_FLOOR))
        small = 0.6 * torch.exp(-((small_f / 0.12) ** 2).clamp_max_(-EXP_FLOOR)) * small_contrast
        vessel = (tx.vessel_strength * torch.maximum(large, small)).clamp(0, 1)
        albedo = torch.lerp(albedo, self._vessel, vessel)
        return (albedo * (1 + tx.grain_strength * grain)).clamp(0, 1)
