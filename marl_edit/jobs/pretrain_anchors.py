"""``marl-edit pretrain anchors``: k-means anchor prototypes of real train futures.

Fits ``k`` prototypes of agent 0's future (in its frame at t_now) over the windows of a train
dataset (NGSIM train/ by default; highway-env traffic when no real data exists) and writes them
to ``out`` (default ``$MARL_EDIT_CACHE/anchors/anchors_k<k>_s<seed>.pt``). Only ``install``
copies them over the package's shipped file ``marl_edit/assets/anchors_ngsim_k9.pt``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int, check_number
from marl_edit.errors import MarlEditError
from marl_edit.jobs import checks, outputs

HIGHWAY_FALLBACK = {"n": 64, "seed": 0, "workers": 2}
"""The highway-env dataset fitted on when no NGSIM data exists (``build_highway`` arguments)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Fit k-means anchor prototypes on the futures of a train dataset."""

    k: int = 9
    """Prototypes."""
    seed: int = 0
    """Seed of the k-means initialisation."""
    horizon: int = 50
    """Future steps per prototype (0.1 s each)."""
    min_speed: float = 1.0
    """Windows whose agent 0 is slower than this at t_now are skipped [m/s]."""
    dataset: str | None = None
    """A built train dataset folder; None = NGSIM train/ (built in $MARL_EDIT_CACHE if missing), else highway-env traffic."""
    out: str | None = None
    """Output file; None = $MARL_EDIT_CACHE/anchors/anchors_k<k>_s<seed>.pt."""
    install: bool = False
    """Also copy the file over the package's shipped prototypes (marl_edit/assets)."""
    quiet: bool = False
    """No progress output on stderr."""

    def __post_init__(self):
        check_int("k", self.k, 1)
        check_int("seed", self.seed, 0)
        check_int("horizon", self.horizon, 1)
        check_number("min_speed", self.min_speed, low=0.0, strict=False)


def default_out(cfg: Config) -> Path:
    """Where the prototypes go without ``out``."""
    from marl_edit.sources.highway import default_cache_dir

    return default_cache_dir() / "anchors" / f"anchors_k{cfg.k}_s{cfg.seed}.pt"


def train_dataset(cfg: Config):
    """The dataset to fit on (see :attr:`Config.dataset`)."""
    from marl_edit.jobs.train_windows import ngsim_train
    from marl_edit.sources import dataset
    from marl_edit.sources.highway import default_cache_dir

    log = (lambda s: None) if cfg.quiet else (lambda s: print(s, file=sys.stderr))
    if cfg.dataset:
        path = Path(cfg.dataset).expanduser()
        if not (path / "manifest.json").is_file():
            raise ConfigError(f"dataset: {path}: not a built dataset folder (no manifest.json)")
        return dataset.load(path, split=dataset.Split.TRAIN)
    ds = ngsim_train(log=log)
    if ds is not None:
        return ds
    h = HIGHWAY_FALLBACK
    log("no NGSIM data found; fitting on highway-env traffic instead")
    out = default_cache_dir() / "datasets" / f"highway-highway-n{h['n']}-s{h['seed']}"
    return dataset.build_highway(out, n=h["n"], seed=h["seed"], workers=h["workers"])[0]


def _prototypes(path: Path) -> bool:
    """Whether ``path`` is a prototypes file (this job's output: it may be refitted)."""
    from marl_edit.risk import load_prototypes

    try:
        load_prototypes(path)
    except MarlEditError:
        return False
    return True


def run(cfg: Config) -> dict:
    """Fit and write the prototypes (and install them if asked); returns the summary."""
    from marl_edit.files import atomic_write
    from marl_edit.risk import default_prototypes_path, fit_prototypes, save_prototypes

    out = outputs.output_file("out", cfg.out if cfg.out else default_out(cfg), ours=_prototypes)
    installed = default_prototypes_path() if cfg.install else None
    if installed is not None:
        checks.writable("install", installed)
    ds = train_dataset(cfg)
    t0 = time.perf_counter()
    result = fit_prototypes(
        ds.windows, cfg.k, horizon=cfg.horizon, seed=cfg.seed, min_speed=cfg.min_speed
    )
    fitted_on = f"{ds.path.name} ({len(ds)} windows)"
    save_prototypes(out, result, fitted_on=fitted_on, seed=cfg.seed)
    if installed is not None:
        with atomic_write(installed, "wb") as f:
            f.write(out.read_bytes())
    return {
        "k": cfg.k,
        "seed": cfg.seed,
        "futures": int(result.counts.sum()),
        "dataset": str(ds.path),
        "out": str(out),
        "installed": str(installed) if installed is not None else None,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def report(s: dict) -> str:
    """The summary as the line ``marl-edit pretrain anchors`` prints."""
    line = (
        f"{s['k']} anchor prototypes from {s['futures']} real futures of "
        f"{Path(s['dataset']).name} -> {s['out']}"
    )
    if s["installed"]:
        line += f" -> installed as {s['installed']}"
    return line + f" in {s['seconds']} s"
