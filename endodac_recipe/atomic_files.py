"""Atomic files: training checkpoints (torch, loaded with ``weights_only=True``) and safetensors."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import save_file


def _atomic(path: Path, write: Any) -> Path:
    """Write through a temporary file in the same folder, then rename it into place (atomic on POSIX)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def remove_stale_temporaries(path: Path | str) -> list[Path]:
    """Delete the temporary files :func:`_atomic` leaves beside ``path`` when its process is killed mid-write.

    Call it only when no process is writing ``path``. Returns the files removed.
    """
    path = Path(path)
    stale = sorted(path.parent.glob(f".{path.name}.*.tmp")) if path.parent.is_dir() else []
    for item in stale:
        item.unlink(missing_ok=True)
    return stale


def save_checkpoint(path: Path | str, state: Mapping[str, Any]) -> Path:
    """``torch.save`` a checkpoint of tensors and plain values atomically: a crash never leaves half a file."""
    return _atomic(Path(path), lambda tmp: torch.save(dict(state), tmp))


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code runs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file
        raise ValueError(f"{path} is not a readable training checkpoint ({error}).") from error


def save_safetensors(
    path: Path | str, tensors: Mapping[str, torch.Tensor], metadata: dict[str, str] | None = None
) -> Path:
    """Write contiguous CPU copies of ``tensors`` to a safetensors file atomically."""
    data = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    return _atomic(Path(path), lambda tmp: save_file(data, tmp, metadata=metadata))
