"""Array conversion shared by the metrics: float64 NumPy from arrays or torch tensors, one map per image."""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor | Sequence[float]


def to_numpy(x: ArrayLike, name: str) -> np.ndarray:
    """``x`` as a float64 array; a non-numeric array is a TypeError naming ``name``."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    return arr


def squeeze_to_2d(x: np.ndarray, name: str) -> np.ndarray:
    """Accept (H, W), (1, H, W) or (1, 1, H, W); anything else is an error."""
    if x.ndim < 2 or any(s != 1 for s in x.shape[:-2]):
        raise ValueError(
            f"{name}: expected one map of shape (H, W) (or (1, H, W), (1, 1, H, W)), got shape "
            f"{tuple(x.shape)}; evaluate one image at a time"
        )
    return x.reshape(x.shape[-2:])
