"""VectorNet scene encoder (Gao et al. 2020, "VectorNet: Encoding HD Maps and Agent Dynamics
from Vectorized Representation").

1. The observation becomes polylines of vectors in the AV frame (:mod:`.polylines`).
2. Subgraph, shared by every polyline, ``subgraph_layers`` times::

       h_i = ReLU(LayerNorm(W v_i))                      per vector, width D/2
       v_i' = [h_i, max_{j valid} h_j]                   width D

   then the polyline feature p = max_{i valid} v_i' (D). Invalid vectors never enter a max.
3. Global interaction graph: ``global_layers`` transformer layers (multi-head self-attention
   with a key padding mask: polylines with no valid vector are never attended to) over
   [agents, lanes, regions] polyline features.
4. Outputs: one embedding per agent slot [B, N, D] (zeros on empty slots) and the scene
   embedding [B, D]: the AV polyline's output.

Padding-safe (extra empty slots, lanes or regions change no other output, up to float summation
order), finite when the AV is the only polyline, device and dtype from the inputs and weights
(no host transfers inside ``forward``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int
from marl_edit.models.polylines import FEATURES, PolylineConfig, Polylines, scene_polylines

SHIPPED_ENCODER = Path(__file__).resolve().parents[1] / "assets" / "vectornet_forecast.pt"
"""The pretrained encoder the package ships (``marl-edit pretrain forecast --install`` writes it;
the editor's ``policy.encoder_path: default`` and the IL planner start from it)."""


@dataclasses.dataclass(frozen=True)
class VectorNetConfig:
    """The encoder's size."""

    hidden: int = 64
    """D: width of polyline and agent embeddings (even; a multiple of ``heads``)."""
    subgraph_layers: int = 3
    """Per-vector MLP + max-pool + concat layers of the polyline subgraph."""
    global_layers: int = 1
    """Self-attention layers of the global interaction graph."""
    heads: int = 4
    """Attention heads."""
    ffn: int = 128
    """Hidden width of the global layers' feed-forward block."""
    polylines: PolylineConfig = PolylineConfig()
    """How the observation becomes vectors."""

    def __post_init__(self):
        check_int("VectorNetConfig.hidden", self.hidden, 2)
        check_int("VectorNetConfig.subgraph_layers", self.subgraph_layers, 1)
        check_int("VectorNetConfig.global_layers", self.global_layers, 0)
        check_int("VectorNetConfig.heads", self.heads, 1)
        check_int("VectorNetConfig.ffn", self.ffn, 1)
        if self.hidden % 2:
            raise ConfigError(f"VectorNetConfig.hidden must be even, got {self.hidden}")
        if self.hidden % self.heads:
            raise ConfigError(
                f"VectorNetConfig.hidden ({self.hidden}) must be a multiple of "
                f"VectorNetConfig.heads ({self.heads})"
            )
        if not isinstance(self.polylines, PolylineConfig):
            raise ConfigError("VectorNetConfig.polylines must be a PolylineConfig")


@dataclasses.dataclass(frozen=True)
class SceneEncoding:
    """What :class:`VectorNet` returns."""

    scene: torch.Tensor
    """[B, D] the AV polyline's output (zeros if the AV has no vector)."""
    agents: torch.Tensor
    """[B, N, D] per agent slot (zeros on empty slots)."""
    agent_valid: torch.Tensor
    """[B, N] slots with at least one vector."""


def masked_max(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """max over the vectors of ``x`` [..., V, C] where ``valid`` [..., V] -> [..., C]; 0 where
    none is valid."""
    low = torch.finfo(x.dtype).min
    m = torch.where(valid[..., None], x, low).amax(-2)
    return torch.where(valid.any(-1)[..., None], m, 0.0)


class SubgraphLayer(nn.Module):
    """v' = [h, max_valid h] with h = ReLU(LayerNorm(W v)) (module docstring, step 2)."""

    def __init__(self, d_in: int, d_half: int):
        super().__init__()
        self.linear = nn.Linear(d_in, d_half)
        self.norm = nn.LayerNorm(d_half)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.norm(self.linear(x)))
        pooled = masked_max(h, valid)
        out = torch.cat([h, pooled[..., None, :].expand_as(h)], -1)
        return torch.where(valid[..., None], out, 0.0)


class Subgraph(nn.Module):
    """Vectors [..., V, F] + valid [..., V] -> polyline features [..., D]."""

    def __init__(self, cfg: VectorNetConfig):
        super().__init__()
        d = cfg.hidden
        dims = [FEATURES] + [d] * (cfg.subgraph_layers - 1)
        self.layers = nn.ModuleList(SubgraphLayer(i, d // 2) for i in dims)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, valid)
        return masked_max(x, valid)


class GlobalLayer(nn.Module):
    """Post-norm transformer layer: x = LN(x + MHA(x)); x = LN(x + FFN(x)), padded keys masked."""

    def __init__(self, cfg: VectorNetConfig):
        super().__init__()
        d = cfg.hidden
        self.attn = nn.MultiheadAttention(d, cfg.heads, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn), nn.ReLU(), nn.Linear(cfg.ffn, d))
        self.norm2 = nn.LayerNorm(d)

    def forward(self, x: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        a, _ = self.attn(x, x, x, key_padding_mask=pad, need_weights=False)
        x = self.norm1(x + a)
        return self.norm2(x + self.ffn(x))


class VectorNet(nn.Module):
    """Observation dict -> :class:`SceneEncoding` (module docstring)."""

    def __init__(self, cfg: VectorNetConfig = VectorNetConfig()):
        super().__init__()
        if not isinstance(cfg, VectorNetConfig):
            raise ConfigError(f"VectorNet: cfg must be a VectorNetConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.subgraph = Subgraph(cfg)
        self.input_norm = nn.LayerNorm(cfg.hidden)
        self.layers = nn.ModuleList(GlobalLayer(cfg) for _ in range(cfg.global_layers))

    @property
    def hidden(self) -> int:
        return self.cfg.hidden

    def encode_polylines(self, poly: Polylines) -> SceneEncoding:
        """The encoder on polylines already built (:func:`scene_polylines`)."""
        feats, valid = [], []
        for g in poly.groups:
            feats.append(self.subgraph(g.vectors, g.valid))
            valid.append(g.polyline_valid)
        x = torch.cat(feats, 1)  # [B, M, D]
        ok = torch.cat(valid, 1)  # [B, M]
        x = self.input_norm(x)
        # a scene with no polyline at all attends to its (zero) first slot: no NaN
        pad = ~ok
        pad = torch.cat([pad[:, :1] & ok.any(1, keepdim=True), pad[:, 1:]], 1)
        for layer in self.layers:
            x = layer(x, pad)
        x = torch.where(ok[..., None], x, 0.0)
        n = poly.agents.valid.shape[1]
        return SceneEncoding(scene=x[:, 0], agents=x[:, :n], agent_valid=ok[:, :n])

    def forward(self, obs: Mapping[str, torch.Tensor]) -> SceneEncoding:
        dtype = self.input_norm.weight.dtype
        return self.encode_polylines(scene_polylines(obs, self.cfg.polylines, dtype))
