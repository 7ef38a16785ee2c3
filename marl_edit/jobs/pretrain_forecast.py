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
from collections.abc import Mapping
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.config.fields import check_device_name, check_int, check_number
from marl_edit.errors import MarlEditError
from marl_edit.jobs import checks
from marl_edit.jobs.choices import DataSource
from marl_edit.models.forecast import (
    ForecastConfig,
    Forecaster,
    future_targets,
    min_ade_fde,
    save_encoder,
)
from marl_edit.models.polylines import SCENE_KEYS
from marl_edit.models.vectornet import SHIPPED_ENCODER, VectorNetConfig
from marl_edit.scenario import Scenario
from marl_edit.training.epochs import fit_epochs

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "forecast.yaml"
"""The config file used when none is given (if present: a source checkout)."""
NAME = "forecast"
HIGHWAY_WORKERS_FROM = 16
"""highway-env scenario counts from which the traffic is recorded in two processes."""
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
OBS_KEYS = SCENE_KEYS
"""The observation keys (``EditorCore.observation``) the encoder reads, besides ``t_now``."""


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
def observation(sc: Scenario) -> dict[str, torch.Tensor]:
    """The encoder's inputs of a Scenario batch (the keys of ``EditorCore.observation``)."""
    obs = {k: getattr(sc, k) for k in OBS_KEYS}
    obs["t_now"] = torch.full((sc.batch_size,), int(sc.t_now), dtype=torch.long)
    return obs


