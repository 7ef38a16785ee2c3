"""The NGSIM train/ window dataset the pretraining jobs fit on (never heldout/)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def default_dataset_path() -> Path:
    """``$MARL_EDIT_CACHE/datasets/ngsim-train``."""
    from marl_edit.sources.highway import default_cache_dir

    return default_cache_dir() / "datasets" / "ngsim-train"


def ngsim_train(path: str | Path | None = None, log: Callable[[str], None] = lambda s: None):
    """The train dataset at ``path`` (default :func:`default_dataset_path`) if it is built,
    else built there from ``$MARL_EDIT_DATA/train`` if that exists, else None."""
    from marl_edit.sources import commonroad, dataset

    path = Path(path).expanduser() if path else default_dataset_path()
    if (path / "manifest.json").is_file():
        return dataset.load(path, split=dataset.Split.TRAIN)
    root = commonroad.default_data_dir()
    if root is not None and (root / "train").is_dir():
        log(f"building the NGSIM train dataset at {path}")
        return dataset.build([root / "train"], path, split=dataset.Split.TRAIN)[0]
    return None
