"""The plausibility-model contract, shared maths, and the model file format.

Every model implements :class:`PlausibilityModel`:

- ``score(scenario, agent_index) -> Tensor[B]``: how implausible the agent's future steps
  t_now + 1 .. t_now + H are given its history and the scene (higher = less plausible), for a
  Scenario batch in any frame (the model moves everything to the agent's frame at t_now itself).
  Invalid future steps are masked out; a scenario with fewer future steps scores what exists.
  Rows with no valid future displacement score 0.
- ``sample(scenario, agent_index, z=None, generator=None, *, seed=None) -> Tensor[B, H, 4]``:
  a new future (x, y, yaw, speed) for the agent in the scenario's frame; yaw follows the path
  direction, speed = |displacement| / dt.
- ``reward(scenario, agent_index) -> Tensor[B]``: the score through the model's fitted
  :class:`~marl_edit.plausibility.normalizer.PiecewiseNormalizer`, in [0, 1] (1 = plausible).

Both models describe the future by its per-step displacements d_t = x_t - x_{t-1} in the agent
frame (x_0 = the agent's position at t_now), which is a bijection of the positions (Jacobian 1),
so a density over displacements is a density over the trajectory.

Gradients follow the caller's grad mode; wrap calls in ``torch.no_grad()`` for speed.

Model file (``torch.save`` of plain data, loadable with ``torch.load(weights_only=True)``)::

    {"format": "marl_edit.plausibility_model", "version": 1, "kind": "cvae" | "ar",
     "config": {...model config as plain data...}, "state_dict": {name: tensor},
     "normalizer": {...} or None, "meta": {...plain data...}}

written by :meth:`PlausibilityModel.save` and read by
:func:`marl_edit.plausibility.loading.load_model` (a module above this one and both models).

``score``, ``sample`` and ``reward`` check their input on entry
(:func:`marl_edit.scenario.checks.check_scenario`, one host sync): a non-finite value in a valid
entry, a bad ``dt``/``t_now``, an empty batch, an ``agent_index`` outside [0, N), a bad ``z``,
``generator`` or ``seed`` raise :class:`~marl_edit.errors.InputError` naming it; non-finite
values under False masks are ignored (zeroed before the network sees them).
"""

from __future__ import annotations

import abc
import enum
import math
import operator
import os
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from marl_edit.errors import InputError, MarlEditError
from marl_edit.files import atomic_torch_save
from marl_edit.geometry import headings_from_steps, unrotate
from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract
from marl_edit.plausibility.normalizer import PiecewiseNormalizer
from marl_edit.scenario import Scenario
from marl_edit.scenario.checks import Condition, check_scenario, first_index

MODEL_FORMAT = "marl_edit.plausibility_model"
MODEL_VERSION = 1
MIN_MOVE = 0.02
"""Displacements shorter than this [m per step] keep the previous yaw in :meth:`sample`."""
LOG_2PI = math.log(2.0 * math.pi)


class ModelKind(enum.Enum):
    CVAE = "cvae"
    AR = "ar"


class PlausibilityError(MarlEditError):
    """A model file or checkpoint is malformed, or a model lacks what a call needs (a fitted
    normaliser); the message names the file and the field."""


MAX_SEED = 2**64 - 1
"""Largest ``seed`` of :meth:`PlausibilityModel.sample` (``torch.Generator.manual_seed``'s range)."""


