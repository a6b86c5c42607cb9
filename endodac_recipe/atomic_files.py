"""Atomic files: training checkpoints (torch, loaded with ``weights_only=True``), safetensors and text.

A write that fails for lack of room (a full disk, a quota, a file-size limit) raises :class:`WriteFailedError`,
which names the file and the cause; the temporary file is removed, so nothing half-written is left under the
final name.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Optional

if TYPE_CHECKING:
    import torch

#: errno values of a write that failed for lack of room: no space, file too large (a file-size limit), quota.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
# How the libraries that do not raise OSError report the same failure: safetensors' Rust io error ("os error 27"),
# torch's PytorchStreamWriter ("file write failed"), and the C library's messages.
_STORAGE_MESSAGES = (
    "os error 27",
    "os error 28",
    "os error 122",
    "file too large",
    "no space left",
    "disk quota",
    "file write failed",
)


#: What a storage failure's message tells the user to do.
_ADVICE = "Free disk space (or raise the file-size limit) and run the command again"


class WriteFailedError(OSError):
    """A file could not be written for lack of room. ``path`` is the file; the message says what to do."""

    def __init__(self, path: Path | str, cause: BaseException) -> None:
        self.path = Path(path)
        self.cause = cause
        super().__init__(
            cause.errno if isinstance(cause, OSError) and cause.errno else errno.EIO,
            f"could not write {self.path}: {_cause(cause)}. {_ADVICE}; nothing half-written was kept",
        )

    def __str__(self) -> str:
        return str(self.strerror)


def _cause(error: BaseException) -> str:
    """The line of ``error`` that says why: its errno's text, or the line of its message naming the failure."""
    if isinstance(error, OSError) and error.errno:
        return os.strerror(error.errno)
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    named = [line for line in lines if any(message in line.lower() for message in _STORAGE_MESSAGES)]
    return (named or lines or [type(error).__name__])[0]


def is_storage_failure(error: BaseException) -> bool:
    """Whether ``error`` is a write that failed for lack of room (see :data:`STORAGE_ERRNOS`)."""
    if isinstance(error, WriteFailedError):
        return True
    if isinstance(error, OSError) and error.errno in STORAGE_ERRNOS:
        return True
    text = str(error).lower()
    return any(message in text for message in _STORAGE_MESSAGES)


def storage_failure_message(error: BaseException) -> Optional[str]:
    """One line for a write that failed for lack of room (naming the file when known), else None."""
    if not is_storage_failure(error):
        return None
    if isinstance(error, WriteFailedError):
        return str(error)
    name = getattr(error, "filename", None)
    where = f"could not write {name}" if name else "a write failed"
    return f"{where}: {_cause(error)}. {_ADVICE}"


def _atomic(path: Path, write: Any) -> Path:
    """Write through a temporary file in the same folder, then rename it into place (atomic on POSIX)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as error:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(error, Exception) and is_storage_failure(error):
            raise WriteFailedError(path, error) from error
        raise
    return path


def write_text_atomic(path: Path | str, text: str) -> Path:
    """``Path.write_text`` (UTF-8) through :func:`_atomic`: a failed write leaves no truncated file."""
    return _atomic(Path(path), lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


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
    import torch  # here, not at the top: the text writer serves the commands' option layer, which has no torch

    return _atomic(Path(path), lambda tmp: torch.save(dict(state), tmp))


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (``weights_only=True``: no code runs)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file
        raise ValueError(f"{path} is not a readable training checkpoint ({error}).") from error


def save_safetensors(
    path: Path | str, tensors: Mapping[str, "torch.Tensor"], metadata: dict[str, str] | None = None
) -> Path:
    """Write contiguous CPU copies of ``tensors`` to a safetensors file atomically."""
    from safetensors.torch import save_file

    data = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    return _atomic(Path(path), lambda tmp: save_file(data, tmp, metadata=metadata))
