"""Behaviour cloning of the AV's future (the ``il`` planner, ``marl-edit pretrain planner-il``):
the augmented samples, the waypoint loss, the model, its resumable training and its held-out
ADE / FDE next to constant velocity. The method (loss, augmentation) is in the job's docstring
(:mod:`marl_edit.jobs.pretrain_planner_il`).

``cfg`` below is the ``pretrain planner-il`` config, read by field: ``planner``
(:class:`~marl_edit.planners.imitation.ILConfig`), the augmentation's ``history_dropout``,
``perturb_prob``, ``max_lateral``, ``max_yaw``, ``recover_steps``, and ``min_future``,
``encoder_path``, ``encoder_lr_scale``, ``huber_delta``, ``seed``, ``device``,
``eval_batch_size`` and the :class:`~marl_edit.training.epochs.EpochSchedule` fields.

    model, history, seconds = train(cfg, EpochRun(NAME, windows, out, fp, log=print))
    metrics = evaluate(model, heldout, cfg)
"""

from __future__ import annotations

from pathlib import Path

import torch

from marl_edit.geometry import to_local
from marl_edit.metrics import ade, fde
from marl_edit.models.forecast import constant_velocity, load_encoder
from marl_edit.models.vectornet import SHIPPED_ENCODER
from marl_edit.planners import imitation as IL
from marl_edit.scenario import Scenario
from marl_edit.training.epochs import EpochRun, fit_epochs
from marl_edit.training.windows import crop, to_device

NAME = "planner-il"
"""The checkpoint's name (``checkpoint-planner-il.pt``)."""


