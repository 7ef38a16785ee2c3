"""The editor's hybrid action distribution, as an rsl-rl 6.1 ``Distribution``.

One action is the flat ``[2 + P]`` float row of :mod:`marl_edit.edits.action`: column 0 the
meta-action index f, column 1 the agent slot a, columns 2.. the P continuous parameters x. The
policy factorises as

    pi(f, a, x | s) = Cat(f; softmax(l_meta)) * Cat(a; softmax(l_ptr))^[f needs an agent] * q(x)

with masked logits (invalid meta-actions and agent slots carry :data:`MASKED_LOGIT`, so their
probability is exactly 0 in float32 and log-softmax stays finite), the pointer factor counted
only for the meta-actions in ``pointer_metas`` (PerturbAgent, Reconfigure) and only on rows with
at least one valid slot (otherwise the pointer falls back to slot :data:`FALLBACK_SLOT` and adds
nothing to log-prob, entropy or KL).

Continuous parameters, ``squash=True`` (default): x = tanh(u), u ~ N(mu, sigma) with a
state-independent learnable log sigma per parameter, so every sample lies in (-1, 1), the range
the operations read. The log-density includes the change of variables::

    log q(x) = sum_j [ log N(u_j; mu_j, sigma_j) - log(1 - tanh(u_j)^2) ],   u = atanh(x)
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2 u))

(u from the stored action, clamped to |x| <= 1 - 1e-6, at act and update time alike, so PPO's
ratio is consistent). The entropy of the squashed Gaussian has no closed form; as rsl-rl's
``SquashedGaussianDistribution`` does, the parameter entropy is the one of N(mu, sigma). The KL is
exact (tanh is a bijection). ``squash=False``: x ~ N(mu, sigma) unbounded (the env clamps).

Exact joint entropy and KL of the discrete part (the pointer does not depend on f, so with
w = P(f in pointer_metas) and v = 1 where a slot is valid)::

    H    = H(meta) + v w H(ptr) + H(params)
    KL   = KL(meta_old || meta_new) + v w_old KL(ptr_old || ptr_new) + KL(params_old || params_new)

:meth:`HybridDistribution.entropy_parts` returns the three terms (they sum to ``entropy``).

The model feeds :meth:`~HybridDistribution.update` one packed tensor
``[B, M + P + N] = [meta logits (masked) | mu | pointer logits (masked)]`` (M meta-actions, N
agent slots, known from the width). ``params`` (stored per transition by rsl-rl's
``RolloutStorage``, which accepts any tuple of tensors) is ``(meta_logits [B, M], ptr_logits
[B, N], mu [B, P], sigma [B, P])``; the masks are recovered from the logits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from rsl_rl.modules.distribution import Distribution
from torch import nn

MASKED_LOGIT = -1e9
"""Logit of an invalid choice: exp underflows to exactly 0 in float32, sums stay finite."""
MASKED_BELOW = -1e8
"""A logit below this is read back as masked (trained logits never get near it)."""
FALLBACK_SLOT = 0
"""Agent slot written when no slot is valid (the operations needing none ignore it)."""
_ATANH_EDGE = 1e-6
_LOG2 = math.log(2.0)


def mask_logits(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``logits`` where ``valid`` else :data:`MASKED_LOGIT` (same shape; zero gradient there)."""
    return torch.where(valid.bool(), logits, torch.full_like(logits, MASKED_LOGIT))


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """H = -sum_k p_k log p_k over the last dim (masked entries have p_k = 0 exactly) -> [...]."""
    logp = torch.log_softmax(logits, -1)
    return -(logp.exp() * logp).sum(-1)


def categorical_kl(old_logits: torch.Tensor, new_logits: torch.Tensor) -> torch.Tensor:
    """KL(old || new) = sum_k p_old,k (log p_old,k - log p_new,k) over the last dim -> [...]."""
    old_logp = torch.log_softmax(old_logits, -1)
    new_logp = torch.log_softmax(new_logits, -1)
    return (old_logp.exp() * (old_logp - new_logp)).sum(-1)


def gaussian_kl(m0: torch.Tensor, s0: torch.Tensor, m1: torch.Tensor, s1: torch.Tensor):
    """Diagonal KL(N0 || N1) summed over the last dim:
    sum_j log(s1/s0) + (s0^2 + (m0 - m1)^2) / (2 s1^2) - 1/2."""
    return (torch.log(s1 / s0) + (s0**2 + (m0 - m1) ** 2) / (2 * s1**2) - 0.5).sum(-1)


def tanh_log_det(u: torch.Tensor) -> torch.Tensor:
    """log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|."""
    return 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))


