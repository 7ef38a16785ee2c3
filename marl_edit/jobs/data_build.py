"""``marl-edit data build``: cut recordings into fixed windows cached with a manifest.

CommonRoad (NGSIM) or Argoverse 2 files, or, with ``source = highway``, freshly recorded
highway-env traffic (no download). The dataset folder is rebuilt only when its manifest
(sources, their hashes, the window config) changed, unless ``force``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Annotated

import tyro

from marl_edit.config import ConfigError
from marl_edit.config.fields import MAX_POOL, check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import DataSource, World
from marl_edit.sources.dataset import Split, WindowConfig


@dataclasses.dataclass(frozen=True)
class Config:
    """Cut recordings into cached window datasets."""

    source: DataSource = DataSource.COMMONROAD
    """Recording format: commonroad, argoverse2, or highway (the embedded default, recorded highway-env traffic)."""
    paths: Annotated[tuple[str, ...], tyro.conf.arg(name="path"), tyro.conf.UseAppendAction] = ()
    """Recording files or folders (flag --path, repeatable; YAML key paths); empty = $MARL_EDIT_DATA/train for commonroad."""
    split: Split | None = None
    """train or heldout; None = heldout iff a path has a heldout folder in it."""
    out: str | None = None
    """Dataset folder; None = $MARL_EDIT_CACHE/datasets/<name>."""
    world: World = World.HIGHWAY
    """highway-env world (source highway only)."""
    n: int = 64
    """Scenarios to record (source highway only)."""
    seed: int = 0
    """Seed of the recorded traffic (source highway only)."""
    workers: int = 2
    """Processes recording highway-env traffic (source highway only)."""
    force: bool = False
    """Rebuild even if nothing changed."""
    quiet: bool = False
    """No progress bar on stderr."""
    window: WindowConfig = WindowConfig()
    """How recordings are cut into windows."""

    def __post_init__(self):
        if self.source is DataSource.FILE:
            raise ConfigError(
                "source: 'file' is for pretraining; use commonroad, argoverse2 or highway"
            )
        check_int("n", self.n, 1, high=MAX_POOL)
        check_int("seed", self.seed, 0)
        check_int("workers", self.workers, 1)


def _split(cfg: Config, paths: list[Path]) -> Split:
    from marl_edit.sources import dataset

    if cfg.split is not None:
        return cfg.split
    held = any(dataset.split_of(p) is Split.HELDOUT for p in paths)
    return Split.HELDOUT if held else Split.TRAIN


def run(cfg: Config) -> dict:
    """Build (or reuse) the dataset; returns its path, split, window and source counts."""
    from tqdm import tqdm

    from marl_edit.sources import dataset
    from marl_edit.sources.commonroad import default_data_dir
    from marl_edit.sources.highway import default_cache_dir

    if cfg.out is not None:
        checks.writable("out", cfg.out, folder=True)
    t0 = time.perf_counter()
    bar = tqdm(desc="building dataset", unit="file", file=sys.stderr, disable=cfg.quiet)

    def progress(done, total, name):
        bar.total = total
        bar.set_postfix_str(name)
        bar.update(done - bar.n)

    with bar:
        if cfg.source is DataSource.HIGHWAY:
            name = f"highway-{cfg.world.value}-n{cfg.n}-s{cfg.seed}"
            out = Path(cfg.out).expanduser() if cfg.out else default_cache_dir() / "datasets" / name
            ds, hit = dataset.build_highway(
                out,
                world=cfg.world.value,
                n=cfg.n,
                seed=cfg.seed,
                window=cfg.window,
                force=cfg.force,
                workers=cfg.workers,
                progress=progress,
            )
        else:
            paths = [Path(p).expanduser() for p in cfg.paths]
            if not paths:
                root = default_data_dir()
                if root is None:
                    raise ConfigError(
                        "paths: no data given and none found; set MARL_EDIT_DATA to the "
                        "commonroad-ngsim folder or pass --path (or use --source highway)"
                    )
                paths = [root / "train"]
            split = _split(cfg, paths)
            name = "-".join(p.stem for p in paths)[:60] + f"-{split.value}"
            out = Path(cfg.out).expanduser() if cfg.out else default_cache_dir() / "datasets" / name
            ds, hit = dataset.build(
                paths,
                out,
                split=split,
                window=cfg.window,
                loader=cfg.source.value,
                force=cfg.force,
                progress=progress,
            )
    return {
        "path": str(ds.path),
        "split": ds.split.value,
        "windows": len(ds),
        "sources": len(ds.manifest["sources"]),
        "cache_hit": hit,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def report(s: dict) -> str:
    """The summary as the line ``marl-edit data build`` prints."""
    state = "cache hit (nothing changed)" if s["cache_hit"] else "built"
    return (
        f"{state}: {s['windows']} windows from {s['sources']} sources "
        f"({s['split']}) -> {s['path']} in {s['seconds']} s"
    )
