"""``marl-edit pretrain plausibility``: train the CVAE and/or the autoregressive model.

Data: the NGSIM train/ window dataset (built with :func:`marl_edit.sources.dataset.build` on
``default_data_dir()/"train"`` if missing), or, when no real data exists (or on request), windows
of highway-env IDM/MOBIL traffic from :func:`marl_edit.sources.highway.generate`, or any saved
scenario file. Held-out data is never read here. Each training sample is one (scenario, agent)
pair; its features are extracted once, up front (agent frame at t_now, see
``plausibility/features.py``), and optionally augmented by mirroring y (train-only). A
``val_fraction`` of the *source files* (train split only) is kept out of the gradient steps to
report a validation NLL.

Reproducibility: the weights are initialised under ``torch.manual_seed(seed)`` inside a forked
RNG; every later draw comes from the training loop's own generator (``plausibility/fit.py``):
same seed and data, same weights (on CPU, same thread count). After every epoch
``<output>/checkpoint-<kind>.pt`` (``marl_edit.checkpoint``) is written; re-running with the same
output folder resumes from it exactly. A checkpoint written with a different config is refused,
naming the differing field.

At the end the model's :class:`PiecewiseNormalizer` is fitted on the scores of the (un-mirrored)
training windows and the small model file ``<output>/plausibility_<kind>.pt`` is written
(``torch.load(weights_only=True)``-loadable plain data); ``install`` copies it over the package's
shipped default in ``marl_edit/assets``.
"""

from __future__ import annotations

import dataclasses
import enum
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError, load_config
from marl_edit.config.fields import check_device_name, check_in_range, check_int
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import DataSource
from marl_edit.jobs.train_windows import default_dataset_path, ngsim_train
from marl_edit.plausibility.autoregressive import ARConfig
from marl_edit.plausibility.base import ModelKind, PlausibilityError
from marl_edit.plausibility.cvae import CVAEConfig
from marl_edit.plausibility.features import FeatureConfig
from marl_edit.plausibility.fit import FitConfig
from marl_edit.scenario import Scenario
from marl_edit.training import plausibility as plausibility_training
from marl_edit.training.plausibility import (
    TrainingData,
    file_samples,
    highway_samples,
    install,
    ngsim_samples,
    train_one,
    training_data,
)

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "plausibility.yaml"
"""The config file used when none is given (if present: a source checkout)."""
NOT_FINGERPRINTED = (
    "epochs",
    "progress",
    "output",
    "kind",
    "cvae",
    "ar",
    "device",
    "threads",
    "install",
)
"""Config fields a resumed run may change (the model's own config is fingerprinted per kind)."""


class TrainKind(enum.Enum):
    """Which model(s) to train."""

    CVAE = "cvae"
    AR = "ar"
    BOTH = "both"

    @property
    def kinds(self) -> tuple[ModelKind, ...]:
        return (
            (ModelKind.CVAE, ModelKind.AR) if self is TrainKind.BOTH else (ModelKind(self.value),)
        )


@dataclasses.dataclass(frozen=True)
class Config:
    """Train the CVAE and/or the autoregressive plausibility model."""

    kind: TrainKind = TrainKind.BOTH
    """cvae, ar or both."""
    data: DataSource = DataSource.COMMONROAD
    """commonroad (alias ngsim: NGSIM train/ windows, target agent 0), highway (highway-env traffic, every fully observed vehicle a target) or file."""
    dataset: str | None = None
    """NGSIM train dataset folder; None = $MARL_EDIT_CACHE/datasets/ngsim-train (built if missing)."""
    fallback_to_highway: bool = True
    """With data = commonroad and no NGSIM data on this machine, train on highway-env traffic."""
    data_file: str | None = None
    """Scenario file for data = file."""
    highway_n: int = 256
    """highway-env scenarios to generate for data = highway."""
    highway_seed: int = 0
    """Seed of the highway-env traffic."""
    max_samples: int = 0
    """Use at most this many (scenario, agent) samples before augmentation (0 = all)."""
    mirror: bool = True
    """Also train on every sample mirrored about its x axis (y -> -y)."""
    val_fraction: float = 0.1
    """Share of the source files (train split) kept for the validation NLL (0 = none)."""
    epochs: int = 30
    """Epochs to train (a resumed run continues to this many)."""
    batch_size: int = 128
    """Samples per Adam step."""
    lr: float = 1e-3
    """Constant Adam learning rate."""
    grad_clip: float = 5.0
    """Max gradient norm (0 = no clipping)."""
    seed: int = 0
    """Seed of the weights, the split and the batch order."""
    output: str | None = None
    """Output folder of the checkpoints and model files; None = $MARL_EDIT_CACHE/plausibility."""
    device: str = "cpu"
    """torch device of the training: cpu, cuda, cuda:N or mps."""
    threads: int = 1
    """torch intra-op threads (0 = torch's default). One is fastest on small shared CPUs."""
    normalizer_bins: int = 10
    """K of the piecewise reward normaliser."""
    progress: bool = True
    """Show a tqdm bar and per-epoch lines on stderr."""
    install: bool = False
    """Copy the trained model files over the package's shipped defaults (marl_edit/assets)."""
    cvae: CVAEConfig = CVAEConfig()
    """The CVAE."""
    ar: ARConfig = ARConfig()
    """The autoregressive model."""

    def __post_init__(self):
        FitConfig(self.epochs, self.batch_size, self.lr, self.grad_clip, self.seed, self.device)
        check_in_range("val_fraction", self.val_fraction, 0.0, 1.0, hi_open=True)
        if self.data is DataSource.ARGOVERSE2:
            raise ConfigError(
                "data: 'argoverse2' is not a pretraining source; use commonroad, highway or file"
            )
        if self.data is DataSource.FILE and not self.data_file:
            raise ConfigError("data = file needs data_file")
        check_int("highway_n", self.highway_n, 1)
        check_int("highway_seed", self.highway_seed, 0)
        check_int("max_samples", self.max_samples, 0)
        check_int("threads", self.threads, 0)
        check_int("seed", self.seed, 0)
        check_int("normalizer_bins", self.normalizer_bins, 1)
        check_device_name("device", self.device)

    def model_config(self, kind: ModelKind):
        return self.cvae if kind is ModelKind.CVAE else self.ar

    def fit_config(self) -> FitConfig:
        return FitConfig(
            self.epochs, self.batch_size, self.lr, self.grad_clip, self.seed, self.device
        )

    def output_dir(self) -> Path:
        from marl_edit.sources.highway import default_cache_dir

        return (
            Path(self.output).expanduser() if self.output else default_cache_dir() / "plausibility"
        )


