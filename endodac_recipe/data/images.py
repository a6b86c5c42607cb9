"""Image and ground-truth file reading with clear errors, and the reference's resizing.

Images go through PIL (LANCZOS resizing from the raw image, as monodepth2 / AF-SfMLearner do for
scale 0); float TIFFs through tifffile. No mean/std normalisation: the networks see [0, 1] RGB.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tifffile
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

from .errors import DataError

__all__ = [
    "IMAGE_EXTENSIONS",
    "crop_image",
    "image_size",
    "load_rgb",
    "pil_to_tensor",
    "read_scene_points_depth",
    "resize_lanczos",
    "verify_image",
]

IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

Box = tuple[int, int, int, int]


def _where(path: Path | str, context: str | None) -> str:
    return f"{context}: {path}" if context else str(path)


def load_rgb(path: Path | str, *, context: str | None = None) -> Image.Image:
    """Read an image file fully (so truncation is caught here, not later) as 8-bit RGB.

    Args:
        path: the image file.
        context: where the file was asked for (e.g. ``"train_files.txt line 12"``), for the error.

    Raises:
        DataError: the file is missing, not an image, or truncated.
    """
    try:
        with Image.open(path) as img:
            img.load()
            return img.convert("RGB")
    except FileNotFoundError:
        raise DataError(f"{_where(path, context)}: image file does not exist.") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(
            f"{_where(path, context)}: cannot read the image ({exc}). The file is truncated or not an "
            "image; re-extract or re-copy it."
        ) from exc


def image_size(path: Path | str, *, context: str | None = None) -> tuple[int, int]:
    """(width, height) of an image from its header, without decoding the pixels."""
    try:
        with Image.open(path) as img:
            return img.size
    except FileNotFoundError:
        raise DataError(f"{_where(path, context)}: image file does not exist.") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{_where(path, context)}: cannot read the image header ({exc}).") from exc


def verify_image(path: Path | str, *, context: str | None = None) -> tuple[int, int]:
    """Check an image's structure (PIL ``verify``: catches truncated PNGs) and return (width, height)."""
    size = image_size(path, context=context)
    try:
        with Image.open(path) as img:
            img.verify()
    except (OSError, SyntaxError, ValueError) as exc:
        raise DataError(f"{_where(path, context)}: the image is damaged or truncated ({exc}).") from exc
    return size


def crop_image(img: Image.Image, box: Box | None) -> Image.Image:
    """Crop with a PIL box (left, top, right, bottom) in pixels; ``None`` keeps the whole image."""
    return img if box is None else img.crop(box)


def resize_lanczos(img: Image.Image, height: int, width: int) -> Image.Image:
    """Resize to (height, width) with PIL LANCZOS (the reference's ANTIALIAS filter)."""
    if img.size == (width, height):
        return img
    return img.resize((width, height), Image.Resampling.LANCZOS)


def pil_to_tensor(img: Image.Image) -> Tensor:
    """8-bit RGB PIL image -> (3, H, W) float32 in [0, 1] (as torchvision's ToTensor)."""
    array = np.asarray(img, dtype=np.uint8)
    return torch.from_numpy(array.copy()).permute(2, 0, 1).float().div_(255.0)


def read_tiff(path: Path | str, missing: str, damaged: str) -> np.ndarray:
    """``tifffile.imread`` with a DataError: ``missing`` without a file, ``damaged`` (with the reason) otherwise."""
    try:
        return tifffile.imread(path)
    except FileNotFoundError:
        raise DataError(missing) from None
    except Exception as exc:  # tifffile raises many types for damaged files
        raise DataError(f"{damaged} ({exc}).") from exc


def read_scene_points_depth(
    path: Path | str, image_hw: tuple[int, int] | None = None, *, context: str | None = None
) -> np.ndarray:
    """Depth (Z, mm) from a SCARED ``scene_points`` TIFF: (H0, W0) float32, 0 where unknown.

    The TIFF stores X, Y, Z per pixel in that order, so with tifffile Z is channel **2** (OpenCV's
    BGR read is why the reference takes channel 0). The raw release stacks the left view on top of
    the right one; when the TIFF is twice as high as the image, only the top (left) half is kept.
    NaN, inf and negative values (unknown pixels) become 0.

    Args:
        path: the ``scene_pointsKKKKKK.tiff`` file.
        image_hw: (height, width) of the matching RGB frame, to pick the left view and check sizes.
        context: where the file was asked for, for error messages.
    """
    where = _where(path, context)
    points = read_tiff(
        path, f"{where}: ground-truth TIFF does not exist.", f"{where}: cannot read the ground-truth TIFF"
    )
    if points.ndim != 3 or points.shape[-1] < 3:
        raise DataError(
            f"{_where(path, context)}: expected a 3-channel (X, Y, Z) scene_points TIFF of shape "
            f"(H, W, 3), got shape {points.shape}."
        )
    depth = np.asarray(points[..., 2], dtype=np.float32)
    if image_hw is not None:
        height, width = image_hw
        if depth.shape == (2 * height, width):
            depth = depth[:height]
        elif depth.shape != (height, width):
            raise DataError(
                f"{_where(path, context)}: ground truth is {depth.shape[1]}x{depth.shape[0]} (WxH) but "
                f"the frame is {width}x{height}; expected the same size or a stacked left/right pair "
                f"({width}x{2 * height})."
            )
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return depth
