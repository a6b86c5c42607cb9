"""Training augmentation as AF-SfMLearner / monodepth2: horizontal flip and colour jitter.

With probability 0.5 every frame of a sample is mirrored; with probability 0.5 a colour jitter with
brightness, contrast and saturation factors in [0.8, 1.2] and a hue shift in [-0.1, 0.1], applied in
a random order, produces ``color_aug``. **One draw is shared by all frames of a sample**, as in
monodepth2 and AF-SfMLearner (the paper follows their augmentations). EndoDAC's code instead builds a
``ColorJitter`` object whose factors are redrawn for every frame and scale (EndoDAC ``datasets/mono_dataset.py``);
that is not reproduced here.

The jitter operations are PIL's (``ImageEnhance`` and an HSV hue rotation), which is what torchvision's
``ColorJitter`` does on PIL images, so no torchvision dependency is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageEnhance

__all__ = ["AugmentConfig", "AugmentDraw", "ColorJitterDraw", "apply_color_jitter", "draw_augmentation"]


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation probabilities and ranges (defaults: the reference's)."""

    flip_prob: float = field(default=0.5, metadata={"help": "probability of mirroring all frames"})
    jitter_prob: float = field(default=0.5, metadata={"help": "probability of colour jitter"})
    brightness: tuple[float, float] = (0.8, 1.2)
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: tuple[float, float] = (-0.1, 0.1)

    def __post_init__(self) -> None:
        for name in ("flip_prob", "jitter_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"AugmentConfig.{name} must be in [0, 1], got {value}.")
        for name in ("brightness", "contrast", "saturation"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"AugmentConfig.{name} must be (low, high) with 0 <= low <= high, got {(lo, hi)}.")
        lo, hi = self.hue
        if not -0.5 <= lo <= hi <= 0.5:
            raise ValueError(f"AugmentConfig.hue must be within [-0.5, 0.5], got {(lo, hi)}.")


@dataclass(frozen=True)
class ColorJitterDraw:
    """One jitter draw: the four factors and the order (0 brightness, 1 contrast, 2 saturation, 3 hue)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    order: tuple[int, int, int, int]


@dataclass(frozen=True)
class AugmentDraw:
    """What happens to one sample: flip or not, and the jitter (None: ``color_aug`` equals ``color``)."""

    flip: bool
    jitter: ColorJitterDraw | None


def draw_augmentation(rng: np.random.Generator, config: AugmentConfig = AugmentConfig()) -> AugmentDraw:
    """Draw the augmentation of one sample (shared by all its frames)."""
    flip = bool(rng.random() < config.flip_prob)
    jitter = None
    if rng.random() < config.jitter_prob:
        jitter = ColorJitterDraw(
            brightness=float(rng.uniform(*config.brightness)),
            contrast=float(rng.uniform(*config.contrast)),
            saturation=float(rng.uniform(*config.saturation)),
            hue=float(rng.uniform(*config.hue)),
            order=tuple(int(i) for i in rng.permutation(4)),  # type: ignore[arg-type]
        )
    return AugmentDraw(flip=flip, jitter=jitter)


def _adjust_hue(img: Image.Image, hue: float) -> Image.Image:
    # Same as torchvision's PIL path: rotate the 8-bit H channel of HSV by int(hue * 255) (truncated
    # toward zero), wrapping around.
    if hue == 0.0:
        return img
    h, s, v = img.convert("HSV").split()
    shift = int(hue * 255.0) % 256
    rotated = ((np.asarray(h, dtype=np.int16) + shift) % 256).astype(np.uint8)
    return Image.merge("HSV", (Image.fromarray(rotated, mode="L"), s, v)).convert("RGB")


def apply_color_jitter(img: Image.Image, draw: ColorJitterDraw) -> Image.Image:
    """Apply one jitter draw to an RGB PIL image (call it with the same draw for every frame)."""
    for op in draw.order:
        if op == 0:
            img = ImageEnhance.Brightness(img).enhance(draw.brightness)
        elif op == 1:
            img = ImageEnhance.Contrast(img).enhance(draw.contrast)
        elif op == 2:
            img = ImageEnhance.Color(img).enhance(draw.saturation)
        else:
            img = _adjust_hue(img, draw.hue)
    return img