def resolve_config(config_path: str | None = None, overrides: dict | None = None) -> Config:
    """YAML (``configs/plausibility.yaml`` if None and present) + dotted-key overrides."""
    path = config_path or (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    return load_config(path, Config, list((overrides or {}).items()))


# ----------------------------------------------------------------------------- data
def _dataset_path(cfg: Config) -> Path:
    return Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()


def load_training_data(cfg: Config, fcfg: FeatureConfig, log=print) -> TrainingData:
    """Scenarios + targets from the configured source, split by source, features extracted."""
    if cfg.data is DataSource.COMMONROAD:
        path = _dataset_path(cfg)
        ds = ngsim_train(path, log)
        if ds is not None:
            samples = ngsim_samples(ds, path)
        elif cfg.fallback_to_highway:
            log("no NGSIM data found; training on highway-env traffic instead")
            samples = highway_samples(cfg.highway_n, cfg.highway_seed)
        else:
            raise PlausibilityError(f"{path}: no NGSIM train dataset and no data to build it from")
    elif cfg.data is DataSource.HIGHWAY:
        samples = highway_samples(cfg.highway_n, cfg.highway_seed)
    else:
        samples = file_samples(cfg.data_file)
    return training_data(cfg, samples, fcfg)


def validation_windows(cfg: Config) -> Scenario:
    """The NGSIM train/ windows of the validation source files :func:`load_training_data`
    holds out under ``cfg`` (for tuning on train/ only, e.g. the corruption AUCs)."""
    return plausibility_training.validation_windows(cfg, _dataset_path(cfg))


# ----------------------------------------------------------------------------- training
def fingerprint(cfg: Config, kind: ModelKind) -> dict:
    """Config fields a resumed run must share with its checkpoint."""
    d = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    d["model"] = checkpoint.fingerprint(cfg.model_config(kind))
    return d


LEGACY = outputs.legacy_holding("checkpoint-*.pt", ("plausibility_*.pt", "tb", "*.json"))
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def pretrain(cfg: Config, progress: Callable[[str], None] | None = None) -> dict[ModelKind, Path]:
    """Train the configured model(s); returns kind -> final model file.

    ``progress``: a line logger (default: print to stderr when ``cfg.progress``).
    """
    log = progress or ((lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None))
    checks.require_device(cfg.device)
    claim = outputs.claim("output", cfg.output_dir(), "pretrain plausibility", legacy=LEGACY)
    out = claim.path
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        kinds = cfg.kind.kinds
        fcfgs = {cfg.model_config(k).features for k in kinds}
        data_by_fcfg = {f: load_training_data(cfg, f, log) for f in fcfgs}
        result = {}
        for k in kinds:
            data = data_by_fcfg[cfg.model_config(k).features]
            log(f"{k.value}: {data.description}")
            fp = fingerprint(cfg, k)
            result[k] = train_one(k, cfg, data, out, fingerprint=fp, log=log)
        return result
    except BaseException:  # a failed run leaves no half-made folder behind
        outputs.release(claim)
        raise
    finally:
        torch.set_num_threads(threads)


def run(cfg: Config) -> dict:
    """Train, install if asked; returns the summary (model files, seconds)."""
    if cfg.install:
        from marl_edit.plausibility import default_model_path

        for k in cfg.kind.kinds:
            checks.writable("install", default_model_path(k))
    t0 = time.perf_counter()
    paths = pretrain(cfg)
    models = {}
    for kind, path in paths.items():
        models[kind.value] = {
            "path": str(path),
            "installed": str(install(path, kind)) if cfg.install else None,
        }
    return {"models": models, "seconds": round(time.perf_counter() - t0, 1)}


def report(s: dict) -> str:
    """The summary as the lines ``marl-edit pretrain plausibility`` prints."""
    lines = []
    for kind, m in s["models"].items():
        line = f"{kind}: {m['path']}"
        if m["installed"]:
            line += f" -> installed as {m['installed']}"
        lines.append(line)
    lines.append(f"trained in {s['seconds']} s")
    return "\n".join(lines)
