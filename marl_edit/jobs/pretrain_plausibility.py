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
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError, load_config
from marl_edit.config.fields import check_device_name, check_in_range, check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import DataSource
from marl_edit.plausibility.autoregressive import ARConfig, ARModel
from marl_edit.plausibility.base import ModelKind, PlausibilityError, PlausibilityModel
from marl_edit.plausibility.cvae import CVAE, CVAEConfig
from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract, mirror_y
from marl_edit.plausibility.fit import FitConfig, fit, fit_normalizer
from marl_edit.scenario import AgentType, Scenario

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "plausibility.yaml"
"""The config file used when none is given (if present: a source checkout)."""
EXTRACT_CHUNK = 512
"""Samples per feature-extraction call (bounds memory)."""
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
@dataclasses.dataclass(frozen=True)
class TrainingData:
    """Extracted features of the training and validation samples."""

    train: AgentFeatures
    """Training samples, augmented (mirrored copies appended) if configured."""
    train_plain: AgentFeatures
    """Training samples without augmentation (for the normaliser)."""
    val: AgentFeatures | None
    description: str
    val_groups: tuple[int, ...] = ()
    """Source ids (dataset file index, or scenario row) held out for validation."""


def _targets(sc: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """(scenario row, agent index) of every vehicle observed over the whole window."""
    vehicle = AgentType.vehicle_mask(sc.agent_type)
    full = sc.agent_valid.all(-1) & vehicle
    rows, agents = full.nonzero(as_tuple=True)
    return rows, agents


def _extract_all(
    sc: Scenario, rows: torch.Tensor, agents: torch.Tensor, fcfg: FeatureConfig, mirror: bool
) -> AgentFeatures:
    parts = []
    for lo in range(0, rows.numel(), EXTRACT_CHUNK):
        r, a = rows[lo : lo + EXTRACT_CHUNK], agents[lo : lo + EXTRACT_CHUNK]
        chunk = sc.index(r)
        if mirror:
            chunk = mirror_y(chunk)
        with torch.no_grad():
            parts.append(extract(chunk, a, fcfg))
    return AgentFeatures.cat(parts)


def _split(cfg: Config, rows: torch.Tensor, agents: torch.Tensor, group: torch.Tensor):
    """Subsample to ``max_samples`` and split by source group; the only draws are from a generator seeded with ``cfg.seed``. Returns (rows, agents, is_val, val_ids)."""
    gen = torch.Generator().manual_seed(cfg.seed)
    if cfg.max_samples and rows.numel() > cfg.max_samples:
        keep = torch.randperm(rows.numel(), generator=gen)[: cfg.max_samples].sort().values
        rows, agents, group = rows[keep], agents[keep], group[keep]
    ids = torch.unique(group)
    n_val = int(math.floor(cfg.val_fraction * ids.numel()))
    val_ids = ids[torch.randperm(ids.numel(), generator=gen)[:n_val]]
    return rows, agents, torch.isin(group, val_ids), val_ids


def validation_windows(cfg: Config) -> Scenario:
    """The NGSIM train/ windows of the validation source files :func:`load_training_data` holds out under ``cfg`` (for tuning on train/ only, e.g. the corruption AUCs)."""
    from marl_edit.jobs.train_windows import default_dataset_path
    from marl_edit.sources import dataset

    path = Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()
    if not (path / "manifest.json").is_file():
        raise PlausibilityError(f"{path}: no NGSIM train dataset (run the pretraining first)")
    ds = dataset.load(path, split=dataset.Split.TRAIN)
    rows = torch.arange(ds.windows.batch_size)
    rows, _, is_val, _ = _split(cfg, rows, torch.zeros_like(rows), ds.source.long())
    if not is_val.any():
        raise PlausibilityError(f"{path}: val_fraction = {cfg.val_fraction} keeps no file out")
    return ds.windows.index(rows[is_val])


def load_training_data(cfg: Config, fcfg: FeatureConfig, log=print) -> TrainingData:
    """Scenarios + targets from the configured source, split by source, features extracted."""
    from marl_edit.jobs.train_windows import default_dataset_path, ngsim_train

    source = cfg.data
    if source is DataSource.COMMONROAD:
        path = Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()
        ds = ngsim_train(path, log)
        if ds is not None:
            sc = ds.windows
            rows = torch.arange(sc.batch_size)
            agents = torch.zeros_like(rows)
            group = ds.source.long()
            desc = f"NGSIM train dataset {path} ({sc.batch_size} windows)"
        elif cfg.fallback_to_highway:
            log("no NGSIM data found; training on highway-env traffic instead")
            source = DataSource.HIGHWAY
        else:
            raise PlausibilityError(f"{path}: no NGSIM train dataset and no data to build it from")
    if source is DataSource.HIGHWAY:
        from marl_edit.sources.highway import default_cache_dir, generate

        sc = generate(
            "highway",
            cfg.highway_n,
            cfg.highway_seed,
            cache_dir=default_cache_dir() / "scenarios",
            workers=2,
        )
        rows, agents = _targets(sc)
        group = rows
        desc = f"highway-env highway traffic (n={cfg.highway_n}, seed={cfg.highway_seed})"
    elif source is DataSource.FILE:
        from marl_edit.scenario import load

        sc = load(cfg.data_file)
        rows, agents = _targets(sc)
        group = rows
        desc = f"scenario file {cfg.data_file}"
    rows, agents, is_val, val_ids = _split(cfg, rows, agents, group)
    tr = ~is_val
    plain = _extract_all(sc, rows[tr], agents[tr], fcfg, mirror=False)
    train = plain
    if cfg.mirror:
        train = AgentFeatures.cat(
            [plain, _extract_all(sc, rows[tr], agents[tr], fcfg, mirror=True)]
        )
    val = (
        _extract_all(sc, rows[is_val], agents[is_val], fcfg, mirror=False) if is_val.any() else None
    )
    desc += f"; {int(tr.sum())} train / {int(is_val.sum())} val samples"
    return TrainingData(
        train=train,
        train_plain=plain,
        val=val,
        description=desc,
        val_groups=tuple(int(i) for i in val_ids.sort().values.tolist()),
    )


# ----------------------------------------------------------------------------- training
def fingerprint(cfg: Config, kind: ModelKind) -> dict:
    """Config fields a resumed run must share with its checkpoint."""
    d = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    d["model"] = checkpoint.fingerprint(cfg.model_config(kind))
    return d


def build_model(kind: ModelKind, cfg: Config) -> PlausibilityModel:
    """A freshly initialised model; init draws use ``torch.manual_seed(seed)`` in a forked RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return CVAE(cfg.cvae) if kind is ModelKind.CVAE else ARModel(cfg.ar)


def train_one(
    kind: ModelKind, cfg: Config, data: TrainingData, out: Path, log: Callable[[str], None] = print
) -> Path:
    """Train (or resume) one model to ``cfg.epochs``; returns the final model file path."""
    res = fit(
        build_model(kind, cfg),
        data.train,
        data.val,
        cfg.fit_config(),
        checkpoint_path=out / f"checkpoint-{kind.value}.pt",
        fingerprint=fingerprint(cfg, kind),
        name=kind.value,
        log=log,
        progress=cfg.progress,
    )
    model = res.model
    model.normalizer = fit_normalizer(
        model, data.train_plain, cfg.normalizer_bins, fitted_on=data.description
    )
    final = out / f"plausibility_{kind.value}.pt"
    model.save(
        final,
        meta={
            "trained_on": data.description,
            "epochs": cfg.epochs,
            "seed": cfg.seed,
            "train_seconds_this_run": res.seconds,
            "history": res.history,
        },
    )
    log(f"{kind.value}: wrote {final} ({final.stat().st_size / 1e6:.2f} MB)")
    return final


def pretrain(cfg: Config, progress: Callable[[str], None] | None = None) -> dict[ModelKind, Path]:
    """Train the configured model(s); returns kind -> final model file.

    ``progress``: a line logger (default: print to stderr when ``cfg.progress``).
    """
    log = progress or ((lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None))
    checks.require_device(cfg.device)
    out = checks.writable("output", cfg.output_dir(), folder=True)
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        out.mkdir(parents=True, exist_ok=True)
        kinds = cfg.kind.kinds
        fcfgs = {cfg.model_config(k).features for k in kinds}
        data_by_fcfg = {f: load_training_data(cfg, f, log) for f in fcfgs}
        result = {}
        for k in kinds:
            data = data_by_fcfg[cfg.model_config(k).features]
            log(f"{k.value}: {data.description}")
            result[k] = train_one(k, cfg, data, out, log)
        return result
    finally:
        torch.set_num_threads(threads)


def install(path: Path, kind: ModelKind) -> Path:
    """Copy a trained model file over the package's shipped default (atomically)."""
    from marl_edit.files import atomic_write
    from marl_edit.plausibility import default_model_path

    dest = default_model_path(kind)
    with atomic_write(dest, "wb") as f:
        f.write(Path(path).read_bytes())
    return dest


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
