"""Checks a job runs before any work starts: the device exists, output paths can be written.

Field range checks of the configs are :mod:`marl_edit.config.fields`. Every failure raises a
:class:`DeviceError` or :class:`OutputPathError` naming the option and the value.
"""

from __future__ import annotations

import os
from pathlib import Path

from marl_edit.errors import MarlEditError


class DeviceError(MarlEditError):
    """The requested torch device is not available on this machine."""


class OutputPathError(MarlEditError):
    """An output path cannot be written; names the option and the path."""


def require_device(device: str, name: str = "device") -> None:
    """Refuse a device this machine does not have (call before any work starts)."""
    import torch

    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise DeviceError(
                f"{name}: {device!r} requested but CUDA is not available "
                f"(torch {torch.__version__}, torch.cuda.is_available() is False); use --{name} cpu"
            )
        index = int(device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise DeviceError(
                f"{name}: {device!r} requested but only {torch.cuda.device_count()} CUDA "
                "device(s) exist"
            )
    elif device == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"{name}: 'mps' requested but torch.backends.mps is not available")


def writable(name: str, path: str | os.PathLike, *, folder: bool = False) -> Path:
    """Refuse an output ``path`` that cannot be created: an existing entry of the wrong kind,
    an ancestor that is a file, or a nearest existing folder without write permission.
    Creates nothing. Returns the path (``~`` expanded)."""
    path = Path(path).expanduser()
    kind = "folder" if folder else "file"
    if path.exists() and path.is_dir() != folder:
        raise OutputPathError(f"{name}: {path} exists and is not a {kind}")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputPathError(f"{name}: cannot create {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{name}: cannot create {path}: {parent} is not writable")
    return path