# ----------------------------------------------------------------------------- samples
def smoothstep(u: torch.Tensor) -> torch.Tensor:
    """s(u) = 3u^2 - 2u^3 on u clipped to [0, 1]: 0 -> 1 with zero slope at both ends."""
    u = u.clamp(0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def samples(
    sc: Scenario,
    cfg,
    gen: torch.Generator | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """(encoder input, target waypoints [B, H, 2] in the (perturbed) AV frame, valid [B, H]);
    ``gen`` None = no augmentation (evaluation). Rows that are no sample have valid all False.

    Augmented, the AV's pose now moves by d across its heading and turns by dpsi, its past
    rigidly with it, and the target is the logged future with the offset fading out:
    y_h = p_h + (1 - s((h + 1) / R)) d n (s: :func:`smoothstep`, R = ``recover_steps``)."""
    pc = cfg.planner
    H = pc.horizon
    state, hvalid = IL.logged_history(sc, pc.history)  # [B, N, Th, 4], [B, N, Th]
    B, _, Th, _ = state.shape
    t_now = int(sc.t_now)
    fut_local, fvalid, now_ok = IL.av_future(sc, H)
    if gen is not None:
        # draws in a fixed order and shape, independent of the data's values
        u = torch.rand(B, 5, generator=gen, dtype=torch.float64).to(state.dtype)
        drop = u[:, 0] < cfg.history_dropout
        pert = (u[:, 1] < cfg.perturb_prob) & now_ok
        d = torch.where(pert, (2 * u[:, 2] - 1) * cfg.max_lateral, 0.0)  # [B] [m]
        dpsi = torch.where(pert, (2 * u[:, 3] - 1) * cfg.max_yaw, 0.0)  # [B] [rad]
        o, psi = state[:, 0, -1, :2], state[:, 0, -1, 2]  # pose now
        n = torch.stack([-torch.sin(psi), torch.cos(psi)], -1)  # unit normal (to the right)
        o2, psi2 = o + d[:, None] * n, psi + dpsi
        # the AV's past moves rigidly about its pose now: p' = o2 + R(dpsi) (p - o)
        c, s = torch.cos(dpsi)[:, None], torch.sin(dpsi)[:, None]
        rel = state[:, 0, :, :2] - o[:, None]
        moved = torch.stack(
            [c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]], -1
        )
        av = torch.cat(
            [
                o2[:, None] + moved,
                (state[:, 0, :, 2] + dpsi[:, None])[..., None],
                state[:, 0, :, 3:],
            ],
            -1,
        )
        av = torch.where(hvalid[:, 0, :, None], av, 0.0)
        state = torch.cat([av[:, None], state[:, 1:]], 1)
        past = torch.arange(Th, device=state.device) < Th - 1
        hvalid = hvalid.clone()
        hvalid[:, 0] = hvalid[:, 0] & ~(drop[:, None] & past)
        # target: the logged future with the offset fading out, in the perturbed frame
        T = sc.agent_xy.shape[2]
        idx = torch.arange(t_now + 1, t_now + 1 + H, device=state.device).clamp(max=T - 1)
        fut = sc.agent_xy[:, 0, idx].to(state.dtype)
        fade = 1.0 - smoothstep(torch.arange(1, H + 1, dtype=state.dtype) / cfg.recover_steps)
        fut = fut + fade[None, :, None] * (d[:, None, None] * n[:, None])
        target = to_local(fut, o2[:, None], psi2[:, None])
        target = torch.where(fvalid[..., None], target, 0.0)
    else:
        target = fut_local
    ok = now_ok & (fvalid.sum(-1) >= cfg.min_future)
    obs = IL.scene_obs(sc, state[..., :2], state[..., 2], state[..., 3], hvalid)
    return obs, target, fvalid & ok[:, None]


def waypoint_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, delta: float):
    """Masked Huber loss of the waypoints, L = sum_h m_h huber(w_h - y_h) / sum_h m_h, averaged
    over the rows with a valid step (m: ``valid``, w: ``pred``, y: ``target``)."""
    hub = torch.nn.functional.huber_loss(pred, target, reduction="none", delta=delta).sum(-1)
    m = valid.to(hub.dtype)
    rows = m.sum(-1) > 0
    per = (hub * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    return per[rows].mean() if bool(rows.any()) else pred.sum() * 0.0


def build_model(cfg) -> IL.ILModel:
    """A fresh model: the pretrained encoder, a head drawn under ``manual_seed(seed)``."""
    if cfg.encoder_path == "none":
        enc = None
        from marl_edit.models.vectornet import VectorNetConfig

        enc_cfg = VectorNetConfig()
    else:
        enc = load_encoder(Path(cfg.encoder_path) if cfg.encoder_path else SHIPPED_ENCODER)
        enc_cfg = enc.cfg
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = IL.ILModel(enc_cfg, cfg.planner)
    if enc is not None:
        model.encoder.load_state_dict(enc.state_dict())
    return model


@torch.no_grad()
def evaluate(model: IL.ILModel, windows: Scenario, cfg) -> dict:
    """ADE / FDE of the IL waypoints and of constant velocity vs the logged AV future (means
    over samples, metres)."""
    device = torch.device(cfg.device)
    model.eval()
    sums = torch.zeros(4, dtype=torch.float64)
    n = 0
    H = cfg.planner.horizon
    for lo in range(0, windows.batch_size, cfg.eval_batch_size):
        part = windows.index(torch.arange(lo, min(lo + cfg.eval_batch_size, windows.batch_size)))
        obs, target, valid = samples(part, cfg)
        sel = valid.any(-1)
        if not bool(sel.any()):
            continue
        obs = to_device(crop(obs), device)
        pred = model(obs).cpu().to(target.dtype)
        cv = constant_velocity(IL.window_obs(part, max(cfg.planner.history, 2)), H, cfg.planner.dt)[
            :, 0
        ]
        a, _ = ade(pred[sel], target[sel], valid[sel])
        f, _ = fde(pred[sel], target[sel], valid[sel])
        ca, _ = ade(cv[sel].to(target.dtype), target[sel], valid[sel])
        cf, _ = fde(cv[sel].to(target.dtype), target[sel], valid[sel])
        sums += torch.stack([a.sum(), f.sum(), ca.sum(), cf.sum()]).double()
        n += int(sel.sum())
    model.train()
    m = (sums / max(n, 1)).tolist()
    return {
        "targets": n,
        "ADE": round(m[0], 4),
        "FDE": round(m[1], 4),
        "cv_ADE": round(m[2], 4),
        "cv_FDE": round(m[3], 4),
        "horizon_s": round(H * cfg.planner.dt, 2),
    }


def train(cfg, run: EpochRun) -> tuple[IL.ILModel, list[dict], float]:
    """Train (or resume from ``run.out/checkpoint-planner-il.pt``) to ``cfg.epochs`` on
    ``run.windows`` (:func:`~marl_edit.training.epochs.fit_epochs`); returns (model, history,
    seconds this run)."""
    device = torch.device(cfg.device)
    model = build_model(cfg).to(device)
    groups = [{"params": list(model.head.parameters()), "scale": 1.0}]
    if cfg.encoder_lr_scale > 0:
        groups.append({"params": list(model.encoder.parameters()), "scale": cfg.encoder_lr_scale})
    else:
        model.encoder.requires_grad_(False)
    opt = torch.optim.Adam(groups, lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed + 1)

    def batch_loss(part):
        obs, target, valid = samples(part, cfg, gen)
        if not bool(valid.any()):
            return None
        obs = to_device(crop(obs), device)
        pred = model(obs)
        return waypoint_loss(
            pred, target.to(device, pred.dtype), valid.to(device), cfg.huber_delta
        ), {}

    history, seconds = fit_epochs(cfg, run, model=model, opt=opt, gen=gen, batch_loss=batch_loss)
    return model, history, seconds
