"""Autoregressive model of an agent's future displacements: a GRU with Gaussian steps.

    c    = ContextEncoder(history, other agents, lanes)       (a narrower one than the CVAE's)
    h_0  = tanh(W c)
    h_t  = GRU(h_{t-1}, [d_{t-1}, valid_{t-1}, x_{t-1} / 20 m, t / H])
    mu_t,x = softplus_s(d_{t-1},x + dmu_x(h_t, c)),   mu_t,y = d_{t-1},y + dmu_y(h_t, c)
    p(d_t | d_<t, c) = SplitN(d_t,x; mu_t,x, sigma_back, sigma_fwd) N(d_t,y; mu_t,y, sigma_y)

with softplus_s(u) = s log(1 + exp(u / s)), s = :data:`MEAN_SOFTNESS`, sigma_fwd, sigma_y =
min_std + exp(.) and sigma_back = min_std + (max_back_std - min_std) sigmoid(.) of head outputs.
The longitudinal displacement (along the agent's heading at t_now) has a *split normal*
(two-piece Gaussian): std sigma_back below the mean and sigma_fwd above it. Real vehicles do not
reverse, and a car stopped at t_now whose future is driven in reverse is otherwise about as
plausible as the real one (a symmetric Gaussian around d = 0, and a residual mean that follows
whatever the previous step did), so the mean is kept >= 0 and the backward std is capped: every
step that goes backwards pays at least (d_x / max_back_std)^2 / 2 nats, however unfamiliar the
network finds the input. The lateral displacement has a plain Gaussian.

with d_0 the last history displacement (x_now - x_{now-1}) and x_{t-1} the previous position in
the agent frame (x_0 = 0). The mean is a residual on "keep the previous displacement" (constant
velocity), so the network learns accelerations and turns; the position input lets it notice a
sustained departure from what the history implies (driving backwards, running far ahead), which
the displacement alone shows only at its first step.
Invalid previous steps enter as zeros with their valid flag 0; invalid targets are masked.

**Score** = negative log-likelihood of the observed future [nats],

    score = - sum_t log p(d_t | d_<t, c)        (valid steps only, see :func:`split_normal_nll`)

computed in one teacher-forced GRU pass (no loop over steps or samples). Trained on the same NLL.

**Sampling** is ancestral: each step draws d_t from the step distribution with its noise eps (from
the generator) scaled by tau = ``temperature`` (default 1): d_t,y = mu_y + tau sigma_y eps_y and
d_t,x = the split normal's inverse CDF at Phi(tau eps_x) (:func:`split_normal_quantile`), and feeds
it back; this one loops over the H steps (batched). ``z`` (optional) gives the noise directly:
[B, H, 2] standard normals.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from marl_edit.errors import InputError
from marl_edit.plausibility.base import LOG_2PI, ModelKind, PlausibilityModel
from marl_edit.plausibility.context import ContextEncoder, mlp
from marl_edit.plausibility.features import POS_SCALE, AgentFeatures, FeatureConfig

LOGSTD_RANGE = (-6.0, 3.0)
LOG_2 = math.log(2.0)
MEAN_SOFTNESS = 0.02
"""Scale of the softplus that keeps the longitudinal mean >= 0 [m per step]."""


def split_normal_nll(
    x: torch.Tensor, mean: torch.Tensor, std_lo: torch.Tensor, std_hi: torch.Tensor
) -> torch.Tensor:
    """Negative log-density of the split normal (two-piece Gaussian) [nats], elementwise:

        p(x) = 2 / (sqrt(2 pi) (s_lo + s_hi)) exp(-(x - mu)^2 / (2 s^2)),
        s = s_lo if x < mu else s_hi

    (continuous at mu; s_lo = s_hi is the Gaussian). All shapes broadcast.
    """
    z = (x - mean) / torch.where(x < mean, std_lo, std_hi)
    return 0.5 * z * z + torch.log(std_lo + std_hi) - LOG_2 + 0.5 * LOG_2PI


def split_normal_quantile(
    u: torch.Tensor, mean: torch.Tensor, std_lo: torch.Tensor, std_hi: torch.Tensor
) -> torch.Tensor:
    """Inverse CDF of the split normal at u in (0, 1), elementwise. With w = s_lo / (s_lo + s_hi)
    the mass below mu:

        x = mu + s_lo Phi^-1(u / (2 w))                   for u < w
        x = mu + s_hi Phi^-1(1/2 + (u - w) / (2 (1 - w)))  otherwise
    """
    w = std_lo / (std_lo + std_hi)
    lo = mean + std_lo * torch.special.ndtri((u / (2 * w)).clamp(max=0.5))
    hi = mean + std_hi * torch.special.ndtri((0.5 + (u - w) / (2 * (1 - w))).clamp(min=0.5))
    return torch.where(u < w, lo, hi)


def step_nll(d: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """-log p(d_t | ...) of one or more steps [nats]: split normal on x with std[..., 0] (back),
    std[..., 1] (forward), Gaussian on y with std[..., 2]. d, mean [..., 2], std [..., 3] -> [...]."""
    nx = split_normal_nll(d[..., 0], mean[..., 0], std[..., 0], std[..., 1])
    zy = (d[..., 1] - mean[..., 1]) / std[..., 2]
    return nx + 0.5 * zy * zy + torch.log(std[..., 2]) + 0.5 * LOG_2PI


@dataclasses.dataclass(frozen=True)
class ARConfig:
    """Sizes of the autoregressive model."""

    features: FeatureConfig = FeatureConfig()
    dim: int = 32
    """Width of the context encoder."""
    heads: int = 4
    hidden: int = 64
    """GRU state size."""
    min_std: float = 0.02
    """Floor of the per-step displacement std [m]."""
    temperature: float = 1.0
    """Noise scale tau used by ``sample``."""
    max_back_std: float = 0.3
    """Cap of sigma_back, the longitudinal std below the mean [m]: a future that drives backwards
    costs at least (|d_x| / max_back_std)^2 / 2 nats per step, whatever the network outputs."""

    def __post_init__(self):
        if self.dim < 1 or self.heads < 1 or self.dim % self.heads:
            raise ValueError(
                f"dim must be a positive multiple of heads, got {self.dim}, {self.heads}"
            )
        if self.hidden < 1 or not self.min_std > 0 or self.temperature < 0:
            raise ValueError("hidden >= 1, min_std > 0 and temperature >= 0 required")
        if not self.max_back_std > self.min_std:
            raise ValueError(
                f"max_back_std must exceed min_std, got {self.max_back_std}, {self.min_std}"
            )


class ARModel(PlausibilityModel):
    """See the module docstring."""

    kind = ModelKind.AR

    def __init__(self, config: ARConfig = ARConfig()):
        super().__init__(config)
        D, W = config.dim, config.hidden
        self.encoder = ContextEncoder(config.features.history_steps, D, config.heads)
        self.init = nn.Linear(D, W)
        self.gru = nn.GRU(6, W, batch_first=True)
        # head MLP on [h_t, c]; its first layer is split as W_h h_t + W_c c so that the context
        # part is computed once per sample, not once per step
        self.head_h = nn.Linear(W, W)
        self.head_c = nn.Linear(D, W, bias=False)
        self.head = mlp([W, W, 5])

    def _inputs(
        self, prev: torch.Tensor, prev_ok: torch.Tensor, pos: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor:
        """prev displacement [B, S, 2], its validity [B, S], previous position [B, S, 2] [m],
        step index [S] -> GRU inputs [B, S, 6]."""
        ok = prev_ok[..., None].to(prev.dtype)
        tt = (t.to(prev.dtype) / self.horizon)[None, :, None].expand(prev.shape[0], -1, 1)
        return torch.cat([prev * ok, ok, pos * ok / POS_SCALE, tt], -1)

    def _head(self, out: torch.Tensor, c: torch.Tensor, prev: torch.Tensor):
        """GRU outputs [B, S, W] (or [B, W]) + context -> mean [..., 2] and stds [..., 3]
        (x back, x forward, y) of d_t [m]."""
        cc = self.head_c(c)
        cc = cc[:, None] if out.dim() == 3 else cc
        p = self.head(torch.relu(self.head_h(out) + cc))
        cfg = self.config
        mean_x = nn.functional.softplus(prev[..., 0] + p[..., 0], beta=1.0 / MEAN_SOFTNESS)
        mean = torch.stack([mean_x, prev[..., 1] + p[..., 1]], -1)
        back = cfg.min_std + (cfg.max_back_std - cfg.min_std) * torch.sigmoid(p[..., 2:3])
        rest = cfg.min_std + torch.exp(p[..., 3:].clamp(*LOGSTD_RANGE))
        return mean, torch.cat([back, rest], -1)

    def _teacher_forced(self, f: AgentFeatures):
        c = self.encoder(f)
        last_ok = f.hist_valid[:, -1] & f.hist_valid[:, -2]
        prev = torch.cat([f.last_disp[:, None], f.disp[:, :-1]], 1)
        prev_ok = torch.cat([last_ok[:, None], f.disp_valid[:, :-1]], 1)
        pos = torch.cat([torch.zeros_like(f.future[:, :1]), f.future[:, :-1]], 1)
        t = torch.arange(self.horizon, device=c.device)
        h0 = torch.tanh(self.init(c))[None]
        out, _ = self.gru(self._inputs(prev, prev_ok, pos, t), h0)
        return self._head(out, c, prev * prev_ok[..., None])

    def z_shape(self, batch: int) -> tuple[int, ...]:
        """Standard normal noise per step: [B, H, 2]."""
        return (batch, self.horizon, 2)

    def score_features(self, f: AgentFeatures) -> torch.Tensor:
        mean, std = self._teacher_forced(f)
        return (step_nll(f.disp, mean, std) * f.disp_valid).sum(-1)

    def sample_features(self, f, z=None, generator=None) -> torch.Tensor:
        B, H = f.batch_size, self.horizon
        c = self.encoder(f)
        if z is None:
            z = torch.randn((B, H, 2), generator=generator, dtype=c.dtype, device=c.device)
        elif z.shape != (B, H, 2):
            raise InputError(
                f"z must have shape [{B}, {H}, 2] (noise per step), got {tuple(z.shape)}"
            )
        h = torch.tanh(self.init(c))[None]
        prev = f.last_disp
        pos = torch.zeros_like(prev)
        ok = torch.ones(B, 1, dtype=torch.bool, device=c.device)
        out = []
        for t in range(H):  # over steps only; the batch is one tensor
            tt = torch.full((1,), t, device=c.device)
            o, h = self.gru(self._inputs(prev[:, None], ok, pos[:, None], tt), h)
            mean, std = self._head(o[:, 0], c, prev)
            eps = self.config.temperature * z[:, t].to(c.dtype)
            u = torch.special.ndtr(eps[:, 0]).clamp(1e-7, 1 - 1e-7)
            dx = split_normal_quantile(u, mean[:, 0], std[:, 0], std[:, 1])
            prev = torch.stack([dx, mean[:, 1] + std[:, 2] * eps[:, 1]], -1)
            pos = pos + prev
            out.append(prev)
        return torch.stack(out, 1)

    def loss(self, f: AgentFeatures, generator: torch.Generator, progress: float) -> dict:
        nll = self.score_features(f).mean()
        return {"loss": nll / self.horizon, "nll": float(nll.detach())}
