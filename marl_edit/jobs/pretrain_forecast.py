"""``marl-edit pretrain forecast``: pretrain the VectorNet encoder on motion forecasting.

Data: the NGSIM train/ window dataset (:func:`marl_edit.jobs.train_windows.ngsim_train`: agent-
centric windows, 1 s history + now + 5 s future), or, when no NGSIM data exists (or on request),
windows of highway-env IDM/MOBIL traffic (``sources.highway.generate``). Every agent slot valid
at now with at least ``forecast.min_future`` valid future steps is a target (the AV slot too).

Evaluation (never trained or tuned on): the NGSIM heldout/ windows (built with
``sources.dataset.build(..., split=HELDOUT)`` into ``$MARL_EDIT_CACHE/datasets/ngsim-heldout``),
or, with highway data, highway-env traffic of another seed (``highway_eval_seed``). Reported:
minADE_K / minFDE_K of the model and minADE / minFDE of constant velocity on the same targets.

Reproducibility: weights initialised under ``torch.manual_seed(seed)`` inside a forked RNG; the
batch order comes from the job's own generator. After every epoch
``<output>/checkpoint-forecast.pt`` (``marl_edit.checkpoint``) is written; re-running with the
same output folder resumes from it exactly (a checkpoint of another config is refused, naming
the field). At the end the encoder alone is written to ``<output>/vectornet_encoder.pt``
(:func:`marl_edit.models.forecast.save_encoder`; load with ``models.load_encoder``). Nothing is
written into ``marl_edit/assets``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.config.fields import check_device_name, check_int, check_number
from marl_edit.errors import MarlEditError
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import DataSource
from marl_edit.jobs.train_windows import default_dataset_path, ngsim_train
from marl_edit.models.forecast import ForecastConfig, save_encoder
from marl_edit.models.vectornet import SHIPPED_ENCODER, VectorNetConfig
from marl_edit.training import forecast
from marl_edit.training.epochs import EpochRun
from marl_edit.training.forecast import NAME
from marl_edit.training.windows import WindowSets, highway_windows, ngsim_windows, subset

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "forecast.yaml"
"""The config file used when none is given (if present: a source checkout)."""
NOT_FINGERPRINTED = (
    "epochs",
    "progress",
    "output",
    "device",
    "threads",
    "eval_batch_size",
    "install",
)
"""Config fields a resumed run may change."""


class ForecastJobError(MarlEditError):
    """The forecasting pretraining cannot run (no data)."""


@dataclasses.dataclass(frozen=True)
class WindowData:
    """Where a window-trained job's training and held-out windows come from (the first fields of
    its config; :func:`load_data` reads them)."""

    data: DataSource = DataSource.COMMONROAD
    """commonroad (alias ngsim: NGSIM train/ windows; heldout/ for evaluation) or highway."""
    dataset: str | None = None
    """NGSIM train dataset folder; None = $MARL_EDIT_CACHE/datasets/ngsim-train (built if missing)."""
    fallback_to_highway: bool = True
    """With data = commonroad and no NGSIM data on this machine, use highway-env traffic."""
    highway_n: int = 256
    """highway-env scenarios to train on for data = highway."""
    highway_seed: int = 0
    """Seed of the highway-env training traffic."""
    highway_eval_n: int = 64
    """highway-env scenarios to evaluate on for data = highway."""
    highway_eval_seed: int = 1_000_003
    """Seed of the highway-env evaluation traffic (not the training seed)."""
    max_windows: int = 0
    """Train on at most this many windows (a seeded subset; 0 = all)."""
    max_eval_windows: int = 0
    """Evaluate on at most this many held-out windows (the first ones; 0 = all)."""

    def check_window_data(self) -> None:
        """The checks of these fields (call from the job config's ``__post_init__``)."""
        if self.data not in (DataSource.COMMONROAD, DataSource.HIGHWAY):
            raise ConfigError(
                f"data: {self.data.value!r} is not a source here; use commonroad or highway"
            )
        for name, low in (
            ("highway_n", 1),
            ("highway_seed", 0),
            ("highway_eval_n", 1),
            ("highway_eval_seed", 0),
            ("max_windows", 0),
            ("max_eval_windows", 0),
        ):
            check_int(name, getattr(self, name), low)


@dataclasses.dataclass(frozen=True)
class Config(WindowData):
    """Pretrain the VectorNet encoder on multi-modal motion forecasting."""

    epochs: int = 10
    """Epochs to train (a resumed run continues to this many)."""
    batch_size: int = 64
    """Windows per Adam step."""
    eval_batch_size: int = 128
    """Windows per evaluation forward pass."""
    lr: float = 1e-3
    """Adam learning rate (at epoch 0 of the cosine schedule)."""
    lr_min: float = 1e-4
    """Learning rate at the end of the cosine schedule."""
    lr_schedule_epochs: int = 0
    """Length of the cosine schedule lr -> lr_min in epochs (later epochs stay at lr_min); 0 = a
    constant lr. Separate from ``epochs`` so that a run extended to more epochs stays exact."""
    grad_clip: float = 5.0
    """Max gradient norm (0 = no clipping)."""
    seed: int = 0
    """Seed of the weights, the subset and the batch order."""
    output: str | None = None
    """Output folder of the checkpoint and the encoder file; None = $MARL_EDIT_CACHE/forecast."""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N or mps."""
    threads: int = 1
    """torch intra-op threads (0 = torch's default)."""
    progress: bool = True
    """Print per-epoch lines on stderr."""
    install: bool = False
    """Also copy the encoder over the package's shipped one
    (``marl_edit/assets/vectornet_forecast.pt``, the editor's default initialisation)."""
    encoder: VectorNetConfig = VectorNetConfig()
    """The VectorNet encoder (hidden dim, layers, heads, polylines)."""
    forecast: ForecastConfig = ForecastConfig()
    """The trajectory head and loss (K modes, horizon)."""

    def __post_init__(self):
        self.check_window_data()
        for name, low in (
            ("epochs", 0),
            ("lr_schedule_epochs", 0),
            ("batch_size", 1),
            ("eval_batch_size", 1),
            ("seed", 0),
            ("threads", 0),
        ):
            check_int(name, getattr(self, name), low)
        check_number("lr", self.lr, low=0.0)
        check_number("lr_min", self.lr_min, low=0.0, strict=False)
        check_number("grad_clip", self.grad_clip, low=0.0, strict=False)
        check_device_name("device", self.device)
        if abs(self.forecast.dt - self.encoder.polylines.dt) > 1e-9:
            raise ConfigError("forecast.dt must equal encoder.polylines.dt")

    def output_dir(self) -> Path:
        from marl_edit.sources.highway import default_cache_dir

        return Path(self.output).expanduser() if self.output else default_cache_dir() / "forecast"


# ----------------------------------------------------------------------------- data
def load_data(cfg: WindowData, log=print) -> WindowSets:
    """Training windows and held-out windows of the configured source (module docstring)."""
    sets = None
    if cfg.data is DataSource.COMMONROAD:
        path = Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()
        sets = ngsim_windows(ngsim_train(path, log), path, log)
        if sets is None and not cfg.fallback_to_highway:
            raise ForecastJobError(f"{path}: no NGSIM train/heldout data")
        if sets is None:
            log("no NGSIM data (train and heldout) found; using highway-env traffic instead")
    if sets is None:
        sets = highway_windows(cfg)
    return subset(sets, cfg)


LEGACY = outputs.legacy_holding(
    f"checkpoint-{NAME}.pt", ("checkpoint-*.pt", "*.pt", "tb", "summary.json")
)
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def run(cfg: Config) -> dict:
    """Train, evaluate on held-out windows, write the encoder; returns the summary."""
    log = (lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None)
    checks.require_device(cfg.device)
    claim = outputs.claim("output", cfg.output_dir(), "pretrain forecast", legacy=LEGACY)
    out = claim.path
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        data = load_data(cfg, log)
        log(f"{NAME}: train on {data.description}; evaluate on {data.heldout_description}")
        fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
        model, history, train_s = forecast.train(cfg, EpochRun(NAME, data.train, out, fp, log))
        metrics = forecast.evaluate(model, data.heldout, cfg)
        enc_path = save_encoder(
            model.encoder,
            out / "vectornet_encoder.pt",
            meta={
                "trained_on": data.description,
                "epochs": cfg.epochs,
                "seed": cfg.seed,
                "heldout": {"data": data.heldout_description, **metrics},
            },
        )
    except BaseException:  # a failed run leaves no half-made folder behind
        outputs.release(claim)
        raise
    finally:
        torch.set_num_threads(threads)
    installed = None
    if cfg.install:
        import shutil

        from marl_edit.files import atomic_with

        installed = str(atomic_with(SHIPPED_ENCODER, lambda tmp: shutil.copyfile(enc_path, tmp)))
    k = cfg.forecast.modes
    return {
        "encoder": str(enc_path),
        "installed": installed,
        "checkpoint": str(out / f"checkpoint-{NAME}.pt"),
        "train_data": data.description,
        "heldout_data": data.heldout_description,
        "train_windows": data.train.batch_size,
        "heldout_windows": data.heldout.batch_size,
        "epochs": cfg.epochs,
        "train_loss": history[-1]["loss"] if history else None,
        "history": history,
        "heldout": metrics,
        "beats_constant_velocity": bool(
            metrics[f"minADE_{k}"] < metrics["cv_ADE"]
            and metrics[f"minFDE_{k}"] < metrics["cv_FDE"]
        ),
        "train_seconds": round(train_s, 1),
        "seconds": round(time.perf_counter() - t0, 1),
    }


def report(s: dict) -> str:
    """The summary as the lines ``marl-edit pretrain forecast`` prints."""
    h = s["heldout"]
    k = next(key for key in h if key.startswith("minADE_")).split("_")[1]
    loss = "n/a" if s["train_loss"] is None else f"{s['train_loss']:.4f}"
    return "\n".join(
        [
            f"encoder: {s['encoder']}",
            f"trained on {s['train_data']}: {s['epochs']} epochs, final train loss {loss}",
            f"held-out ({s['heldout_data']}, {h['targets']} targets):",
            f"  model            minADE_{k} {h[f'minADE_{k}']:.3f} m  minFDE_{k} {h[f'minFDE_{k}']:.3f} m",
            f"  const. velocity  ADE      {h['cv_ADE']:.3f} m  FDE      {h['cv_FDE']:.3f} m",
            f"trained in {s['train_seconds']} s (total {s['seconds']} s)",
        ]
    )
