"""Checkpoint files: atomic saves and safe loads with one error type.

A checkpoint is written to a temporary file in the same folder, flushed to disk, then renamed
over the target: an interruption leaves either the old file or the new one, never half of one.
Files hold only tensors and plain Python containers, so they load with
``torch.load(weights_only=True)``: no pickled code is ever run. Every reason a file cannot be
loaded (missing, empty, truncated or corrupt, not a checkpoint of this project, another format
version, pickled objects) raises :class:`CheckpointError`, naming the file and the reason.
"""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "save_atomic",
    "load_checkpoint",
    "check_complete",
]

CHECKPOINT_FORMAT = "formation-ddpg/2"
"""Written into every recipe checkpoint (key ``"format"``). Version 2: the observation blocks
are stored feature by feature (:mod:`formation.sim.features`); version 1 (formation 0.1)
interleaved them, so its actors would read scrambled observations."""

_FAMILY = CHECKPOINT_FORMAT.split("/", 1)[0] + "/"
_REQUIRED = ("actors", "network")
_UNSUPPORTED_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")  # how torch names a refused object


class CheckpointError(ValueError):
    """A file that cannot be loaded as a checkpoint of this project; the message names the
    file and the reason."""


def save_atomic(obj: dict, path: str | Path) -> Path:
    """Saves ``obj`` with :func:`torch.save` to ``path`` atomically; returns the path.

    The data goes to a temporary file beside ``path``, is flushed to disk and renamed over
    ``path`` (then the folder is flushed), so ``path`` always holds a whole checkpoint: the
    previous one until the rename, the new one after it. A temporary file that a killed writer
    left behind (``.<name>.*.tmp``) is removed before writing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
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
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Loads a recipe checkpoint on the CPU with ``weights_only=True``.

    Returns:
        The checkpoint's dict: at least ``"format"`` (:data:`CHECKPOINT_FORMAT`), ``"actors"``
        (``{group: state_dict}``) and ``"network"`` (the actors' sizes); recipe checkpoints also
        hold ``"env_config"`` (:meth:`formation.config.EnvConfig.to_dict`, or the flat dict of
        formation 0.1), ``"formation"`` and the training state.

    Raises:
        CheckpointError: no file at ``path``; an empty, truncated or corrupt file; a file that
            is not a checkpoint of this project; one of another format version; or one that
            holds pickled objects (refused, never run).
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path}: no such file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(
            f"checkpoint {path}: the file is empty (0 bytes): its write never completed"
        )
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"checkpoint {path}: truncated or corrupt, or not a torch file (no complete zip "
            "archive, which every torch.save file is)"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        found = _UNSUPPORTED_GLOBAL.search(str(err))
        if found:
            raise CheckpointError(
                f"checkpoint {path}: holds pickled Python objects ({found.group(1)}), not only "
                "tensors and plain containers; refused without running them (checkpoints of "
                "this project never hold any)"
            ) from None
        raise CheckpointError(f"checkpoint {path}: corrupt (its data cannot be read)") from None
    except (RuntimeError, EOFError, KeyError, OSError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"checkpoint {path}: truncated or corrupt ({err})") from None
    if not isinstance(ckpt, Mapping) or "format" not in ckpt:
        raise CheckpointError(
            f"checkpoint {path}: a torch file, but not a checkpoint of formation (no "
            f"'format' entry; this version reads {CHECKPOINT_FORMAT!r})"
        )
    fmt = ckpt["format"]
    if fmt != CHECKPOINT_FORMAT:
        if isinstance(fmt, str) and fmt.startswith(_FAMILY):
            raise CheckpointError(
                f"checkpoint {path}: has checkpoint format {fmt!r}, this version reads "
                f"{CHECKPOINT_FORMAT!r} (formation 0.1 checkpoints order the observations "
                "differently: retrain)"
            )
        raise CheckpointError(
            f"checkpoint {path}: format {fmt!r} is not a checkpoint of formation (this "
            f"version reads {CHECKPOINT_FORMAT!r})"
        )
    check_complete(ckpt, f"checkpoint {path}")
    return dict(ckpt)


def check_complete(ckpt: Mapping, source: str = "the checkpoint") -> None:
    """Raises :class:`CheckpointError` where ``ckpt`` lacks what a policy is rebuilt from
    (``"actors"``, ``"network"``); ``source`` names it in the message."""
    missing = [key for key in _REQUIRED if key not in ckpt]
    if missing:
        raise CheckpointError(f"{source}: incomplete, no {', '.join(map(repr, missing))}")
