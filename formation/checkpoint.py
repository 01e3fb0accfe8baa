"""Atomic checkpoint files.

A checkpoint is written to a temporary file in the same folder, flushed to disk, then renamed
over the target: an interruption leaves either the old file or the new one, never half of one.
Files hold only tensors and plain Python containers, so they load with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

__all__ = ["save_atomic"]


def save_atomic(obj: dict, path: str | Path) -> Path:
    """Saves ``obj`` with :func:`torch.save` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            torch.save(obj, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
