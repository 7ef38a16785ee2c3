"""Pretraining of the plausibility models (``marl-edit pretrain plausibility``): the (scenario,
agent) samples of a source, their split by source and their features, the resumable training of
the CVAE or the autoregressive model, its normaliser and model file.

A sample is one (scenario row, agent) pair. Its features are extracted once, up front (agent
frame at t_now, :mod:`marl_edit.plausibility.features`), and optionally augmented by mirroring y
(train-only). A ``val_fraction`` of the *source groups* (dataset files, or scenario rows) is
kept out of the gradient steps to report a validation NLL.

``cfg`` below is the ``pretrain plausibility`` config, read by field: ``seed``,
``max_samples``, ``val_fraction``, ``mirror``, ``cvae``, ``ar``, ``epochs``,
``normalizer_bins``, ``progress`` and ``fit_config()``.

    data = training_data(cfg, highway_samples(256, 0), cfg.cvae.features)
    path = train_one(ModelKind.CVAE, cfg, data, out, fingerprint=fp, log=print)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit.plausibility.autoregressive import ARModel
from marl_edit.plausibility.base import ModelKind, PlausibilityError, PlausibilityModel
from marl_edit.plausibility.cvae import CVAE
from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract, mirror_y
from marl_edit.plausibility.fit import fit, fit_normalizer
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sources.dataset import Dataset

EXTRACT_CHUNK = 512
"""Samples per feature-extraction call (bounds memory)."""


# ----------------------------------------------------------------------------- samples
@dataclasses.dataclass(frozen=True)
class SourceSamples:
    """The (scenario row, agent) samples of one source, before the split."""

    scenarios: Scenario
    rows: torch.Tensor
    """Scenario row of each sample. Shape: [S]."""
    agents: torch.Tensor
    """Agent slot of each sample. Shape: [S]."""
    groups: torch.Tensor
    """Source group of each sample (dataset file index, or scenario row); the validation split
    keeps whole groups out. Shape: [S]."""
    description: str


def _targets(sc: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """(scenario row, agent index) of every vehicle observed over the whole window."""
    vehicle = AgentType.vehicle_mask(sc.agent_type)
    full = sc.agent_valid.all(-1) & vehicle
    rows, agents = full.nonzero(as_tuple=True)
    return rows, agents


def _every_vehicle(sc: Scenario, description: str) -> SourceSamples:
    rows, agents = _targets(sc)
    return SourceSamples(sc, rows, agents, rows, description)


def ngsim_samples(ds: Dataset, path: Path) -> SourceSamples:
    """Agent 0 of every window of the NGSIM train dataset ``ds`` (at ``path``), grouped by file."""
    sc = ds.windows
    rows = torch.arange(sc.batch_size)
    desc = f"NGSIM train dataset {path} ({sc.batch_size} windows)"
    return SourceSamples(sc, rows, torch.zeros_like(rows), ds.source.long(), desc)


def highway_samples(n: int, seed: int) -> SourceSamples:
    """Every fully observed vehicle of ``n`` highway-env highway scenarios of ``seed``."""
    from marl_edit.sources.highway import default_cache_dir, generate

    sc = generate("highway", n, seed, cache_dir=default_cache_dir() / "scenarios", workers=2)
    return _every_vehicle(sc, f"highway-env highway traffic (n={n}, seed={seed})")


def file_samples(path: str) -> SourceSamples:
    """Every fully observed vehicle of the scenario file ``path``."""
    from marl_edit.scenario import load

    return _every_vehicle(load(path), f"scenario file {path}")


# ----------------------------------------------------------------------------- features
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


def _split(cfg, rows: torch.Tensor, agents: torch.Tensor, group: torch.Tensor):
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


def training_data(cfg, samples: SourceSamples, fcfg: FeatureConfig) -> TrainingData:
    """``samples`` split by source group, their features (``fcfg``) extracted, the training
    ones mirrored too with ``cfg.mirror``."""
    sc = samples.scenarios
    rows, agents, is_val, val_ids = _split(cfg, samples.rows, samples.agents, samples.groups)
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
    desc = samples.description + f"; {int(tr.sum())} train / {int(is_val.sum())} val samples"
    return TrainingData(
        train=train,
        train_plain=plain,
        val=val,
        description=desc,
        val_groups=tuple(int(i) for i in val_ids.sort().values.tolist()),
    )


def validation_windows(cfg, path: Path) -> Scenario:
    """The windows of the NGSIM train dataset at ``path`` from the validation source files that
    :func:`training_data` holds out under ``cfg`` (for tuning on train/ only, e.g. the
    corruption AUCs)."""
    from marl_edit.sources import dataset

    if not (path / "manifest.json").is_file():
        raise PlausibilityError(f"{path}: no NGSIM train dataset (run the pretraining first)")
    ds = dataset.load(path, split=dataset.Split.TRAIN)
    rows = torch.arange(ds.windows.batch_size)
    rows, _, is_val, _ = _split(cfg, rows, torch.zeros_like(rows), ds.source.long())
    if not is_val.any():
        raise PlausibilityError(f"{path}: val_fraction = {cfg.val_fraction} keeps no file out")
    return ds.windows.index(rows[is_val])


# ----------------------------------------------------------------------------- training
def build_model(kind: ModelKind, cfg) -> PlausibilityModel:
    """A freshly initialised model; init draws use ``torch.manual_seed(seed)`` in a forked RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return CVAE(cfg.cvae) if kind is ModelKind.CVAE else ARModel(cfg.ar)


def train_one(
    kind: ModelKind,
    cfg,
    data: TrainingData,
    out: Path,
    *,
    fingerprint: dict,
    log: Callable[[str], None] = print,
) -> Path:
    """Train (or resume from ``out/checkpoint-<kind>.pt``, written with ``fingerprint``) one
    model to ``cfg.epochs``, fit its normaliser on the un-mirrored training samples and write
    ``out/plausibility_<kind>.pt``; returns that path."""
    res = fit(
        build_model(kind, cfg),
        data.train,
        data.val,
        cfg.fit_config(),
        checkpoint_path=out / f"checkpoint-{kind.value}.pt",
        fingerprint=fingerprint,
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


def install(path: Path, kind: ModelKind) -> Path:
    """Copy a trained model file over the package's shipped default (atomically)."""
    from marl_edit.files import atomic_write
    from marl_edit.plausibility import default_model_path

    dest = default_model_path(kind)
    with atomic_write(dest, "wb") as f:
        f.write(Path(path).read_bytes())
    return dest