# ----------------------------------------------------------------------------- maths
def gaussian_nll(
    x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Summed negative log-density of independent Gaussians over the valid steps [nats].

        -log N(x; mu, sigma) = 1/2 ((x - mu) / sigma)^2 + log sigma + 1/2 log(2 pi)

    x, mean, std [B, H, D]; valid [B, H] -> [B] (sum over steps and D).
    """
    z = (x - mean) / std
    nll = 0.5 * z * z + torch.log(std) + 0.5 * LOG_2PI
    return (nll.sum(-1) * valid).sum(-1)


def gaussian_kl(
    mu_q: torch.Tensor, logstd_q: torch.Tensor, mu_p: torch.Tensor, logstd_p: torch.Tensor
) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, per dimension [nats]:

        KL = log(sigma_p / sigma_q) + (sigma_q^2 + (mu_q - mu_p)^2) / (2 sigma_p^2) - 1/2

    Shapes broadcast; returns [..., Z] (sum the last axis for the total).
    """
    var_q, var_p = torch.exp(2 * logstd_q), torch.exp(2 * logstd_p)
    return logstd_p - logstd_q + (var_q + (mu_q - mu_p) ** 2) / (2 * var_p) - 0.5


def displacements_to_states(
    disp: torch.Tensor, origin: torch.Tensor, dt: float, min_move: float = MIN_MOVE
) -> torch.Tensor:
    """Agent-frame displacements -> states (x, y, yaw, speed) in the scenario frame.

    x_t = p_0 + R(psi_0) sum_{k<=t} d_k; yaw_t = atan2 of R(psi_0) d_t where |d_t| >= min_move,
    else the last such yaw (psi_0 before the first); speed_t = |d_t| / dt.
    disp [B, H, 2], origin [B, 3] -> [B, H, 4].
    """
    c, s = torch.cos(origin[:, 2]), torch.sin(origin[:, 2])
    d_w = unrotate(disp, c[:, None], s[:, None])
    xy = origin[:, None, :2] + torch.cumsum(d_w, 1)
    yaw, speed = headings_from_steps(d_w, origin[:, 2], dt, min_move, step=disp.norm(dim=-1))
    return torch.cat([xy, yaw[..., None], speed[..., None]], -1)


# ----------------------------------------------------------------------------- contract
class PlausibilityModel(nn.Module, abc.ABC):
    """A generative model of an agent's future given its history and scene; see module docs."""

    kind: ClassVar[ModelKind]

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.normalizer: PiecewiseNormalizer | None = None

    @property
    def feature_config(self) -> FeatureConfig:
        return self.config.features

    @property
    def horizon(self) -> int:
        return self.config.features.horizon

    def features(self, scenario: Scenario, agent_index: int | torch.Tensor) -> AgentFeatures:
        """Agent-frame network inputs, extracted in the scenario's dtype (so float64 world
        coordinates far from the origin lose nothing), then cast to the model's dtype."""
        p = next(self.parameters())
        f = extract(scenario.to(p.device), agent_index, self.feature_config)
        return f if f.hist.dtype == p.dtype else f.to(dtype=p.dtype)

    # -- per-feature implementations
    @abc.abstractmethod
    def score_features(self, f: AgentFeatures) -> torch.Tensor:
        """Implausibility of ``f.disp`` (valid where ``f.disp_valid``). Shape: [B]."""

    @abc.abstractmethod
    def sample_features(
        self,
        f: AgentFeatures,
        z: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Sampled displacements in the agent frame [m]. Shape: [B, H, 2]."""

    @abc.abstractmethod
    def loss(self, f: AgentFeatures, generator: torch.Generator, progress: float) -> dict:
        """Training loss: {"loss": scalar to minimise, other scalars to log}.

        ``progress``: epochs done so far (fractional), for schedules such as KL annealing.
        """

    def z_shape(self, batch: int) -> tuple[int, ...] | None:
        """Shape of the ``z`` that :meth:`sample` takes for ``batch`` scenarios (None: not
        checked on entry, only by :meth:`sample_features`)."""
        return None

    # -- public API
    def _checked(
        self,
        scenario: Scenario,
        agent_index: int | torch.Tensor,
        who: str,
        extra=(),
    ) -> Scenario:
        """The entry check (module docstring): one host sync; raises InputError naming the
        argument or field; returns the scenario with masked non-finite values zeroed."""
        return check_scenario(
            scenario, f"{type(self).__name__}.{who}", agent_index=agent_index, extra=extra
        )

    def score(self, scenario: Scenario, agent_index: int | torch.Tensor) -> torch.Tensor:
        """Implausibility of each agent's future (higher = less plausible) [nats]. Shape: [B]."""
        sc = self._checked(scenario, agent_index, "score")
        return self.score_features(self.features(sc, agent_index))

    def sample(
        self,
        scenario: Scenario,
        agent_index: int | torch.Tensor,
        z: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        seed: int | None = None,
    ) -> torch.Tensor:
        """A new future (x, y, yaw, speed) per scenario, scenario frame. Shape: [B, H, 4].

        The noise comes from ``z`` (shape :meth:`z_shape`; the CVAE's latent, the AR model's
        per-step normals), else from ``generator``, or a generator seeded with ``seed``
        (an int in [0, 2^64)) on the model's device, or torch's global generator.
        """
        who = f"{type(self).__name__}.sample"
        device = next(self.parameters()).device
        if seed is not None:
            if generator is not None:
                raise InputError(f"{who}: pass argument 'generator' or 'seed', not both")
            try:  # ints and integer scalars (numpy, 0-d tensors), not bools or floats
                value = None if isinstance(seed, bool) else operator.index(seed)
            except TypeError:
                value = None
            if value is None or not 0 <= value <= MAX_SEED:
                raise InputError(
                    f"{who}: argument 'seed' must be an int in [0, 2^64), got {seed!r}"
                )
            generator = torch.Generator(device=device).manual_seed(value)
        elif generator is not None:
            if not isinstance(generator, torch.Generator):
                raise InputError(
                    f"{who}: argument 'generator' must be a torch.Generator or None, "
                    f"got {generator!r}"
                )
            if generator.device.type != device.type:
                raise InputError(
                    f"{who}: argument 'generator' is on {generator.device}, the model on {device}"
                )
        extra = (
            () if z is None else lambda: (self._z_condition(z, scenario.batch_size, who, device),)
        )
        sc = self._checked(scenario, agent_index, "sample", extra)
        f = self.features(sc, agent_index)
        disp = self.sample_features(f, z=z, generator=generator)
        return displacements_to_states(disp, f.origin, f.dt)

    def _z_condition(self, z, batch: int, who: str, device: torch.device) -> Condition:
        """Type, device and shape of ``z`` (raised at once) and its finiteness (a lazy
        condition)."""
        if not isinstance(z, torch.Tensor) or not z.is_floating_point():
            got = z.dtype if isinstance(z, torch.Tensor) else type(z).__name__
            raise InputError(f"{who}: argument 'z' must be a float tensor or None, got {got}")
        if z.device.type != device.type:
            raise InputError(f"{who}: argument 'z' is on {z.device}, the model on {device}")
        want = self.z_shape(batch)
        if want is not None and tuple(z.shape) != want:
            raise InputError(
                f"{who}: argument 'z' must have shape {list(want)}, got {list(z.shape)}"
            )
        bad = ~torch.isfinite(z)

        def detail() -> str | None:
            if not bool(bad.any()):
                return None
            loc = first_index(bad)
            return f"argument 'z' has non-finite value {z[loc].item()!r} at index {loc}"

        return bad, detail

    def reward(self, scenario: Scenario, agent_index: int | torch.Tensor) -> torch.Tensor:
        """Normalised plausibility reward in [0, 1] (1 = as plausible as the best real data)."""
        if self.normalizer is None:
            raise PlausibilityError(f"{type(self).__name__}: no normaliser fitted")
        sc = self._checked(scenario, agent_index, "reward")
        return self.normalizer(self.score_features(self.features(sc, agent_index)))

    # -- files
    def to_payload(self, meta: dict | None = None) -> dict:
        from marl_edit.config import to_dict

        return {
            "format": MODEL_FORMAT,
            "version": MODEL_VERSION,
            "kind": self.kind.value,
            "config": to_dict(self.config),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
            "normalizer": self.normalizer.to_dict() if self.normalizer is not None else None,
            "meta": dict(meta or {}),
        }

    def save(self, path: str | os.PathLike, meta: dict | None = None) -> Path:
        """Write the model file atomically (:func:`marl_edit.files.atomic_torch_save`)."""
        return atomic_torch_save(self.to_payload(meta), path)
