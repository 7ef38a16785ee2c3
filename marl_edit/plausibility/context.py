"""Scene-context encoder shared by the plausibility models: VectorNet-style polylines + attention.

Each other agent's history and each resampled lane is one polyline. A polyline subgraph (a point
MLP, then a max-pool over the polyline's valid points, as in VectorNet's subgraphs, kept to one
layer for speed) turns it into one token.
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
    """Max over axis -2 of the valid rows of a *non-negative* x (ReLU outputs); 0 if none valid.

    Zeroing the invalid rows cannot raise the max of non-negative values, so one multiply does
    the masking. x [..., P, D] >= 0, valid [..., P] -> ([..., D], any-valid [...]).
    """
    return (x * valid[..., None].to(x.dtype)).amax(-2), valid.any(-1)


class PolylineEncoder(nn.Module):
    """VectorNet-style subgraph: point MLP, max-pool over the polyline, linear map.

    [..., P, F] polylines with valid [..., P] -> ([..., D] tokens, any-valid [...]).
    """

    def __init__(self, in_dim: int, dim: int, point_dim: int = 32):
        super().__init__()
        self.point = mlp([in_dim, point_dim, point_dim], last_act=True)
        self.out = nn.Linear(point_dim, dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g, ok = masked_max(self.point(x), valid)
        return self.out(g), ok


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
