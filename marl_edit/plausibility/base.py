"""The plausibility-model contract, shared maths, and the model file format.

Every model implements :class:`PlausibilityModel`:

- ``score(scenario, agent_index) -> Tensor[B]``: how implausible the agent's future steps
  t_now + 1 .. t_now + H are given its history and the scene (higher = less plausible), for a
  Scenario batch in any frame (the model moves everything to the agent's frame at t_now itself).
  Invalid future steps are masked out; a scenario with fewer future steps scores what exists.
  Rows with no valid future displacement score 0.
- ``sample(scenario, agent_index, z=None, generator=None) -> Tensor[B, H, 4]``: a new future
  (x, y, yaw, speed) for the agent in the scenario's frame; yaw follows the path direction,
  speed = |displacement| / dt.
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
"""

from __future__ import annotations

import abc
import enum
import math
import os
import tempfile
from pathlib import Path
from typing import ClassVar

import torch
from torch import nn

from marl_edit.plausibility.features import AgentFeatures, FeatureConfig, extract, unrotate
from marl_edit.plausibility.normalizer import NormalizerError, PiecewiseNormalizer
from marl_edit.scenario import Scenario

MODEL_FORMAT = "marl_edit.plausibility_model"
MODEL_VERSION = 1
MIN_MOVE = 0.02
"""Displacements shorter than this [m per step] keep the previous yaw in :meth:`sample`."""
LOG_2PI = math.log(2.0 * math.pi)


class ModelKind(enum.Enum):
    CVAE = "cvae"
    AR = "ar"


class PlausibilityError(ValueError):
    """A model file or checkpoint is malformed; the message names the file and the field."""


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
    step = disp.norm(dim=-1)
    yaw_raw = torch.atan2(d_w[..., 1], d_w[..., 0])
    H = disp.shape[1]
    t = torch.arange(H, device=disp.device).expand_as(step)
    last = torch.where(step >= min_move, t, torch.full_like(t, -1)).cummax(1).values
    yaw = torch.where(
        last >= 0, yaw_raw.gather(1, last.clamp(min=0)), origin[:, 2:3].expand_as(step)
    )
    return torch.cat([xy, yaw[..., None], (step / dt)[..., None]], -1)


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

    # -- public API
    def score(self, scenario: Scenario, agent_index: int | torch.Tensor) -> torch.Tensor:
        """Implausibility of each agent's future (higher = less plausible) [nats]. Shape: [B]."""
        return self.score_features(self.features(scenario, agent_index))

    def sample(
        self,
        scenario: Scenario,
        agent_index: int | torch.Tensor,
        z: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """A new future (x, y, yaw, speed) per scenario, scenario frame. Shape: [B, H, 4]."""
        f = self.features(scenario, agent_index)
        disp = self.sample_features(f, z=z, generator=generator)
        return displacements_to_states(disp, f.origin, f.dt)

    def reward(self, scenario: Scenario, agent_index: int | torch.Tensor) -> torch.Tensor:
        """Normalised plausibility reward in [0, 1] (1 = as plausible as the best real data)."""
        if self.normalizer is None:
            raise PlausibilityError(f"{type(self).__name__}: no normaliser fitted")
        return self.normalizer(self.score(scenario, agent_index))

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
        """Write the model file atomically (temp file + os.replace)."""
        return atomic_save(self.to_payload(meta), path)


def atomic_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save`` to a temp file in the same folder, then ``os.replace`` onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def model_classes() -> dict[ModelKind, tuple[type, type]]:
    """kind -> (model class, config class)."""
    from marl_edit.plausibility.autoregressive import ARConfig, ARModel
    from marl_edit.plausibility.cvae import CVAE, CVAEConfig

    return {ModelKind.CVAE: (CVAE, CVAEConfig), ModelKind.AR: (ARModel, ARConfig)}


def read_payload(path: str | os.PathLike) -> dict:
    """``torch.load(weights_only=True)`` with errors naming the file."""
    path = Path(path)
    if not path.is_file():
        raise PlausibilityError(f"{path}: no such model file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # unpickling errors come in many types
        raise PlausibilityError(
            f"{path}: not a readable torch file ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(payload, dict):
        raise PlausibilityError(f"{path}: top level must be a dict, got {type(payload).__name__}")
    return payload


def model_from_payload(payload: dict, source: str) -> PlausibilityModel:
    """Rebuild a model from :meth:`PlausibilityModel.to_payload` data; errors name the field."""
    from marl_edit.config import ConfigError, build

    where = f"{source}: "
    if payload.get("format") != MODEL_FORMAT:
        raise PlausibilityError(
            f"{where}field 'format' must be {MODEL_FORMAT!r}, got {payload.get('format')!r}"
        )
    if payload.get("version") != MODEL_VERSION:
        raise PlausibilityError(
            f"{where}field 'version' must be {MODEL_VERSION}, got {payload.get('version')!r}"
        )
    try:
        kind = ModelKind(payload.get("kind"))
    except ValueError:
        known = ", ".join(repr(k.value) for k in ModelKind)
        raise PlausibilityError(
            f"{where}field 'kind' is {payload.get('kind')!r}; expected one of {known}"
        ) from None
    cls, cfg_cls = model_classes()[kind]
    cfg_data = payload.get("config")
    if not isinstance(cfg_data, dict):
        raise PlausibilityError(f"{where}field 'config' must be a mapping")
    try:
        cfg = build(cfg_cls, cfg_data, "config")
    except ConfigError as e:
        raise PlausibilityError(f"{where}{e}") from None
    model = cls(cfg)
    state = payload.get("state_dict")
    if not isinstance(state, dict):
        raise PlausibilityError(f"{where}field 'state_dict' must be a mapping of tensors")
    expected = model.state_dict()
    for name, ref in expected.items():
        if name not in state:
            raise PlausibilityError(f"{where}field 'state_dict.{name}' is missing")
        v = state[name]
        if not isinstance(v, torch.Tensor) or v.shape != ref.shape:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise PlausibilityError(
                f"{where}field 'state_dict.{name}' has shape {got}, expected {tuple(ref.shape)}"
            )
        if not torch.isfinite(v).all():
            raise PlausibilityError(f"{where}field 'state_dict.{name}' holds non-finite values")
    extra = sorted(set(state) - set(expected))
    if extra:
        raise PlausibilityError(
            f"{where}field 'state_dict.{extra[0]}' is unknown to {cls.__name__}"
        )
    model.load_state_dict(state)
    norm = payload.get("normalizer")
    if norm is not None:
        try:
            model.normalizer = PiecewiseNormalizer.from_dict(norm, source=f"{source} [normalizer]")
        except NormalizerError as e:
            raise PlausibilityError(str(e)) from None
    model.eval()
    return model


def load_model(path: str | os.PathLike) -> PlausibilityModel:
    """Load a model file written by :meth:`PlausibilityModel.save` (``weights_only=True``)."""
    return model_from_payload(read_payload(path), str(path))


ASSETS = Path(__file__).resolve().parents[1] / "assets"
DEFAULT_FILES = {ModelKind.CVAE: "plausibility_cvae.pt", ModelKind.AR: "plausibility_ar.pt"}


def default_model_path(kind: ModelKind | str) -> Path:
    """Path of a shipped default model in ``marl_edit/assets``."""
    return ASSETS / DEFAULT_FILES[ModelKind(kind)]


def load_default(kind: ModelKind | str = ModelKind.CVAE) -> PlausibilityModel:
    """The shipped default model of ``kind`` ("cvae" or "ar"), trained on NGSIM train/."""
    return load_model(default_model_path(kind))
