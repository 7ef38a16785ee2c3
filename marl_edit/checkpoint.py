"""Resumable training checkpoints, shared by every training job.

One file per trained model, rewritten atomically after every epoch (``files.atomic_torch_save``:
a reader never sees half a file, an interrupted write keeps the previous epoch). Plain data only,
read back with ``torch.load(weights_only=True)``::

    {"format": "marl_edit.training_checkpoint", "version": 1,
     "name": str,            # what is trained, e.g. "cvae"; a checkpoint of another is refused
     "epoch": int,           # epochs done
     "fingerprint": {...},   # the config fields a resumed run must share (plain data)
     "model": {name: tensor}, "optimizer": {...}, "rng": {name: ByteTensor},
     "extra": {...}}         # e.g. the per-epoch history

A resumed run restores the model, the optimizer and every named ``torch.Generator``, so N epochs
continued to M give the same weights as M uninterrupted epochs (as long as the job draws all its
randomness from those generators). A checkpoint written under another config is refused, naming
the first differing key of the fingerprint.

Base layer: imports only torch and ``errors``, ``files``, ``config``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch

from marl_edit.config import to_dict
from marl_edit.errors import MarlEditError
from marl_edit.files import FileFormatError, atomic_torch_save, check_header, load_torch

FORMAT = "marl_edit.training_checkpoint"
VERSION = 1


class CheckpointError(MarlEditError):
    """A checkpoint is unreadable, malformed or from another run; names the file and field."""


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A loaded, checked checkpoint (see the module docstring for the fields)."""

    path: Path
    name: str
    epoch: int
    fingerprint: dict
    model: dict
    optimizer: dict
    rng: dict
    extra: dict

    def restore(
        self,
        model: torch.nn.Module,
        optimizer: torch.optim.Optimizer,
        generators: Mapping[str, torch.Generator],
    ) -> None:
        """Load the saved state into ``model``, ``optimizer`` and the named ``generators``."""
        try:
            model.load_state_dict(self.model)
        except (RuntimeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{self.path}: field 'model' does not fit: {e}") from None
        try:
            optimizer.load_state_dict(self.optimizer)
        except (RuntimeError, ValueError, KeyError) as e:
            raise CheckpointError(f"{self.path}: field 'optimizer' does not fit: {e}") from None
        missing = sorted(set(generators) - set(self.rng))
        if missing:
            raise CheckpointError(f"{self.path}: field 'rng.{missing[0]}' is missing")
        for key, gen in generators.items():
            try:
                gen.set_state(self.rng[key])
            except (RuntimeError, TypeError) as e:
                raise CheckpointError(f"{self.path}: field 'rng.{key}' does not fit: {e}") from None


def fingerprint(cfg, exclude: Iterable[str] = ()) -> dict:
    """Plain-data view of config ``cfg`` without the top-level keys in ``exclude`` (knobs that
    may change between a run and its resumption: epochs, output folder, progress, ...)."""
    d = to_dict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)
    for key in exclude:
        d.pop(key, None)
    return d


def first_difference(a, b, where: str = "") -> str | None:
    """Dotted path of the first key (sorted) where nested mappings ``a`` and ``b`` differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            d = first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
            if d is not None:
                return d
        return None
    return None if a == b else (where or "<top level>")


def save(
    path: str | os.PathLike,
    *,
    name: str,
    epoch: int,
    fingerprint: dict,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    generators: Mapping[str, torch.Generator],
    extra: dict | None = None,
) -> Path:
    """Write a checkpoint atomically. Returns the path."""
    return atomic_torch_save(
        {
            "format": FORMAT,
            "version": VERSION,
            "name": name,
            "epoch": int(epoch),
            "fingerprint": fingerprint,
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "rng": {k: g.get_state() for k, g in generators.items()},
            "extra": dict(extra or {}),
        },
        path,
    )


def load(path: str | os.PathLike, *, name: str, fingerprint: dict) -> Checkpoint:
    """Read and check a checkpoint written by :func:`save` for ``name`` under a config with this
    ``fingerprint``; errors name the file and the field (or the first differing config key)."""
    path = Path(path)
    try:
        ck = load_torch(path, "training checkpoint")
        check_header(ck, FORMAT, VERSION, path)
    except FileFormatError as e:
        raise CheckpointError(str(e)) from None
    if ck.get("name") != name:
        raise CheckpointError(f"{path}: field 'name' is {ck.get('name')!r}, expected {name!r}")
    fields = {
        "epoch": int,
        "fingerprint": dict,
        "model": dict,
        "optimizer": dict,
        "rng": dict,
        "extra": dict,
    }
    for key, tp in fields.items():
        if not isinstance(ck.get(key), tp) or (tp is int and isinstance(ck[key], bool)):
            raise CheckpointError(f"{path}: field '{key}' is missing or not a {tp.__name__}")
    if ck["epoch"] < 0:
        raise CheckpointError(f"{path}: field 'epoch' must be >= 0, got {ck['epoch']}")
    for key, state in ck["rng"].items():
        if not isinstance(state, torch.Tensor):
            raise CheckpointError(f"{path}: field 'rng.{key}' is not a tensor")
    diff = first_difference(ck["fingerprint"], fingerprint)
    if diff is not None:
        raise CheckpointError(
            f"{path}: checkpoint was written with a different config (field '{diff}'); "
            "use another output folder or delete the checkpoint"
        )
    return Checkpoint(
        path=path,
        name=name,
        epoch=ck["epoch"],
        fingerprint=ck["fingerprint"],
        model=ck["model"],
        optimizer=ck["optimizer"],
        rng=ck["rng"],
        extra=ck["extra"],
    )
