"""Autoregressive model of an agent's future displacements: a GRU with Gaussian steps.

    c    = ContextEncoder(history, other agents, lanes)       (a narrower one than the CVAE's)
    h_0  = tanh(W c)
    h_t  = GRU(h_{t-1}, [d_{t-1}, valid_{t-1}, x_{t-1} / 20 m, t / H])
    p(d_t | d_<t, c) = N(d_{t-1} + mu(h_t, c), sigma(h_t, c)),   sigma = min_std + exp(.)

with d_0 the last history displacement (x_now - x_{now-1}) and x_{t-1} the previous position in
the agent frame (x_0 = 0). The mean is a residual on "keep the previous displacement" (constant
velocity), so the network learns accelerations and turns; the position input lets it notice a
sustained departure from what the history implies (driving backwards, running far ahead), which
the displacement alone shows only at its first step.
Invalid previous steps enter as zeros with their valid flag 0; invalid targets are masked.

**Score** = negative log-likelihood of the observed future [nats],

    score = - sum_t log p(d_t | d_<t, c)        (valid steps only)

computed in one teacher-forced GRU pass (no loop over steps or samples). Trained on the same NLL.

**Sampling** is ancestral: each step draws d_t = mu + tau sigma eps (eps from the generator,
tau = ``temperature``, default 1) and feeds it back; this one loops over the H steps (batched).
``z`` (optional) gives the noise directly: [B, H, 2] standard normals.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from marl_edit.plausibility.base import ModelKind, PlausibilityModel, gaussian_nll
from marl_edit.plausibility.context import ContextEncoder, mlp
from marl_edit.plausibility.features import POS_SCALE, AgentFeatures, FeatureConfig

LOGSTD_RANGE = (-6.0, 3.0)


@dataclasses.dataclass(frozen=True)
class ARConfig:
    """Sizes of the autoregressive model."""

    features: FeatureConfig = FeatureConfig()
    dim: int = 48
    """Width of the context encoder."""
    heads: int = 4
    hidden: int = 64
    """GRU state size."""
    min_std: float = 0.02
    """Floor of the per-step displacement std [m]."""
    temperature: float = 1.0
    """Noise scale tau used by ``sample``."""

    def __post_init__(self):
        if self.dim < 1 or self.heads < 1 or self.dim % self.heads:
            raise ValueError(
                f"dim must be a positive multiple of heads, got {self.dim}, {self.heads}"
            )
        if self.hidden < 1 or not self.min_std > 0 or self.temperature < 0:
            raise ValueError("hidden >= 1, min_std > 0 and temperature >= 0 required")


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
        self.head = mlp([W, W, 4])

    def _inputs(
        self, prev: torch.Tensor, prev_ok: torch.Tensor, pos: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor:
        """prev displacement [B, S, 2], its validity [B, S], previous position [B, S, 2] [m],
        step index [S] -> GRU inputs [B, S, 6]."""
        ok = prev_ok[..., None].to(prev.dtype)
        tt = (t.to(prev.dtype) / self.horizon)[None, :, None].expand(prev.shape[0], -1, 1)
        return torch.cat([prev * ok, ok, pos * ok / POS_SCALE, tt], -1)

    def _head(self, out: torch.Tensor, c: torch.Tensor, prev: torch.Tensor):
        """GRU outputs [B, S, W] (or [B, W]) + context -> mean, std of d_t [m]."""
        cc = self.head_c(c)
        cc = cc[:, None] if out.dim() == 3 else cc
        p = self.head(torch.relu(self.head_h(out) + cc))
        mean = prev + p[..., :2]
        std = self.config.min_std + torch.exp(p[..., 2:].clamp(*LOGSTD_RANGE))
        return mean, std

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

    def score_features(self, f: AgentFeatures) -> torch.Tensor:
        mean, std = self._teacher_forced(f)
        return gaussian_nll(f.disp, mean, std, f.disp_valid)

    def sample_features(self, f, z=None, generator=None) -> torch.Tensor:
        B, H = f.batch_size, self.horizon
        c = self.encoder(f)
        if z is None:
            z = torch.randn((B, H, 2), generator=generator, dtype=c.dtype, device=c.device)
        elif z.shape != (B, H, 2):
            raise ValueError(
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
            prev = mean + self.config.temperature * std * z[:, t].to(c.dtype)
            pos = pos + prev
            out.append(prev)
        return torch.stack(out, 1)

    def loss(self, f: AgentFeatures, generator: torch.Generator, progress: float) -> dict:
        nll = self.score_features(f).mean()
        return {"loss": nll / self.horizon, "nll": float(nll.detach())}
