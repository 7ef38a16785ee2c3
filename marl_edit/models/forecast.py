"""Multi-modal trajectory forecasting on VectorNet agent embeddings (the encoder's pretraining).

For every agent slot the head predicts K modes of H future positions in that agent's own frame
at t_now (its position and heading at now; ``geometry.to_local``) and K mode logits (MTP /
VectorNet practice). With ``residual`` the modes are offsets from the constant-velocity
extrapolation, so an untrained head already predicts constant velocity.

Targets (:func:`future_targets`): agents valid at t_now with at least ``min_future`` of the H
future steps valid; only valid steps enter the loss and the metrics.

Loss (winner takes all)::

    ADE_k = sum_t m_t ||y_kt - y_t|| / sum_t m_t          per mode k
    k*    = argmin_k ADE_k                                 (no gradient through the choice)
    L     = sum_t m_t huber(y_k*t - y_t) / sum_t m_t  +  w_cls * CE(logits, k*)

Metrics: minADE_K = min_k ADE_k, minFDE_K = min_k ||y_kT' - y_T'|| at the last valid future
step T'. The constant-velocity baseline (:func:`constant_velocity`) is the K = 1 case.

The encoder file (:func:`save_encoder` / :func:`load_encoder`) is plain data for
``torch.load(weights_only=True)``::

    {"format": "marl_edit.vectornet_encoder", "version": 1,
     "config": to_dict(VectorNetConfig), "state_dict": {name: tensor}, "meta": {...}}
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from marl_edit.config import ConfigError, build, to_dict
from marl_edit.config.fields import check_int, check_number
from marl_edit.errors import MarlEditError
from marl_edit.files import (
    FileFormatError,
    atomic_torch_save,
    check_header,
    check_state_dict,
    load_torch,
)
from marl_edit.geometry import rotate, to_local
from marl_edit.models.vectornet import VectorNet, VectorNetConfig

ENCODER_FORMAT = "marl_edit.vectornet_encoder"
ENCODER_VERSION = 1


class ModelFileError(MarlEditError):
    """A model file is missing, unreadable or malformed; names the file and field."""


@dataclasses.dataclass(frozen=True)
class ForecastConfig:
    """The forecasting head and its loss."""

    modes: int = 6
    """K: trajectory modes per agent."""
    horizon: int = 50
    """H: future steps predicted (at dt = 0.1 s: 5 s)."""
    hidden: int = 128
    """Hidden width of the head's MLP."""
    min_future: int = 25
    """A target needs at least this many valid future steps (default: half the horizon)."""
    w_cls: float = 1.0
    """Weight of the mode cross-entropy."""
    huber_delta: float = 1.0
    """Huber transition of the regression loss [m]."""
    residual: bool = True
    """Modes are offsets from the constant-velocity extrapolation."""
    dt: float = 0.1
    """Step length [s] (the constant-velocity baseline)."""

    def __post_init__(self):
        check_int("ForecastConfig.modes", self.modes, 1)
        check_int("ForecastConfig.horizon", self.horizon, 1)
        check_int("ForecastConfig.hidden", self.hidden, 1)
        check_int("ForecastConfig.min_future", self.min_future, 1)
        if self.min_future > self.horizon:
            raise ConfigError(
                f"ForecastConfig.min_future ({self.min_future}) must be <= horizon ({self.horizon})"
            )
        check_number("ForecastConfig.w_cls", self.w_cls, low=0.0, strict=False)
        check_number("ForecastConfig.huber_delta", self.huber_delta, low=0.0)
        check_number("ForecastConfig.dt", self.dt, low=0.0)


@dataclasses.dataclass(frozen=True)
class Targets:
    """Future of every agent slot in its own frame at t_now.

    ``xy`` [B, N, H, 2] [m], ``valid`` [B, N, H], ``target`` [B, N] (slots that count),
    ``cv`` [B, N, H, 2] the constant-velocity extrapolation [m] (same frame)."""

    xy: torch.Tensor
    valid: torch.Tensor
    target: torch.Tensor
    cv: torch.Tensor


def _now_pose(obs: Mapping[str, torch.Tensor]):
    """Per slot at t_now: xy [B, N, 2], yaw [B, N], valid [B, N], and the steps t_now [B]."""
    xy, yaw, valid = obs["agent_xy"], obs["agent_yaw"], obs["agent_valid"].bool()
    B, N, T = valid.shape
    t = obs["t_now"].to(device=valid.device, dtype=torch.long).reshape(B).clamp(0, T - 1)
    idx = t[:, None, None].expand(B, N, 1)
    pick = lambda a: torch.gather(a, 2, idx).squeeze(2)  # noqa: E731
    pxy = torch.gather(xy, 2, idx[..., None].expand(B, N, 1, 2)).squeeze(2)
    return pxy, pick(yaw), pick(valid), t


