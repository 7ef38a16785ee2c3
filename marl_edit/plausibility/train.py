"""Pretraining of the plausibility models (CVAE and autoregressive) on real driving data.

Data: the NGSIM train/ window dataset (built with :func:`marl_edit.sources.dataset.build` on
``default_data_dir()/"train"`` if missing), or, when no real data exists (or on request), windows
of highway-env IDM/MOBIL traffic from :func:`marl_edit.sources.highway.generate`, or any saved
scenario file. Held-out data is never read here. Each training sample is one (scenario, agent)
pair; its features are extracted once, up front (agent frame at t_now, see ``features.py``), and
optionally augmented by mirroring y (train-only). A ``val_fraction`` of the *source files* (train
split only) is kept out of the gradient steps to report a validation NLL.

Reproducibility: the weights are initialised under ``torch.manual_seed(seed)`` inside a forked
RNG, and every later random draw (batch order, the CVAE's reparameterisation noise) comes from one
explicit ``torch.Generator``: same seed and data, same weights (on CPU, same thread count).

Checkpointing: after every epoch ``<output>/checkpoint-<kind>.pt`` is written atomically (temp
file + ``os.replace``) with the weights, the optimizer state, the generator state, the epoch count
and the config. Re-running with the same output folder resumes from it: an interrupted run of N
epochs continued to M gives the same weights as an uninterrupted M-epoch run (the learning rate is
constant and the KL annealing is a function of epochs done, so nothing depends on the total).
A checkpoint written with a different config is refused, naming the differing field.

At the end the model's :class:`PiecewiseNormalizer` is fitted on the scores of the (un-mirrored)
training windows and the small model file ``<output>/plausibility_<kind>.pt`` is written
(``torch.load(weights_only=True)``-loadable plain data).

Entry points: :func:`pretrain` (typed config) and :func:`main_pretrain` (YAML path + overrides,
for the CLI).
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

from marl_edit.config import ConfigError, build, load_config, to_dict
from marl_edit.plausibility.autoregressive import ARConfig, ARModel
from marl_edit.plausibility.base import (
    ModelKind,
    PlausibilityError,
    PlausibilityModel,
    atomic_save,
)
from marl_edit.plausibility.cvae import CVAE, CVAEConfig
from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract, mirror_y
from marl_edit.plausibility.normalizer import PiecewiseNormalizer
from marl_edit.scenario import AgentType, Scenario

CHECKPOINT_FORMAT = "marl_edit.plausibility_checkpoint"
CHECKPOINT_VERSION = 1
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "plausibility.yaml"
EXTRACT_CHUNK = 512
"""Samples per feature-extraction call (bounds memory)."""


class TrainKind(enum.Enum):
    CVAE = "cvae"
    AR = "ar"
    BOTH = "both"

    @property
    def kinds(self) -> tuple[ModelKind, ...]:
        return (
            (ModelKind.CVAE, ModelKind.AR) if self is TrainKind.BOTH else (ModelKind(self.value),)
        )


class DataSource(enum.Enum):
    NGSIM = "ngsim"
    """The NGSIM train/ window dataset (agent 0 of every window is the target)."""
    HIGHWAY = "highway"
    """highway-env IDM/MOBIL traffic (every vehicle observed over the whole window is a target)."""
    FILE = "file"
    """A saved scenario file (``data_file``), targets as for HIGHWAY."""


@dataclasses.dataclass(frozen=True)
class PlausibilityConfig:
    """``marl-edit pretrain-plausibility``: train the CVAE and/or the autoregressive model."""

    kind: TrainKind = TrainKind.BOTH
    data: DataSource = DataSource.NGSIM
    dataset: str | None = None
    """NGSIM train dataset folder; None = ``<cache>/datasets/ngsim-train`` (built if missing)."""
    fallback_to_highway: bool = True
    """With data = ngsim and no NGSIM data on this machine, train on highway-env traffic."""
    data_file: str | None = None
    """Scenario file for data = file."""
    highway_n: int = 256
    """highway-env scenarios to generate for data = highway."""
    highway_seed: int = 0
    max_samples: int = 0
    """Use at most this many (scenario, agent) samples before augmentation (0 = all)."""
    mirror: bool = True
    """Also train on every sample mirrored about its x axis (y -> -y)."""
    val_fraction: float = 0.1
    """Share of the source files (train split) kept for the validation NLL (0 = none)."""
    epochs: int = 30
    batch_size: int = 128
    lr: float = 1e-3
    """Constant Adam learning rate."""
    grad_clip: float = 5.0
    """Max gradient norm (0 = no clipping)."""
    seed: int = 0
    output: str = "~/.cache/marl-edit/plausibility"
    """Output folder: checkpoints and the final model files (``~`` expanded)."""
    device: str = "cpu"
    threads: int = 1
    """torch intra-op threads (0 = torch's default). One is fastest on small shared CPUs."""
    normalizer_bins: int = 10
    """K of the piecewise reward normaliser."""
    progress: bool = True
    """Show a tqdm bar on stderr."""
    cvae: CVAEConfig = CVAEConfig()
    ar: ARConfig = ARConfig()

    def __post_init__(self):
        if self.epochs < 0 or self.batch_size < 1:
            raise ValueError(
                f"epochs >= 0 and batch_size >= 1 required, got {self.epochs}, {self.batch_size}"
            )
        if not (self.lr > 0 and self.grad_clip >= 0):
            raise ValueError(f"lr > 0 and grad_clip >= 0 required, got {self.lr}, {self.grad_clip}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.data is DataSource.FILE and not self.data_file:
            raise ValueError("data = file needs data_file")
        if self.highway_n < 1 or self.max_samples < 0 or self.threads < 0:
            raise ValueError("highway_n >= 1, max_samples >= 0 and threads >= 0 required")
        if self.normalizer_bins < 1:
            raise ValueError(f"normalizer_bins must be >= 1, got {self.normalizer_bins}")

    def model_config(self, kind: ModelKind):
        return self.cvae if kind is ModelKind.CVAE else self.ar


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


def default_dataset_path() -> Path:
    from marl_edit.sources.highway import default_cache_dir

    return default_cache_dir() / "datasets" / "ngsim-train"


def _targets(sc: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """(scenario row, agent index) of every vehicle observed over the whole window."""
    vehicle = sc.agent_type <= int(AgentType.MOTORCYCLE)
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


def _split(cfg: PlausibilityConfig, rows: torch.Tensor, agents: torch.Tensor, group: torch.Tensor):
    """Subsample to ``max_samples`` and split by source group; the only draws are from a
    generator seeded with ``cfg.seed``. Returns (rows, agents, is_val, val_ids)."""
    gen = torch.Generator().manual_seed(cfg.seed)
    if cfg.max_samples and rows.numel() > cfg.max_samples:
        keep = torch.randperm(rows.numel(), generator=gen)[: cfg.max_samples].sort().values
        rows, agents, group = rows[keep], agents[keep], group[keep]
    ids = torch.unique(group)
    n_val = int(math.floor(cfg.val_fraction * ids.numel()))
    val_ids = ids[torch.randperm(ids.numel(), generator=gen)[:n_val]]
    return rows, agents, torch.isin(group, val_ids), val_ids


def validation_windows(cfg: PlausibilityConfig) -> Scenario:
    """The NGSIM train/ windows of the validation source files :func:`load_training_data` holds
    out under ``cfg`` (for tuning on train/ only, e.g. the corruption AUCs)."""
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


def load_training_data(cfg: PlausibilityConfig, fcfg: FeatureConfig, log=print) -> TrainingData:
    """Scenarios + targets from the configured source, split by source, features extracted."""
    source = cfg.data
    group: torch.Tensor | None = None  # per sample, the source file / scenario it came from
    if source is DataSource.NGSIM:
        from marl_edit.sources import commonroad, dataset

        path = Path(cfg.dataset).expanduser() if cfg.dataset else default_dataset_path()
        root = commonroad.default_data_dir()
        if (path / "manifest.json").is_file():
            ds = dataset.load(path, split=dataset.Split.TRAIN)
        elif root is not None and (root / "train").is_dir():
            log(f"building the NGSIM train dataset at {path}")
            ds, _ = dataset.build([root / "train"], path, split=dataset.Split.TRAIN)
        elif cfg.fallback_to_highway:
            log("no NGSIM data found; training on highway-env traffic instead")
            source = DataSource.HIGHWAY
            ds = None
        else:
            raise PlausibilityError(f"{path}: no NGSIM train dataset and no data to build it from")
        if ds is not None:
            sc = ds.windows
            rows = torch.arange(sc.batch_size)
            agents = torch.zeros_like(rows)
            group = ds.source.long()
            desc = f"NGSIM train dataset {path} ({sc.batch_size} windows)"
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


# ----------------------------------------------------------------------------- checkpoints
def _fingerprint(cfg: PlausibilityConfig, kind: ModelKind) -> dict:
    """Config fields a resumed run must share with its checkpoint (all but epochs/progress)."""
    d = to_dict(cfg)
    for k in ("epochs", "progress", "output", "kind", "cvae", "ar", "device", "threads"):
        d.pop(k, None)
    d["model"] = to_dict(cfg.model_config(kind))
    return d


def _first_difference(a, b, where: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
            if d is not None:
                return d
        return None
    return None if a == b else where


def _check_checkpoint(ck, path: Path, kind: ModelKind, fingerprint: dict) -> None:
    if not isinstance(ck, dict):
        raise PlausibilityError(f"{path}: top level must be a dict")
    if ck.get("format") != CHECKPOINT_FORMAT:
        raise PlausibilityError(
            f"{path}: field 'format' must be {CHECKPOINT_FORMAT!r}, got {ck.get('format')!r}"
        )
    if ck.get("version") != CHECKPOINT_VERSION:
        raise PlausibilityError(
            f"{path}: field 'version' must be {CHECKPOINT_VERSION}, got {ck.get('version')!r}"
        )
    if ck.get("kind") != kind.value:
        raise PlausibilityError(
            f"{path}: field 'kind' is {ck.get('kind')!r}, expected {kind.value!r}"
        )
    for name, tp in (("epoch", int), ("model", dict), ("optimizer", dict), ("rng", torch.Tensor)):
        if not isinstance(ck.get(name), tp):
            raise PlausibilityError(f"{path}: field '{name}' is missing or not a {tp.__name__}")
    diff = _first_difference(ck.get("fingerprint"), fingerprint)
    if diff is not None:
        raise PlausibilityError(
            f"{path}: checkpoint was written with a different config (field '{diff}'); "
            "use another output folder or delete the checkpoint"
        )


# ----------------------------------------------------------------------------- training
def _batches(n: int, batch_size: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    for lo in range(0, n, batch_size):
        yield perm[lo : lo + batch_size]


def evaluate_nll(model: PlausibilityModel, f: AgentFeatures, batch: int = 512) -> float:
    """Mean score (negative ELBO / NLL) per sample [nats]."""
    model.eval()
    total = 0.0
    with torch.no_grad():
        for lo in range(0, f.batch_size, batch):
            idx = torch.arange(lo, min(lo + batch, f.batch_size))
            total += float(model.score_features(f.index(idx)).sum())
    return total / max(1, f.batch_size)


def score_all(model: PlausibilityModel, f: AgentFeatures, batch: int = 512) -> torch.Tensor:
    model.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, f.batch_size, batch):
            out.append(
                model.score_features(f.index(torch.arange(lo, min(lo + batch, f.batch_size))))
            )
    return torch.cat(out)


def build_model(kind: ModelKind, cfg: PlausibilityConfig) -> PlausibilityModel:
    """A freshly initialised model; init draws use ``torch.manual_seed(seed)`` in a forked RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return CVAE(cfg.cvae) if kind is ModelKind.CVAE else ARModel(cfg.ar)


def train_one(
    kind: ModelKind,
    cfg: PlausibilityConfig,
    data: TrainingData,
    out: Path,
    log: Callable[[str], None] = print,
) -> Path:
    """Train (or resume) one model to ``cfg.epochs``; returns the final model file path."""
    device = torch.device(cfg.device)
    model = build_model(kind, cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    fingerprint = _fingerprint(cfg, kind)
    ck_path = out / f"checkpoint-{kind.value}.pt"
    start, history = 0, []
    if ck_path.is_file():
        try:
            ck = torch.load(ck_path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise PlausibilityError(
                f"{ck_path}: not a readable checkpoint ({type(e).__name__}: {e})"
            ) from None
        _check_checkpoint(ck, ck_path, kind, fingerprint)
        try:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise PlausibilityError(
                f"{ck_path}: field 'model'/'optimizer' does not fit: {e}"
            ) from None
        gen.set_state(ck["rng"])
        start = int(ck["epoch"])
        history = list(ck.get("history", []))
        log(f"{kind.value}: resuming from {ck_path} at epoch {start}")
    train = data.train.to(device)
    n = train.batch_size
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    bar = None
    if cfg.progress and cfg.epochs > start:
        from tqdm import tqdm

        bar = tqdm(
            total=(cfg.epochs - start) * steps_per_epoch,
            desc=f"pretrain {kind.value}",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    for epoch in range(start, cfg.epochs):
        model.train()
        sums: dict[str, float] = {}
        for i, idx in enumerate(_batches(n, cfg.batch_size, gen)):
            progress = epoch + i / steps_per_epoch
            res = model.loss(train.index(idx.to(device)), gen, progress)
            opt.zero_grad(set_to_none=True)
            res["loss"].backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            for k, v in res.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, nll=f"{float(res['nll']):.1f}")
        record = {k: v / steps_per_epoch for k, v in sums.items()}
        record["epoch"] = epoch + 1
        if data.val is not None:
            record["val_score"] = evaluate_nll(model, data.val.to(device))
        history.append(record)
        atomic_save(
            {
                "format": CHECKPOINT_FORMAT,
                "version": CHECKPOINT_VERSION,
                "kind": kind.value,
                "epoch": epoch + 1,
                "fingerprint": fingerprint,
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": opt.state_dict(),
                "rng": gen.get_state(),
                "history": history,
            },
            ck_path,
        )
        if bar is not None:
            bar.clear()
        log(
            f"{kind.value} epoch {epoch + 1}/{cfg.epochs}: "
            + ", ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
        )
        if bar is not None:
            bar.refresh()
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    model = model.cpu().eval()
    scores = score_all(model, data.train_plain)
    model.normalizer = PiecewiseNormalizer.fit(
        scores, n_bins=cfg.normalizer_bins, fitted_on=data.description
    )
    final = out / f"plausibility_{kind.value}.pt"
    model.save(
        final,
        meta={
            "trained_on": data.description,
            "epochs": cfg.epochs,
            "seed": cfg.seed,
            "train_seconds_this_run": wall,
            "history": history,
        },
    )
    log(f"{kind.value}: wrote {final} ({final.stat().st_size / 1e6:.2f} MB)")
    return final


def pretrain(
    cfg: PlausibilityConfig, progress: Callable[[str], None] | None = None
) -> dict[ModelKind, Path]:
    """Train the configured model(s); returns kind -> final model file.

    ``progress``: a line logger (default: print to stderr when ``cfg.progress``).
    """
    log = progress or ((lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None))
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _pretrain(cfg, log)
    finally:
        torch.set_num_threads(threads)


def _pretrain(cfg: PlausibilityConfig, log: Callable[[str], None]) -> dict[ModelKind, Path]:
    out = Path(cfg.output).expanduser()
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


# ----------------------------------------------------------------------------- CLI entry
def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    cur = d
    for p in parts[:-1]:
        nxt = cur.get(p)
        if not isinstance(nxt, dict):
            nxt = {}
            cur[p] = nxt
        cur = nxt
    cur[parts[-1]] = value


def resolve_config(config_path: str | None, overrides: dict | None = None) -> PlausibilityConfig:
    """YAML (``configs/plausibility.yaml`` if None and present) + dotted-key overrides."""
    import yaml

    path = (
        Path(config_path) if config_path else (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    )
    if not overrides:
        return load_config(path, PlausibilityConfig) if path else PlausibilityConfig()
    data: dict = {}
    if path is not None:
        load_config(path, PlausibilityConfig)  # validates the file on its own (errors name it)
        data = yaml.safe_load(path.read_text()) or {}
    data = dict(data)
    for k, v in overrides.items():
        _set_dotted(data, k, v)
    where = f"{path} + overrides" if path else "overrides"
    try:
        return build(PlausibilityConfig, data)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def main_pretrain(config_path: str | None, overrides: dict) -> int:
    """CLI entry: train per the config; prints the model files; 0 on success, 2 on a bad config."""
    try:
        cfg = resolve_config(config_path, overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        paths = pretrain(cfg)
    except PlausibilityError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for k, p in paths.items():
        print(f"{k.value}: {p}")
    return 0


def _parse_value(text: str):
    import yaml

    return yaml.safe_load(text)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Pretrain the plausibility models.")
    ap.add_argument(
        "--config", default=None, help="YAML config (default configs/plausibility.yaml)"
    )
    ap.add_argument("overrides", nargs="*", help="dotted key=value overrides, e.g. epochs=5")
    ns = ap.parse_args()
    ov = {}
    for item in ns.overrides:
        if "=" not in item:
            ap.error(f"override {item!r} is not key=value")
        k, v = item.split("=", 1)
        ov[k] = _parse_value(v)
    raise SystemExit(main_pretrain(ns.config, ov))