def crop(obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Drop the agent slots, lanes, lane points and regions empty in every row of the batch
    (the encoder is padding-invariant, so this only saves time). Agent slot 0 is kept."""
    out = dict(obs)
    a = obs["agent_valid"].any(-1).any(0)
    a[0] = True
    for k in ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type"):
        out[k] = out[k][:, a]
    lv = obs["lane_valid"]
    lanes = lv.any(-1).any(0)
    pts = lv.any(1).any(0).nonzero()
    p = int(pts.max()) + 1 if pts.numel() else 1
    out["lane_xy"] = obs["lane_xy"][:, lanes, :p]
    out["lane_valid"] = lv[:, lanes, :p]
    out["lane_width"] = obs["lane_width"][:, lanes]
    r = obs["region_valid"].any(0)
    out["region_box"] = obs["region_box"][:, r]
    out["region_valid"] = obs["region_valid"][:, r]
    return out


def encoder_view(obs: Mapping[str, torch.Tensor], cfg: Config) -> dict[str, torch.Tensor]:
    """``obs`` without the agent steps the encoder ignores (:func:`~marl_edit.models.polylines.
    history_view`): this only saves time. Targets come from ``obs``."""
    from marl_edit.models.polylines import history_view

    return history_view(obs, cfg.encoder.polylines)


def to_device(obs: Mapping[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
    """Every tensor of ``obs`` on ``device``."""
    return {k: v.to(device) for k, v in obs.items()}


@dataclasses.dataclass(frozen=True)
class Data:
    train: Scenario
    heldout: Scenario
    description: str
    heldout_description: str


def load_data(cfg: WindowData, log=print) -> Data:
    """Training windows and held-out windows of the configured source (module docstring)."""
    from marl_edit.jobs.train_windows import default_dataset_path, ngsim_train

    source = cfg.data
    if source is DataSource.COMMONROAD:
        path = Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()
        ds = ngsim_train(path, log)
        held = ngsim_heldout(log) if ds is not None else None
        if ds is not None and held is not None:
            train, desc = (
                ds.windows,
                f"NGSIM train dataset {path} ({ds.windows.batch_size} windows)",
            )
            heldout, hdesc = held
        elif cfg.fallback_to_highway:
            log("no NGSIM data (train and heldout) found; using highway-env traffic instead")
            source = DataSource.HIGHWAY
        else:
            raise ForecastJobError(f"{path}: no NGSIM train/heldout data")
    if source is DataSource.HIGHWAY:
        from marl_edit.sources.highway import default_cache_dir, generate

        cache = default_cache_dir() / "scenarios"

        def traffic(n: int, seed: int) -> Scenario:
            # worker processes pay off only for many scenarios (same tensors either way)
            workers = 2 if n >= HIGHWAY_WORKERS_FROM else 1
            return generate("highway", n, seed, cache_dir=cache, workers=workers)

        train = traffic(cfg.highway_n, cfg.highway_seed)
        heldout = traffic(cfg.highway_eval_n, cfg.highway_eval_seed)
        desc = f"highway-env highway traffic (n={cfg.highway_n}, seed={cfg.highway_seed})"
        hdesc = (
            f"highway-env highway traffic (n={cfg.highway_eval_n}, seed={cfg.highway_eval_seed})"
        )
    if cfg.max_windows and train.batch_size > cfg.max_windows:
        gen = torch.Generator().manual_seed(cfg.seed)
        keep = torch.randperm(train.batch_size, generator=gen)[: cfg.max_windows].sort().values
        train = train.index(keep)
        desc += f"; subset of {cfg.max_windows}"
    if cfg.max_eval_windows and heldout.batch_size > cfg.max_eval_windows:
        heldout = heldout.index(torch.arange(cfg.max_eval_windows))
        hdesc += f"; first {cfg.max_eval_windows}"
    return Data(train, heldout, desc, hdesc)


def ngsim_heldout(log):
    """(windows, description) of NGSIM heldout/, built (cached) if needed; None if absent."""
    from marl_edit.sources import commonroad, dataset
    from marl_edit.sources.highway import default_cache_dir

    path = default_cache_dir() / "datasets" / "ngsim-heldout"
    root = commonroad.default_data_dir()
    if root is not None and (root / "heldout").is_dir():
        ds, hit = dataset.build([root / "heldout"], path, split=dataset.Split.HELDOUT)
    elif (path / "manifest.json").is_file():
        ds = dataset.load(path, split=dataset.Split.HELDOUT)
    else:
        return None
    return ds.windows, f"NGSIM heldout dataset {path} ({ds.windows.batch_size} windows)"


# ----------------------------------------------------------------------------- training
def build_model(cfg: Config) -> Forecaster:
    """A fresh model; init draws use ``torch.manual_seed(seed)`` in a forked RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return Forecaster(cfg.encoder, cfg.forecast)


@torch.no_grad()
def evaluate(model: Forecaster, windows: Scenario, cfg: Config) -> dict:
    """minADE_K / minFDE_K of the model and of constant velocity on every target of
    ``windows`` (means over targets, metres)."""
    device, batch_size = torch.device(cfg.device), cfg.eval_batch_size
    model.eval()
    sums = torch.zeros(4, dtype=torch.float64)
    n = 0
    for lo in range(0, windows.batch_size, batch_size):
        part = windows.index(torch.arange(lo, min(lo + batch_size, windows.batch_size)))
        obs = to_device(crop(observation(part)), device)
        tg = future_targets(obs, model.cfg)
        if not tg.target.any():
            continue
        modes, _ = model(encoder_view(obs, cfg), tg.cv)
        sel = tg.target
        ade, fde = min_ade_fde(modes[sel], tg.xy[sel], tg.valid[sel])
        cade, cfde = min_ade_fde(tg.cv[sel][:, None], tg.xy[sel], tg.valid[sel])
        sums += torch.stack([ade.sum(), fde.sum(), cade.sum(), cfde.sum()]).double().cpu()
        n += int(sel.sum())
    model.train()
    m = (sums / max(n, 1)).tolist()
    k = model.cfg.modes
    return {
        "targets": n,
        f"minADE_{k}": round(m[0], 4),
        f"minFDE_{k}": round(m[1], 4),
        "cv_ADE": round(m[2], 4),
        "cv_FDE": round(m[3], 4),
    }


def train(cfg: Config, data: Data, out: Path, log=print) -> tuple[Forecaster, list[dict], float]:
    """Train (or resume) to ``cfg.epochs``; returns (model, history, seconds this run)."""
    device = torch.device(cfg.device)
    model = build_model(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed + 1)

    def batch_loss(part):
        obs = to_device(crop(observation(part)), device)
        tg = future_targets(obs, cfg.forecast)
        if not tg.target.any():
            return None
        loss, parts = model.loss(encoder_view(obs, cfg), tg)
        return loss, {"reg": parts["reg"], "cls": parts["cls"]}

    fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    history, seconds = fit_epochs(
        cfg,
        name=NAME,
        model=model,
        opt=opt,
        gen=gen,
        windows=data.train,
        batch_loss=batch_loss,
        fingerprint=fp,
        out=out,
        log=log,
    )
    return model, history, seconds


def run(cfg: Config) -> dict:
    """Train, evaluate on held-out windows, write the encoder; returns the summary."""
    log = (lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None)
    checks.require_device(cfg.device)
    out = checks.writable("output", cfg.output_dir(), folder=True)
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        out.mkdir(parents=True, exist_ok=True)
        data = load_data(cfg, log)
        log(f"{NAME}: train on {data.description}; evaluate on {data.heldout_description}")
        model, history, train_s = train(cfg, data, out, log)
        metrics = evaluate(model, data.heldout, cfg)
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
