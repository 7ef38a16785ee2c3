"""Motion-forecasting pretraining of the VectorNet encoder (``marl-edit pretrain forecast``): the
model, its resumable training on windows, its held-out minADE_K / minFDE_K next to constant
velocity.

``cfg`` below is the ``pretrain forecast`` config, read by field: ``seed``, ``device``,
``eval_batch_size``, ``encoder`` (:class:`~marl_edit.models.vectornet.VectorNetConfig`),
``forecast`` (:class:`~marl_edit.models.forecast.ForecastConfig`) and the
:class:`~marl_edit.training.epochs.EpochSchedule` fields.

    model, history, seconds = train(cfg, EpochRun(NAME, windows, out, fp, log=print))
    metrics = evaluate(model, heldout, cfg)
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from marl_edit.models.forecast import Forecaster, future_targets, min_ade_fde
from marl_edit.models.polylines import history_view
from marl_edit.scenario import Scenario
from marl_edit.training.epochs import EpochRun, fit_epochs
from marl_edit.training.windows import crop, observation, to_device

NAME = "forecast"
"""The checkpoint's name (``checkpoint-forecast.pt``)."""


def encoder_view(obs: Mapping[str, torch.Tensor], cfg) -> dict[str, torch.Tensor]:
    """``obs`` without the agent steps the encoder ignores (:func:`~marl_edit.models.polylines.
    history_view` of ``cfg.encoder.polylines``): this only saves time. Targets come from ``obs``."""
    return history_view(obs, cfg.encoder.polylines)


def build_model(cfg) -> Forecaster:
    """A fresh model; init draws use ``torch.manual_seed(seed)`` in a forked RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        return Forecaster(cfg.encoder, cfg.forecast)


@torch.no_grad()
def evaluate(model: Forecaster, windows: Scenario, cfg) -> dict:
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


def train(cfg, run: EpochRun) -> tuple[Forecaster, list[dict], float]:
    """Train (or resume from ``run.out/checkpoint-forecast.pt``) to ``cfg.epochs`` on
    ``run.windows`` (:func:`~marl_edit.training.epochs.fit_epochs`); returns (model, history,
    seconds this run)."""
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

    history, seconds = fit_epochs(cfg, run, model=model, opt=opt, gen=gen, batch_loss=batch_loss)
    return model, history, seconds
