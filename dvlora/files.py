"""Checks of adapter files before PEFT reads them, so a broken file is named in the error."""

from __future__ import annotations

import os


def check_safetensors_file(path: str | os.PathLike) -> None:
    """Raise ``ValueError`` naming ``path`` if it is not a complete, readable safetensors file.

    Opens the file's header only (memory-mapped; no tensor is read): the header must parse and its
    tensors must cover the file exactly, which a copy cut short or an interrupted save breaks.
    """
    from safetensors import safe_open

    try:
        with safe_open(os.fspath(path), framework="pt") as handle:
            handle.keys()
    except Exception as error:  # safetensors raises its own SafetensorError, or OSError for unreadable files
        size = os.path.getsize(path) if os.path.exists(path) else 0
        raise ValueError(
            f"{os.fspath(path)} is not a complete safetensors file ({size} bytes; {error}). It was probably cut "
            "short by an interrupted save or copy: save the adapter again with save_pretrained, or copy the file "
            "again."
        ) from error