class HybridDeterministicOutput(nn.Module):
    """Export-friendly mode of the packed head output (argmax meta, argmax pointer, mean)."""

    def __init__(self, num_meta: int, num_params: int, squash: bool):
        super().__init__()
        self.num_meta, self.num_params, self.squash = num_meta, num_params, squash

    def forward(self, packed: torch.Tensor) -> torch.Tensor:
        m, p = self.num_meta, self.num_params
        meta_logits, mu, ptr_logits = packed[..., :m], packed[..., m : m + p], packed[..., m + p :]
        meta = meta_logits.argmax(-1)
        any_slot = (ptr_logits > MASKED_BELOW).any(-1)
        agent = torch.where(any_slot, ptr_logits.argmax(-1), torch.full_like(meta, FALLBACK_SLOT))
        x = torch.tanh(mu) if self.squash else mu
        return torch.cat([meta[..., None].to(x.dtype), agent[..., None].to(x.dtype), x], -1)


class HybridDistribution(Distribution):
    """pi(f, a, x | s) of the module docstring for flat actions of width ``output_dim`` = 2 + P.

    Args:
        output_dim: 2 + P (rsl-rl passes ``env.num_actions``).
        num_meta: M, the number of meta-actions (5: PERTURB, ADD, RECONFIGURE, UNDRIVABLE,
            TERMINATE).
        pointer_metas: meta-action indices that need an agent (PERTURB = 0, RECONFIGURE = 2).
        init_std: initial sigma of the parameter Gaussian (pre-squash).
        std_range: (min, max) sigma clamp.
        squash: tanh-squash the parameters into (-1, 1) (module docstring).
        learn_std: learn log sigma (else fixed at ``init_std``).
    """

    def __init__(
        self,
        output_dim: int,
        num_meta: int = 5,
        pointer_metas: Sequence[int] = (0, 2),
        init_std: float = 0.5,
        std_range: tuple[float, float] = (math.exp(-5.0), math.exp(1.0)),
        squash: bool = True,
        learn_std: bool = True,
    ) -> None:
        super().__init__(output_dim)
        if output_dim < 3:
            raise ValueError(f"HybridDistribution: output_dim must be 2 + P >= 3, got {output_dim}")
        if num_meta < 1:
            raise ValueError(f"HybridDistribution: num_meta must be >= 1, got {num_meta}")
        bad = [i for i in pointer_metas if not 0 <= int(i) < num_meta]
        if bad:
            raise ValueError(f"HybridDistribution: pointer_metas {bad} not in [0, {num_meta})")
        if not 0 < std_range[0] <= init_std <= std_range[1]:
            raise ValueError(
                f"HybridDistribution: need 0 < std_range[0] <= init_std <= std_range[1], got "
                f"init_std={init_std}, std_range={tuple(std_range)}"
            )
        self.num_meta = int(num_meta)
        self.num_params = output_dim - 2
        self.squash = bool(squash)
        needs = torch.zeros(self.num_meta, dtype=torch.bool)
        needs[list(int(i) for i in pointer_metas)] = True
        self.register_buffer("needs_pointer", needs, persistent=False)
        self.log_std_range = (math.log(std_range[0]), math.log(std_range[1]))
        self.log_std = nn.Parameter(
            torch.full((self.num_params,), math.log(init_std)), requires_grad=learn_std
        )
        self._meta_logits: torch.Tensor | None = None
        self._ptr_logits: torch.Tensor | None = None
        self._mu: torch.Tensor | None = None
        self._std: torch.Tensor | None = None

    # ------------------------------------------------------------------ packing
    @property
    def input_dim(self) -> int:
        """M + P: the packed width without the N pointer logits (the model appends those)."""
        return self.num_meta + self.num_params

    def split(self, packed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Packed ``[B, M + P + N]`` -> (meta logits [B, M], mu [B, P], pointer logits [B, N])."""
        m, p = self.num_meta, self.num_params
        if packed.shape[-1] <= m + p:
            raise ValueError(
                f"HybridDistribution: packed head output must be [B, M + P + N] with M={m}, "
                f"P={p}, N>=1, got width {packed.shape[-1]}"
            )
        return packed[..., :m], packed[..., m : m + p], packed[..., m + p :]

    def current_std(self) -> torch.Tensor:
        """sigma [P] = exp(clamp(log sigma))."""
        return self.log_std.clamp(*self.log_std_range).exp()

    def update(self, mlp_output: torch.Tensor) -> None:
        """Set the distribution from the packed head output (module docstring)."""
        meta, mu, ptr = self.split(mlp_output)
        self._meta_logits, self._ptr_logits, self._mu = meta, ptr, mu
        self._std = self.current_std().to(mu.dtype).expand_as(mu)

    # ------------------------------------------------------------------ sampling
    def _pointer_valid(self, ptr_logits: torch.Tensor) -> torch.Tensor:
        """[B] bool: at least one valid slot."""
        return (ptr_logits > MASKED_BELOW).any(-1)

    def _assemble(self, meta, agent, x, ptr_logits) -> torch.Tensor:
        agent = torch.where(
            self._pointer_valid(ptr_logits), agent, torch.full_like(agent, FALLBACK_SLOT)
        )
        return torch.cat([meta[..., None].to(x.dtype), agent[..., None].to(x.dtype), x], -1)

    def sample(self) -> torch.Tensor:
        """A flat action [B, 2 + P]: f ~ Cat(meta), a ~ Cat(ptr) (fallback slot when none is
        valid), x = tanh(mu + sigma eps) (or unsquashed)."""
        meta = torch.distributions.Categorical(logits=self._meta_logits).sample()
        agent = torch.distributions.Categorical(logits=self._ptr_logits).sample()
        u = self._mu + self._std * torch.randn_like(self._mu)
        x = torch.tanh(u) if self.squash else u
        return self._assemble(meta, agent, x, self._ptr_logits)

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        """The mode of the discrete part and the (squashed) mean: argmax meta, argmax pointer
        (fallback slot when none valid), tanh(mu) -> [B, 2 + P]."""
        return self.as_deterministic_output_module()(mlp_output)

    def as_deterministic_output_module(self) -> nn.Module:
        return HybridDeterministicOutput(self.num_meta, self.num_params, self.squash)

    # ------------------------------------------------------------------ statistics
    @property
    def mean(self) -> torch.Tensor:
        """The deterministic flat action [B, 2 + P] of the current distribution."""
        return self._assemble(
            self._meta_logits.argmax(-1),
            self._ptr_logits.argmax(-1),
            torch.tanh(self._mu) if self.squash else self._mu,
            self._ptr_logits,
        )

    @property
    def std(self) -> torch.Tensor:
        """sigma [B, P] of the parameter Gaussian (pre-squash)."""
        return self._std

    def _pointer_weight(self, meta_logits: torch.Tensor, ptr_logits: torch.Tensor) -> torch.Tensor:
        """v w [B]: P(f needs an agent) on rows with a valid slot, else 0."""
        p = torch.softmax(meta_logits, -1)
        w = (p * self.needs_pointer.to(p.dtype)).sum(-1)
        return torch.where(self._pointer_valid(ptr_logits), w, torch.zeros_like(w))

    def entropy_parts(self) -> dict[str, torch.Tensor]:
        """{"meta": H(meta), "pointer": v w H(ptr), "params": H(N(mu, sigma))}, each [B]."""
        meta, ptr = self._meta_logits, self._ptr_logits
        # H(N(mu, sigma)) = sum_j (1/2 + 1/2 log(2 pi) + log sigma_j)
        h_params = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self._std)).sum(-1)
        return {
            "meta": categorical_entropy(meta),
            "pointer": self._pointer_weight(meta, ptr) * categorical_entropy(ptr),
            "params": h_params,
        }

    @property
    def entropy(self) -> torch.Tensor:
        """H [B] = sum of :meth:`entropy_parts`."""
        parts = self.entropy_parts()
        return parts["meta"] + parts["pointer"] + parts["params"]

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        """(meta logits [B, M], pointer logits [B, N], mu [B, P], sigma [B, P])."""
        return (self._meta_logits, self._ptr_logits, self._mu, self._std)

    # ------------------------------------------------------------------ densities
    def log_prob_parts(self, outputs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-factor log-probabilities [B] of flat actions ``outputs`` [B, 2 + P]:
        "meta" log p(f), "pointer" [f needs an agent] v log p(a), "params" log q(x)."""
        meta_logits, ptr_logits, mu, std = self.params
        n_meta, n_slot = meta_logits.shape[-1], ptr_logits.shape[-1]
        f = outputs[..., 0].round().long().clamp(0, n_meta - 1)
        a = outputs[..., 1].round().long().clamp(0, n_slot - 1)
        x = outputs[..., 2 : 2 + self.num_params]
        lp_meta = torch.log_softmax(meta_logits, -1).gather(-1, f[..., None])[..., 0]
        lp_ptr = torch.log_softmax(ptr_logits, -1).gather(-1, a[..., None])[..., 0]
        use_ptr = self.needs_pointer[f] & self._pointer_valid(ptr_logits)
        lp_ptr = torch.where(use_ptr, lp_ptr, torch.zeros_like(lp_ptr))
        if self.squash:
            u = torch.atanh(x.clamp(-1.0 + _ATANH_EDGE, 1.0 - _ATANH_EDGE))
            lp_x = (_normal_log_prob(u, mu, std) - tanh_log_det(u)).sum(-1)
        else:
            lp_x = _normal_log_prob(x, mu, std).sum(-1)
        return {"meta": lp_meta, "pointer": lp_ptr, "params": lp_x}

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        """log pi(f, a, x) [B]: the sum of :meth:`log_prob_parts`."""
        parts = self.log_prob_parts(outputs)
        return parts["meta"] + parts["pointer"] + parts["params"]

    def kl_divergence(
        self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        """KL(old || new) [B] of the module docstring (pointer term weighted by the old
        P(f needs an agent) on rows with a valid slot)."""
        om, op, omu, ostd = old_params
        nm, np_, nmu, nstd = new_params
        w = self._pointer_weight(om, op)
        return (
            categorical_kl(om, nm) + w * categorical_kl(op, np_) + gaussian_kl(omu, ostd, nmu, nstd)
        )


def _normal_log_prob(x: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; mu, std) = -(x - mu)^2 / (2 std^2) - log std - 1/2 log(2 pi), elementwise."""
    return -((x - mu) ** 2) / (2 * std**2) - torch.log(std) - 0.5 * math.log(2 * math.pi)
