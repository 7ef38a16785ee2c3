"""The epoch loop of the window-trained models (``marl-edit pretrain forecast``,
``pretrain planner-il``): a cosine learning rate, seeded batch order, Adam with gradient
clipping, a resumable checkpoint after every epoch.

    run = EpochRun("forecast", windows=train, out=out, fingerprint=fp, log=print)
    history, seconds = fit_epochs(cfg, run, model=model, opt=opt, gen=gen, batch_loss=loss_of)
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import torch

from marl_edit import checkpoint
from marl_edit.scenario import Scenario


class EpochSchedule(Protocol):
    """The fields of a job config :func:`fit_epochs` reads."""

    epochs: int
    """Epochs to train (a resumed run continues to this many)."""
    batch_size: int
    """Windows per Adam step."""
    lr: float
    """Learning rate at epoch 0 of the cosine schedule."""
    lr_min: float
    """Learning rate at its end."""
    lr_schedule_epochs: int
    """Its length in epochs (0 = a constant ``lr``)."""
    grad_clip: float
    """Max gradient norm (0 = no clipping)."""


@dataclasses.dataclass(frozen=True)
class EpochRun:
    """One resumable run of :func:`fit_epochs`: what it trains on, where its checkpoint is."""

    name: str
    """The checkpoint's name: ``out/checkpoint-<name>.pt``."""
    windows: Scenario
    """The training windows."""
    out: Path
    """The output folder."""
    fingerprint: dict
    """The config fields a checkpoint must share to be resumed (``checkpoint.fingerprint``)."""
    log: Callable[[str], None] = print
    """Gets a line per epoch (and one when resuming)."""


def cosine_lr(cfg: EpochSchedule, epoch: int) -> float:
    """Cosine schedule: lr_min + (lr - lr_min) (1 + cos(pi min(e, E) / E)) / 2 at epoch e,
    E = ``lr_schedule_epochs`` (constant ``lr`` if E = 0)."""
    E = cfg.lr_schedule_epochs
    if E == 0:
        return cfg.lr
    return cfg.lr_min + (cfg.lr - cfg.lr_min) * 0.5 * (1 + math.cos(math.pi * min(epoch, E) / E))


def fit_epochs(
    cfg: EpochSchedule,
    run: EpochRun,
    *,
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    batch_loss: Callable[[Scenario], tuple[torch.Tensor, dict[str, float]] | None],
) -> tuple[list[dict], float]:
    """Train ``model`` to ``cfg.epochs`` epochs over ``run.windows``, resuming from
    ``run.out/checkpoint-<run.name>.pt`` when it is there; returns (history, seconds this run).

    Each epoch: every param group's lr = :func:`cosine_lr` x its ``"scale"`` (default 1); the
    windows in an order drawn from ``gen``, ``cfg.batch_size`` at a time;
    ``batch_loss(part) -> (loss, {part: float})`` or None to skip a batch without targets; Adam
    with ``cfg.grad_clip``; then a checkpoint (the model, the optimizer, ``gen``, the history)."""
    name, windows, fingerprint, log = run.name, run.windows, run.fingerprint, run.log
    ck_path = run.out / f"checkpoint-{name}.pt"
    start, history = 0, []
    if ck_path.is_file():
        ck = checkpoint.load(ck_path, name=name, fingerprint=fingerprint)
        ck.restore(model, opt, {"batches": gen})
        start, history = ck.epoch, list(ck.extra.get("history", []))
        log(f"{name}: resumed from {ck_path} at epoch {start}")
    t0 = time.perf_counter()
    W = windows.batch_size
    model.train()
    for epoch in range(start, cfg.epochs):
        for g in opt.param_groups:
            g["lr"] = cosine_lr(cfg, epoch) * g.get("scale", 1.0)
        order = torch.randperm(W, generator=gen)
        tot: dict[str, float] = {"loss": 0.0}
        steps = 0
        te = time.perf_counter()
        for lo in range(0, W, cfg.batch_size):
            out_loss = batch_loss(windows.index(order[lo : lo + cfg.batch_size]))
            if out_loss is None:
                continue
            loss, parts = out_loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            tot["loss"] += float(loss.detach())
            for k, v in parts.items():
                tot[k] = tot.get(k, 0.0) + v
            steps += 1
        row = {"epoch": epoch + 1, **{k: round(v / max(steps, 1), 5) for k, v in tot.items()}}
        row["seconds"] = round(time.perf_counter() - te, 2)
        history.append(row)
        checkpoint.save(
            ck_path,
            name=name,
            epoch=epoch + 1,
            fingerprint=fingerprint,
            model=model,
            optimizer=opt,
            generators={"batches": gen},
            extra={"history": history},
        )
        extra = ", ".join(f"{k} {row[k]:.4f}" for k in tot if k != "loss")
        log(
            f"{name}: epoch {epoch + 1}/{cfg.epochs} loss {row['loss']:.4f}"
            + (f" ({extra})" if extra else "")
            + f" {row['seconds']:.1f} s"
        )
    return history, time.perf_counter() - t0
