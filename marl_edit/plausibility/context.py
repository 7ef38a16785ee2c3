"""Scene-context encoder shared by the plausibility models: VectorNet-style polylines + attention.

Each other agent's history and each resampled lane is one polyline. A polyline subgraph (a point
MLP, then a max-pool over the polyline's valid points, as in VectorNet) turns it into one token.
The target agent's own history is embedded by an MLP over its flattened steps (plus its box size)
into the query ``h``. One multi-head attention layer lets ``h`` read the context tokens (plus a
learned always-valid "nothing here" token, so an empty scene never attends over an empty set):

    c = MLP([h, MHA(h, tokens, tokens)])

and ``c`` (``dim`` wide) is the context vector the models condition on.
"""

from __future__ import annotations

import torch
from torch import nn

from marl_edit.plausibility.features import AGENT_DIM, HIST_DIM, LANE_DIM, AgentFeatures


def mlp(sizes: list[int], last_act: bool = False) -> nn.Sequential:
    """Linear layers with ReLU between them (and after the last if ``last_act``)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def masked_max(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Max over axis -2 of the valid rows; 0 where a polyline has no valid point.

    x [..., P, D], valid [..., P] -> ([..., D], any-valid [...]).
    """
    neg = torch.finfo(x.dtype).min
    m = torch.where(valid[..., None], x, torch.full_like(x, neg)).amax(-2)
    ok = valid.any(-1)
    return m * ok[..., None], ok


class PolylineEncoder(nn.Module):
    """Point MLP + max-pool: [..., P, F] polylines -> [..., D] tokens."""

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.point = mlp([in_dim, dim, dim], last_act=True)
        self.out = nn.Linear(2 * dim, dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.point(x)
        g, ok = masked_max(h, valid)
        # one VectorNet-style "concat the pooled feature back" step, then pool again
        h2 = torch.cat([h, g[..., None, :].expand_as(h)], -1)
        tok, _ = masked_max(self.out(h2), valid)
        return tok, ok


class ContextEncoder(nn.Module):
    """Target history + other agents + lanes -> context vector ``c`` [B, dim]."""

    def __init__(self, history_steps: int, dim: int = 64, heads: int = 4):
        super().__init__()
        th = history_steps + 1
        self.dim = dim
        self.target = mlp([th * HIST_DIM + 2, 2 * dim, dim])
        self.agents = PolylineEncoder(AGENT_DIM, dim)
        self.lanes = PolylineEncoder(LANE_DIM, dim)
        self.kind = nn.Parameter(torch.zeros(3, dim))  # token-type embeddings: null, agent, lane
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.out = mlp([2 * dim, dim, dim])

    def forward(self, f: AgentFeatures) -> torch.Tensor:
        B = f.batch_size
        h = self.target(torch.cat([f.hist.reshape(B, -1), f.size], -1))  # [B, D]
        a_tok, a_ok = self.agents(f.agents, f.agents_valid)  # [B, Ka, D]
        l_tok, l_ok = self.lanes(f.lanes, f.lanes_valid)  # [B, Kl, D]
        null = self.kind[0].expand(B, 1, -1)
        tokens = torch.cat([null, a_tok + self.kind[1], l_tok + self.kind[2]], 1)
        ok = torch.cat([a_ok.new_ones(B, 1), a_ok, l_ok], 1)
        ctx, _ = self.attn(h[:, None], tokens, tokens, key_padding_mask=~ok, need_weights=False)
        return self.out(torch.cat([h, ctx[:, 0]], -1))
