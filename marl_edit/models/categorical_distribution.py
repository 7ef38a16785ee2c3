"""A categorical action distribution for rsl-rl (``rsl_rl.modules.Distribution`` interface):
one discrete action out of ``num_actions`` (e.g. highway-env's 5 meta-actions), stored as a
float index column ``[B, 1]`` as rsl-rl's rollout storage keeps actions.

The MLP outputs ``num_actions`` logits l; p = softmax(l).

    log pi(a)  = l_a - logsumexp(l)
    H          = -sum_k p_k log p_k
    KL(o || n) = sum_k p^o_k (log p^o_k - log p^n_k)

``std`` (what rsl-rl logs as the policy's spread) is the standard deviation of the action index
under p.
"""

from __future__ import annotations

import torch
from rsl_rl.modules.distribution import Distribution
from torch import nn


class _Argmax(nn.Module):
    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        return logits.argmax(-1, keepdim=True).to(logits.dtype)


class CategoricalDistribution(Distribution):
    """One of ``num_actions`` discrete actions (module docstring). ``output_dim`` must be 1."""

    def __init__(self, output_dim: int = 1, num_actions: int = 5) -> None:
        if output_dim != 1:
            raise ValueError(f"CategoricalDistribution: output_dim must be 1, got {output_dim}")
        if num_actions < 2:
            raise ValueError(
                f"CategoricalDistribution: num_actions must be >= 2, got {num_actions}"
            )
        super().__init__(output_dim)
        self.num_actions = int(num_actions)
        self.logits: torch.Tensor | None = None

    @property
    def input_dim(self) -> int:
        return self.num_actions

    def update(self, mlp_output: torch.Tensor) -> None:
        self.logits = torch.log_softmax(mlp_output, -1)

    def sample(self) -> torch.Tensor:
        idx = torch.multinomial(self.logits.exp().reshape(-1, self.num_actions), 1)
        return idx.reshape(*self.logits.shape[:-1], 1).to(self.logits.dtype)

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return mlp_output.argmax(-1, keepdim=True).to(mlp_output.dtype)

    def as_deterministic_output_module(self) -> nn.Module:
        return _Argmax()

    @property
    def mean(self) -> torch.Tensor:
        """The mode (argmax) as a [B, 1] float index."""
        return self.logits.argmax(-1, keepdim=True).to(self.logits.dtype)

    @property
    def std(self) -> torch.Tensor:
        p = self.logits.exp()
        k = torch.arange(self.num_actions, device=p.device, dtype=p.dtype)
        m = (p * k).sum(-1, keepdim=True)
        return ((p * (k - m) ** 2).sum(-1, keepdim=True)).sqrt()

    @property
    def entropy(self) -> torch.Tensor:
        return -(self.logits.exp() * self.logits).sum(-1)

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        return (self.logits,)

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        idx = outputs.round().long().clamp(0, self.num_actions - 1)
        return self.logits.gather(-1, idx).squeeze(-1)

    def kl_divergence(self, old_params, new_params) -> torch.Tensor:
        (old,), (new,) = old_params, new_params
        return (old.exp() * (old - new)).sum(-1)
