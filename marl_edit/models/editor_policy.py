"""The editor's actor and critic for rsl-rl 6.1's unmodified ``OnPolicyRunner`` / ``PPO``.

Both read the structured editor observation (the keys of :data:`EDITOR_OBS_KEYS`, as
``EditorVecEnv.get_observations()`` returns them), never the flat ``"policy"`` vector::

    VectorNet(obs) -> scene s [B, D], agent slots e [B, N, D]
    context c = [s, meta_mask (M floats), log(1 + edit_count)]           [B, D + M + 1]
    actor:   h = MLP(c) [B, H]
             meta logits = W_f h masked by meta_mask                      [B, M]
             mu = W_x h                                                   [B, P]
             pointer logits_i = <W_q h, W_k e_i> / sqrt(D) masked by agent_mask   [B, N]
             -> HybridDistribution (packed [meta logits | mu | pointer logits])
    critic:  V = MLP(c) -> [B, 1]   (its own VectorNet, same design)

Put them into a train config by class object (rsl-rl's ``resolve_class`` accepts a callable or a
``"module:Class"`` string)::

    cfg["actor"] = {"class_name": EditorActor, "encoder": {"hidden": 64}, "hidden_dims": [128],
                    "distribution_cfg": {"class_name": HybridDistribution, "init_std": 0.5}}
    cfg["critic"] = {"class_name": EditorCritic, "encoder": {"hidden": 64}, "hidden_dims": [128]}
    cfg["obs_groups"] = copy.deepcopy(EDITOR_OBS_GROUPS)

``encoder`` is a :class:`VectorNetConfig` or its mapping (unknown keys rejected);
``encoder_path`` loads a pretrained encoder file (:func:`~marl_edit.models.forecast.load_encoder`).
Export to TorchScript / ONNX is not provided (the input is a dict of padded tensors, not rsl-rl's
one flat vector): ``as_jit`` / ``as_onnx`` raise.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence

import torch
from rsl_rl.modules import MLP, HiddenState
from rsl_rl.utils import resolve_class, resolve_nn_activation
from tensordict import TensorDict
from torch import nn

from marl_edit.config import ConfigError, build
from marl_edit.errors import InputError
from marl_edit.models.forecast import load_encoder
from marl_edit.models.hybrid_distribution import HybridDistribution, mask_logits
from marl_edit.models.polylines import OBSERVATION_KEYS, history_view
from marl_edit.models.vectornet import VectorNet, VectorNetConfig

EDITOR_OBS_KEYS = OBSERVATION_KEYS
"""The structured observation keys the actor and critic read (``EditorCore.observation``)."""
EDITOR_OBS_GROUPS = {"actor": list(EDITOR_OBS_KEYS), "critic": list(EDITOR_OBS_KEYS)}
"""``obs_groups`` of a train config for :class:`EditorActor` / :class:`EditorCritic` (copy it:
rsl-rl writes the resolved groups back into the config)."""


def make_encoder(
    encoder: VectorNetConfig | Mapping | None, encoder_path: str | os.PathLike | None
) -> VectorNet:
    """A fresh :class:`VectorNet` from ``encoder`` (config or mapping; ``None`` = defaults), or
    the pretrained one in ``encoder_path`` (its config must equal ``encoder`` if both given)."""
    if isinstance(encoder, Mapping):
        encoder = build(VectorNetConfig, encoder, "encoder")
    elif encoder is not None and not isinstance(encoder, VectorNetConfig):
        raise ConfigError(
            f"encoder must be a VectorNetConfig or mapping, got {type(encoder).__name__}"
        )
    if encoder_path is None:
        return VectorNet(encoder if encoder is not None else VectorNetConfig())
    net = load_encoder(encoder_path)
    if encoder is not None and net.cfg != encoder:
        raise ConfigError(
            f"encoder_path {encoder_path}: the file's encoder config {net.cfg} differs from the "
            f"given encoder config {encoder}"
        )
    return net


def trunk_mlp(input_dim: int, hidden_dims: Sequence[int], activation: str) -> nn.Sequential:
    """Linear + activation per width of ``hidden_dims`` (the output has the last width)."""
    layers, d = [], input_dim
    for w in hidden_dims:
        layers += [nn.Linear(d, int(w)), resolve_nn_activation(activation)]
        d = int(w)
    return nn.Sequential(*layers)


class _EditorModel(nn.Module):
    """What the actor and critic share: obs-set checks, the encoder, the context vector and the
    non-recurrent parts of rsl-rl's model interface (``MLPModel``'s contract)."""

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        encoder: VectorNetConfig | Mapping | None,
        encoder_path: str | os.PathLike | None,
        obs_normalization: bool,
    ) -> None:
        super().__init__()
        if obs_normalization:
            raise ValueError(
                f"{type(self).__name__}: obs_normalization is not supported (structured "
                f"observation; the encoder normalises its own polyline features)"
            )
        groups = list(obs_groups[obs_set])
        missing = [k for k in EDITOR_OBS_KEYS if k not in groups or k not in obs]
        if missing:
            raise ValueError(
                f"{type(self).__name__}: observation set '{obs_set}' lacks the structured keys "
                f"{missing} (use EDITOR_OBS_GROUPS with EditorVecEnv)"
            )
        self.obs_groups = groups
        self.encoder = make_encoder(encoder, encoder_path)
        self.num_meta = int(obs["meta_mask"].shape[-1])
        self.context_dim = self.encoder.hidden + self.num_meta + 1

    def encode(self, obs: TensorDict):
        """-> (SceneEncoding, context c [B, D + M + 1]) of the module docstring."""
        enc = self.encoder(history_view(obs, self.encoder.cfg.polylines))
        dtype = enc.scene.dtype
        meta_mask = obs["meta_mask"].to(dtype)
        edits = torch.log1p(obs["edit_count"].to(dtype).clamp(min=0)).reshape(-1, 1)
        return enc, torch.cat([enc.scene, meta_mask, edits], -1)

    # rsl-rl model interface: non-recurrent, no normalisation
    def reset(self, dones: torch.Tensor | None = None, hidden_state: HiddenState = None) -> None:
        pass

    def get_hidden_state(self) -> HiddenState:
        return None

    def detach_hidden_state(self, dones: torch.Tensor | None = None) -> None:
        pass

    def update_normalization(self, obs: TensorDict) -> None:
        pass

    def as_jit(self) -> nn.Module:
        raise NotImplementedError(f"{type(self).__name__}: TorchScript export is not supported")

    def as_onnx(self) -> nn.Module:
        raise NotImplementedError(f"{type(self).__name__}: ONNX export is not supported")


class EditorActor(_EditorModel):
    """The hybrid-action policy (module docstring), an rsl-rl model like ``MLPModel``.

    Args:
        obs, obs_groups, obs_set, output_dim: as rsl-rl's models (``output_dim`` = 2 + P).
        encoder, encoder_path: the VectorNet (:func:`make_encoder`).
        hidden_dims, activation: the trunk MLP on the context vector.
        obs_normalization: must be False.
        distribution_cfg: ``{"class_name": HybridDistribution, ...}`` (``None`` = defaults); its
            ``num_meta`` defaults to the observation's ``meta_mask`` width.
    """

    source: str = "editor actor"
    """What a non-finite output names: the checkpoint file where one was loaded."""

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        encoder: VectorNetConfig | Mapping | None = None,
        encoder_path: str | os.PathLike | None = None,
        hidden_dims: Sequence[int] = (128,),
        activation: str = "elu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
    ) -> None:
        super().__init__(obs, obs_groups, obs_set, encoder, encoder_path, obs_normalization)
        dist_class, dist_kw = resolve_class(distribution_cfg or {"class_name": HybridDistribution})
        dist_kw.setdefault("num_meta", self.num_meta)
        self.distribution: HybridDistribution = dist_class(output_dim, **dist_kw)
        if self.distribution.num_meta != self.num_meta:
            raise ValueError(
                f"EditorActor: distribution num_meta={self.distribution.num_meta} but meta_mask "
                f"has {self.num_meta} columns"
            )
        d, hidden = self.encoder.hidden, list(hidden_dims)
        if not hidden:
            raise ValueError("EditorActor: hidden_dims must not be empty")
        h = hidden[-1]
        self.trunk = trunk_mlp(self.context_dim, hidden, activation)
        self.meta_head = nn.Linear(h, self.num_meta)
        self.param_head = nn.Linear(h, self.distribution.num_params)
        self.query = nn.Linear(h, d)
        self.key = nn.Linear(d, d)
        # near-uniform discrete choices and mu ~ 0 at initialisation
        for head in (self.meta_head, self.param_head, self.query):
            nn.init.normal_(head.weight, std=0.01)
            nn.init.zeros_(head.bias)

    def latent(self, obs: TensorDict):
        """-> (SceneEncoding, trunk output h [B, H])."""
        enc, c = self.encode(obs)
        return enc, self.trunk(c)

    def head_output(self, obs: TensorDict) -> torch.Tensor:
        """The packed, masked distribution input [B, M + P + N]."""
        enc, h = self.latent(obs)
        meta = mask_logits(self.meta_head(h), obs["meta_mask"])
        q = self.query(h)  # [B, D]
        k = self.key(enc.agents)  # [B, N, D]
        ptr = torch.einsum("bd,bnd->bn", q, k) / math.sqrt(k.shape[-1])
        ptr = mask_logits(ptr, obs["agent_mask"].bool() & enc.agent_valid)
        return torch.cat([meta, self.param_head(h), ptr], -1)

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: HiddenState = None,
        stochastic_output: bool = False,
        check_finite: bool = False,
    ) -> torch.Tensor:
        """A flat action [B, 2 + P]: sampled (and the distribution updated) if
        ``stochastic_output``, else the mode (``MLPModel.forward``'s contract). ``check_finite``:
        a NaN or inf in the head output raises :class:`~marl_edit.errors.InputError` naming
        :attr:`source` (the mode of NaN logits would be a valid-looking action)."""
        if masks is not None:
            raise ValueError("EditorActor is not recurrent: masks must be None")
        out = self.head_output(obs)
        if check_finite and not bool(torch.isfinite(out).all()):
            raise InputError(
                f"{self.source}: the editor's weights give non-finite action logits (NaN or "
                "inf: weights too large or corrupt)"
            )
        if stochastic_output:
            self.distribution.update(out)
            return self.distribution.sample()
        return self.distribution.deterministic_output(out)

    @property
    def output_mean(self) -> torch.Tensor:
        return self.distribution.mean

    @property
    def output_std(self) -> torch.Tensor:
        return self.distribution.std

    @property
    def output_entropy(self) -> torch.Tensor:
        return self.distribution.entropy

    @property
    def output_entropy_parts(self) -> dict[str, torch.Tensor]:
        """{"meta", "pointer", "params"} [B] of the current distribution (sum = entropy)."""
        return self.distribution.entropy_parts()

    @property
    def output_distribution_params(self) -> tuple[torch.Tensor, ...]:
        return self.distribution.params

    def get_output_log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        return self.distribution.log_prob(outputs)

    def get_kl_divergence(
        self, old_params: tuple[torch.Tensor, ...], new_params: tuple[torch.Tensor, ...]
    ) -> torch.Tensor:
        return self.distribution.kl_divergence(old_params, new_params)


class EditorCritic(_EditorModel):
    """V(s) [B, 1]: its own VectorNet (same design) and an MLP on the context vector.

    Args: as :class:`EditorActor`; ``output_dim`` is 1 (rsl-rl passes it), ``distribution_cfg``
    must be ``None``.
    """

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int = 1,
        encoder: VectorNetConfig | Mapping | None = None,
        encoder_path: str | os.PathLike | None = None,
        hidden_dims: Sequence[int] = (128,),
        activation: str = "elu",
        obs_normalization: bool = False,
        distribution_cfg: dict | None = None,
    ) -> None:
        if distribution_cfg is not None:
            raise ValueError("EditorCritic does not support an output distribution")
        super().__init__(obs, obs_groups, obs_set, encoder, encoder_path, obs_normalization)
        self.distribution = None
        self.value = MLP(self.context_dim, output_dim, list(hidden_dims), activation)

    def forward(
        self,
        obs: TensorDict,
        masks: torch.Tensor | None = None,
        hidden_state: HiddenState = None,
        stochastic_output: bool = False,
    ) -> torch.Tensor:
        if masks is not None:
            raise ValueError("EditorCritic is not recurrent: masks must be None")
        _, c = self.encode(obs)
        return self.value(c)
