"""Fitting a plausibility model on extracted feature tensors: the training loop.

``fit`` runs Adam over shuffled mini-batches of :class:`AgentFeatures` for ``epochs`` epochs,
writing a resumable checkpoint (``marl_edit.checkpoint``) after each one and resuming from it
when it exists. Every random draw of the loop (batch order, the CVAE's reparameterisation noise)
comes from one ``torch.Generator`` seeded with ``seed + 1`` and saved in the checkpoint, the
learning rate is constant, and schedules (KL annealing) are functions of epochs done, so a run
of N epochs continued to M gives the same weights as an uninterrupted M-epoch run.

This module knows nothing of data sources, jobs or job configs: callers hand it a model and its
feature tensors (see ``marl_edit.jobs.pretrain_plausibility``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.plausibility.base import PlausibilityModel
from marl_edit.plausibility.features import AgentFeatures
from marl_edit.plausibility.normalizer import PiecewiseNormalizer

RNG = "batches"
"""Name of the loop's generator in the checkpoint's ``rng`` field."""


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Knobs of the training loop."""

    epochs: int = 30
    """Epochs to reach (a resumed run continues from the checkpoint's epoch)."""
    batch_size: int = 128
    """Samples per Adam step."""
    lr: float = 1e-3
    """Constant Adam learning rate."""
    grad_clip: float = 5.0
    """Max gradient norm (0 = no clipping)."""
    seed: int = 0
    """The loop's generator is seeded with seed + 1."""
    device: str = "cpu"
    """torch device of the training."""

    def __post_init__(self):
        if self.epochs < 0 or self.batch_size < 1:
            raise ValueError(
                f"epochs >= 0 and batch_size >= 1 required, got {self.epochs}, {self.batch_size}"
            )
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {self.lr}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip >= 0):
            raise ValueError(f"grad_clip must be a finite number >= 0, got {self.grad_clip}")


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What :func:`fit` returns."""

    model: PlausibilityModel
    """The trained model, on the CPU, in eval mode."""
    history: list
    """One dict of mean losses (and ``val_score``) per epoch, from epoch 1."""
    resumed_from: int
    """Epochs the checkpoint had done (0 for a fresh run)."""
    seconds: float
    """Wall time of the epochs run now."""


def _batches(n: int, batch_size: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    for lo in range(0, n, batch_size):
        yield perm[lo : lo + batch_size]


def score_all(model: PlausibilityModel, f: AgentFeatures, batch: int = 512) -> torch.Tensor:
    """Scores (higher = less plausible) of every sample [nats]. Shape: [B]."""
    model.eval()
    out = []
    with torch.no_grad():
        for lo in range(0, f.batch_size, batch):
            out.append(
                model.score_features(f.index(torch.arange(lo, min(lo + batch, f.batch_size))))
            )
    return torch.cat(out)


def evaluate_nll(model: PlausibilityModel, f: AgentFeatures, batch: int = 512) -> float:
    """Mean score (negative ELBO / NLL) per sample [nats]."""
    return float(score_all(model, f, batch).sum()) / max(1, f.batch_size)


def fit(
    model: PlausibilityModel,
    train: AgentFeatures,
    val: AgentFeatures | None,
    cfg: FitConfig,
    *,
    checkpoint_path: str | Path,
    fingerprint: dict,
    name: str,
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> FitResult:
    """Train ``model`` (freshly initialised) on ``train`` to ``cfg.epochs``, resuming from
    ``checkpoint_path`` if it exists (refused if written for another ``name`` or
    ``fingerprint``). ``progress``: a tqdm bar of the steps on stderr."""
    ck_path = Path(checkpoint_path)
    device = torch.device(cfg.device)
    model = model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    start, history = 0, []
    if ck_path.is_file():
        ck = checkpoint.load(ck_path, name=name, fingerprint=fingerprint)
        ck.restore(model, opt, {RNG: gen})
        start = ck.epoch
        history = list(ck.extra.get("history", []))
        log(f"{name}: resuming from {ck_path} at epoch {start}")
    train = train.to(device)
    n = train.batch_size
    steps_per_epoch = math.ceil(n / cfg.batch_size)
    bar = None
    if progress and cfg.epochs > start:
        from tqdm import tqdm

        bar = tqdm(
            total=(cfg.epochs - start) * steps_per_epoch, desc=f"pretrain {name}", file=sys.stderr
        )
    t0 = time.perf_counter()
    for epoch in range(start, cfg.epochs):
        model.train()
        sums: dict[str, float] = {}
        for i, idx in enumerate(_batches(n, cfg.batch_size, gen)):
            res = model.loss(train.index(idx.to(device)), gen, epoch + i / steps_per_epoch)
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
        if val is not None:
            record["val_score"] = evaluate_nll(model, val.to(device))
        history.append(record)
        checkpoint.save(
            ck_path,
            name=name,
            epoch=epoch + 1,
            fingerprint=fingerprint,
            model=model,
            optimizer=opt,
            generators={RNG: gen},
            extra={"history": history},
        )
        if bar is not None:
            bar.clear()
        log(
            f"{name} epoch {epoch + 1}/{cfg.epochs}: "
            + ", ".join(f"{k}={v:.3f}" for k, v in record.items() if k != "epoch")
        )
        if bar is not None:
            bar.refresh()
    if bar is not None:
        bar.close()
    return FitResult(
        model=model.cpu().eval(),
        history=history,
        resumed_from=start,
        seconds=time.perf_counter() - t0,
    )


def fit_normalizer(
    model: PlausibilityModel, f: AgentFeatures, n_bins: int, fitted_on: str
) -> PiecewiseNormalizer:
    """The model's reward normaliser, fitted on its scores of ``f`` (un-augmented train data)."""
    return PiecewiseNormalizer.fit(score_all(model, f), n_bins=n_bins, fitted_on=fitted_on)
