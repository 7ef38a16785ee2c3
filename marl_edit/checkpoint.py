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
from marl_edit.files import (
    FileFormatError,
    atomic_torch_save,
    check_header,
    check_state_dict,
    load_torch,
)

FORMAT = "marl_edit.training_checkpoint"
VERSION = 1
MAX_EPOCH = 10**9
"""The most epochs (or rounds) a checkpoint may record done."""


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
        """Load the saved state into ``model``, ``optimizer`` and the named ``generators``; what
        does not fit (a key, a shape, a type) raises naming the file and the field."""
        check_state_dict(self.model, model.state_dict(), self.path, "model", CheckpointError)
        model.load_state_dict(self.model)
        try:
            check_optimizer_state(self.optimizer, optimizer)
            optimizer.load_state_dict(self.optimizer)
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            why = " ".join(str(e).split())
            raise CheckpointError(f"{self.path}: field 'optimizer' does not fit ({why})") from None
        missing = sorted(set(generators) - set(self.rng))
        if missing:
            raise CheckpointError(f"{self.path}: field 'rng.{missing[0]}' is missing")
        for key, gen in generators.items():
            try:
                gen.set_state(self.rng[key])
            except (RuntimeError, TypeError) as e:
                raise CheckpointError(f"{self.path}: field 'rng.{key}' does not fit: {e}") from None


def check_optimizer_state(state, optimizer: torch.optim.Optimizer) -> None:
    """``state`` (read from a file) is a state dict of ``optimizer``'s layout: its groups and
    their parameter counts, each per-parameter tensor of its parameter's shape, every float
    hyper-parameter finite (``torch.optim`` takes a NaN learning rate, or a wrongly shaped
    moment until the first step, without a word). Raises ValueError saying what differs."""
    import math

    if not isinstance(state, dict):
        raise ValueError(f"a {type(state).__name__}, expected a mapping")
    groups = state.get("param_groups")
    if not isinstance(state.get("state"), dict) or not isinstance(groups, list):
        raise ValueError("needs a 'state' mapping and a 'param_groups' list")
    if len(groups) != len(optimizer.param_groups):
        raise ValueError(f"{len(groups)} param_groups, expected {len(optimizer.param_groups)}")
    shapes = {}
    for i, (group, mine) in enumerate(zip(groups, optimizer.param_groups, strict=True)):
        if not isinstance(group, dict) or not isinstance(group.get("params"), list):
            raise ValueError(f"param_groups[{i}] is not a mapping with a 'params' list")
        if len(group["params"]) != len(mine["params"]):
            raise ValueError(
                f"param_groups[{i}] has {len(group['params'])} params, expected "
                f"{len(mine['params'])}"
            )
        shapes.update({k: p.shape for k, p in zip(group["params"], mine["params"], strict=True)})
        for k, v in group.items():
            for x in v if isinstance(v, list | tuple) and k != "params" else [v]:
                if isinstance(x, float) and not math.isfinite(x):
                    raise ValueError(f"param_groups[{i}].{k} is {x}")
    for k, entry in state["state"].items():
        if k not in shapes or not isinstance(entry, dict):
            raise ValueError(f"state.{k} is not the state of one of the optimizer's params")
        for name, v in entry.items():
            if torch.is_tensor(v) and v.dim() > 0 and v.shape != shapes[k]:
                raise ValueError(
                    f"state.{k}.{name} has shape {tuple(v.shape)}, expected {tuple(shapes[k])}"
                )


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
    if not 0 <= ck["epoch"] <= MAX_EPOCH:
        raise CheckpointError(
            f"{path}: field 'epoch' must be in [0, {MAX_EPOCH}], got {ck['epoch']}"
        )
    for key, v in ck["model"].items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(
                f"{path}: field 'model.{key}' is a {type(v).__name__}, expected a tensor"
            )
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