def constant_velocity(obs: Mapping[str, torch.Tensor], horizon: int, dt: float = 0.1):
    """Constant-velocity extrapolation of every slot, in its frame at t_now: [B, N, H, 2] [m].

    Velocity = (xy[t_now] - xy[t_now - 1]) / dt where both steps are valid, else
    speed[t_now] along the heading; y_h = v (h + 1) dt for h = 0..H-1 (rotated to the frame).
    """
    xy, valid = obs["agent_xy"], obs["agent_valid"].bool()
    B, N, T = valid.shape
    now_xy, now_yaw, now_ok, t = _now_pose(obs)
    tp = (t - 1).clamp(min=0)[:, None, None].expand(B, N, 1)
    prev_xy = torch.gather(xy, 2, tp[..., None].expand(B, N, 1, 2)).squeeze(2)
    prev_ok = torch.gather(valid, 2, tp).squeeze(2) & (t > 0)[:, None] & now_ok
    c, s = torch.cos(now_yaw), torch.sin(now_yaw)
    v_diff = rotate((now_xy - prev_xy) / dt, c, s)
    speed = torch.gather(obs["agent_speed"], 2, t[:, None, None].expand(B, N, 1)).squeeze(2)
    v_head = torch.stack([speed, torch.zeros_like(speed)], -1)
    v = torch.where(prev_ok[..., None], v_diff, v_head.to(v_diff.dtype))
    steps = torch.arange(1, horizon + 1, device=xy.device, dtype=v.dtype) * dt
    return v[:, :, None, :] * steps[:, None]


def future_targets(obs: Mapping[str, torch.Tensor], cfg: ForecastConfig) -> Targets:
    """The H steps after t_now of every slot, in its frame at t_now (module docstring)."""
    xy, valid = obs["agent_xy"], obs["agent_valid"].bool()
    B, N, T = valid.shape
    now_xy, now_yaw, now_ok, t = _now_pose(obs)
    steps = t[:, None] + torch.arange(1, cfg.horizon + 1, device=xy.device)  # [B, H]
    inside = steps < T
    idx = steps.clamp(max=T - 1)[:, None, :].expand(B, N, cfg.horizon)
    fxy = torch.gather(xy, 2, idx[..., None].expand(B, N, cfg.horizon, 2))
    fvalid = torch.gather(valid, 2, idx) & inside[:, None] & now_ok[..., None]
    local = to_local(fxy, now_xy[:, :, None], now_yaw[:, :, None])
    local = torch.where(fvalid[..., None], local, 0.0)
    target = now_ok & (fvalid.sum(-1) >= cfg.min_future)
    cv = constant_velocity(obs, cfg.horizon, cfg.dt)
    return Targets(local, fvalid & target[..., None], target, cv)


def displacement(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor):
    """(ADE, FDE) of every mode: pred [..., K, H, 2], gt [..., H, 2], valid [..., H] ->
    two [..., K] tensors; FDE at the last valid step; 0 where no step is valid."""
    err = (pred - gt[..., None, :, :]).norm(dim=-1)  # [..., K, H]
    m = valid[..., None, :].to(err.dtype)
    n = m.sum(-1).clamp(min=1.0)
    ade = (err * m).sum(-1) / n
    H = valid.shape[-1]
    pos = torch.arange(H, device=valid.device).expand_as(valid)
    last = torch.where(valid, pos, -1).amax(-1).clamp(min=0)  # [...]
    idx = last[..., None, None].expand(*err.shape[:-1], 1)
    fde = torch.gather(err, -1, idx).squeeze(-1) * (m.sum(-1) > 0)
    return ade, fde


def min_ade_fde(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor):
    """(minADE_K, minFDE_K) per sample: [...] each (module docstring; min over modes of each)."""
    ade, fde = displacement(pred, gt, valid)
    return ade.amin(-1), fde.amin(-1)


def wta_loss(
    pred: torch.Tensor,
    logits: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    w_cls: float = 1.0,
    delta: float = 1.0,
) -> tuple[torch.Tensor, dict]:
    """Winner-takes-all loss averaged over samples (module docstring).

    pred [S, K, H, 2], logits [S, K], gt [S, H, 2], valid [S, H] (every sample a target).
    Returns (loss, {"reg": ..., "cls": ...}) with detached parts; S = 0 gives a zero loss."""
    if pred.shape[0] == 0:
        zero = pred.sum() * 0.0 + logits.sum() * 0.0
        return zero, {"reg": 0.0, "cls": 0.0}
    with torch.no_grad():
        ade, _ = displacement(pred, gt, valid)
        best = ade.argmin(-1)
    rows = torch.arange(pred.shape[0], device=pred.device)
    chosen = pred[rows, best]  # [S, H, 2]
    hub = nn.functional.huber_loss(chosen, gt, reduction="none", delta=delta).sum(-1)
    m = valid.to(hub.dtype)
    reg = ((hub * m).sum(-1) / m.sum(-1).clamp(min=1.0)).mean()
    cls = nn.functional.cross_entropy(logits, best)
    loss = reg + w_cls * cls
    return loss, {"reg": float(reg.detach()), "cls": float(cls.detach())}


class TrajectoryHead(nn.Module):
    """Agent embedding [..., D] -> (modes [..., K, H, 2] [m], logits [..., K])."""

    def __init__(self, d_in: int, cfg: ForecastConfig):
        super().__init__()
        self.cfg = cfg
        K, H = cfg.modes, cfg.horizon
        self.mlp = nn.Sequential(
            nn.Linear(d_in, cfg.hidden),
            nn.LayerNorm(cfg.hidden),
            nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.ReLU(),
            nn.Linear(cfg.hidden, K * (H * 2 + 1)),
        )

    def forward(self, emb: torch.Tensor):
        K, H = self.cfg.modes, self.cfg.horizon
        out = self.mlp(emb)
        modes = out[..., : K * H * 2].reshape(*emb.shape[:-1], K, H, 2)
        return modes, out[..., K * H * 2 :]


class Forecaster(nn.Module):
    """VectorNet encoder + :class:`TrajectoryHead`."""

    def __init__(self, encoder_cfg: VectorNetConfig, cfg: ForecastConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = VectorNet(encoder_cfg)
        self.head = TrajectoryHead(encoder_cfg.hidden, cfg)

    def forward(self, obs: Mapping[str, torch.Tensor], cv: torch.Tensor | None = None):
        """(modes [B, N, K, H, 2] [m] in each agent's frame at now, logits [B, N, K])."""
        enc = self.encoder(obs)
        modes, logits = self.head(enc.agents)
        if self.cfg.residual:
            if cv is None:
                cv = constant_velocity(obs, self.cfg.horizon, self.cfg.dt)
            modes = modes + cv[:, :, None].to(modes.dtype)
        return modes, logits

    def loss(self, obs: Mapping[str, torch.Tensor], targets: Targets | None = None):
        """WTA loss over the target slots of ``obs`` (``targets`` computed if None)."""
        tg = targets if targets is not None else future_targets(obs, self.cfg)
        modes, logits = self(obs, tg.cv)
        sel = tg.target
        gt = tg.xy.to(modes.dtype)
        return wta_loss(
            modes[sel], logits[sel], gt[sel], tg.valid[sel], self.cfg.w_cls, self.cfg.huber_delta
        )


# ----------------------------------------------------------------------------- encoder files
def save_encoder(encoder: VectorNet, path: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write the encoder's config and weights (module docstring) atomically."""
    return atomic_torch_save(
        {
            "format": ENCODER_FORMAT,
            "version": ENCODER_VERSION,
            "config": to_dict(encoder.cfg),
            "state_dict": {k: v.detach().cpu() for k, v in encoder.state_dict().items()},
            "meta": dict(meta or {}),
        },
        path,
    )


def load_encoder(path: str | os.PathLike, device: str | torch.device = "cpu") -> VectorNet:
    """A :class:`VectorNet` from a file written by :func:`save_encoder` (weights_only load)."""
    path = Path(path)
    try:
        data = load_torch(path, "VectorNet encoder")
        check_header(data, ENCODER_FORMAT, ENCODER_VERSION, path)
    except FileFormatError as e:
        raise ModelFileError(str(e)) from None
    for key in ("config", "state_dict"):
        if not isinstance(data.get(key), dict):
            raise ModelFileError(f"{path}: field '{key}' is missing or not a mapping")
    try:
        cfg = build(VectorNetConfig, data["config"], "config")
        with torch.device("meta"):  # its shapes, without memory (a huge width allocates nothing)
            expected = VectorNet(cfg).state_dict()
    except (ConfigError, RuntimeError, ValueError) as e:
        raise ModelFileError(f"{path}: {' '.join(str(e).split())}") from None
    check_state_dict(data["state_dict"], expected, path, "state_dict", ModelFileError)
    enc = VectorNet(cfg)
    enc.load_state_dict(data["state_dict"])
    return enc.to(device)
