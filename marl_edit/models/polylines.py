"""The editor's observation dict -> VectorNet polylines in the AV-centric frame.

Input: a plain mapping of tensors with the keys of ``EditorCore.observation`` (the same dict
lives inside an rsl-rl TensorDict): ``agent_xy`` [B, N, T, 2], ``agent_yaw`` [B, N, T],
``agent_speed`` [B, N, T], ``agent_valid`` [B, N, T], ``agent_size`` [B, N, 2], ``agent_type``
[B, N], ``lane_xy`` [B, L, P, 2], ``lane_valid`` [B, L, P], ``lane_width`` [B, L],
``region_box`` [B, R, 5] (x, y, yaw, length, width), ``region_valid`` [B, R], ``t_now`` [B]
(long). Other keys (masks, edit count) are ignored.

Frame: everything is moved into the AV's frame at ``t_now`` (agent 0's position and heading,
``geometry.to_local``) and metres are multiplied by ``PolylineConfig.scale``; a rotation plus
translation of the whole scene therefore changes no vector (up to float rounding).

Polylines (one per agent slot, lane and region slot; agents first, so polyline ``i < N`` is
agent slot ``i``), each a set of vectors with F = :data:`FEATURES` columns::

    0:2  start (x, y) * scale           2:4  end (x, y) * scale
    4    speed / speed_scale            5:7  sin, cos of the heading relative to the AV
    7:9  size: agents (length, width) / size_scale; lanes (width, 0); regions (length, width)
    9:15 type one-hot: lane, region, AV, vehicle, vulnerable road user, static / other
    15   time (t - t_now) * dt / time_scale (0 for lanes and regions)

- agent vectors: one per valid step t, from the position at t-1 (if valid, else at t) to the
  position at t. ``AgentWindow.HISTORY`` (the default) keeps steps t <= t_now only, so nothing
  of the future leaks (the forecasting task); ``AgentWindow.FULL`` keeps the whole window (the
  editor, whose edits change the future: the time column tells past from future).
- lane vectors: point i to point i + ``lane_stride`` (the last one to the lane's last valid
  point) of the centreline; the width in the size column.
- region vectors: the four edges of the box (``geometry.box_corners``).

Imports only ``geometry`` and ``config`` (no ``env``: layering).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int, check_number
from marl_edit.geometry import box_corners, rotate

FEATURES = 16
"""Columns of a vector (module docstring)."""
TYPE_COLUMN = 9
"""First column of the type one-hot."""


class PolylineType(enum.IntEnum):
    """Type one-hot index of a polyline (column ``TYPE_COLUMN + value``)."""

    LANE = 0
    REGION = 1
    AV = 2
    VEHICLE = 3
    VULNERABLE = 4
    OTHER = 5


class AgentWindow(enum.Enum):
    """Which steps of an agent's track become its vectors."""

    HISTORY = "history"
    """Steps t <= t_now only (no future leak; forecasting)."""
    FULL = "full"
    """The whole window (the editor's view of the edited futures)."""


# AgentType codes (marl_edit.scenario.AgentType): CAR..MOTORCYCLE vehicles, BICYCLE, PEDESTRIAN
_VEHICLE_MAX, _VULNERABLE_MAX = 3, 5


@dataclasses.dataclass(frozen=True)
class PolylineConfig:
    """How the observation becomes vectors."""

    agent_window: AgentWindow = AgentWindow.HISTORY
    """history (steps <= t_now) or full (the whole window)."""
    scale: float = 1.0 / 50.0
    """Metres -> network units for positions [1/m]."""
    speed_scale: float = 30.0
    """Speeds are divided by this [m/s]."""
    size_scale: float = 10.0
    """Sizes and widths are divided by this [m]."""
    time_scale: float = 5.0
    """Times relative to now are divided by this [s]."""
    dt: float = 0.1
    """Step length of the observation [s]."""
    lane_stride: int = 2
    """Centreline points per lane vector."""

    def __post_init__(self):
        for name in ("scale", "speed_scale", "size_scale", "time_scale", "dt"):
            check_number(f"PolylineConfig.{name}", getattr(self, name), low=0.0)
        check_int("PolylineConfig.lane_stride", self.lane_stride, 1)
        if not isinstance(self.agent_window, AgentWindow):
            raise ConfigError(
                f"PolylineConfig.agent_window must be an AgentWindow, got {self.agent_window!r}"
            )


@dataclasses.dataclass(frozen=True)
class PolylineGroup:
    """Polylines of one kind. ``vectors`` [B, M, V, FEATURES], ``valid`` [B, M, V] (bool)."""

    vectors: torch.Tensor
    valid: torch.Tensor

    @property
    def polyline_valid(self) -> torch.Tensor:
        """[B, M]: polylines with at least one valid vector."""
        return self.valid.any(-1)


@dataclasses.dataclass(frozen=True)
class Polylines:
    """The scene as polylines: agents [B, N, T', F], lanes [B, L, V, F], regions [B, R, 4, F]."""

    agents: PolylineGroup
    lanes: PolylineGroup
    regions: PolylineGroup

    @property
    def groups(self) -> tuple[PolylineGroup, PolylineGroup, PolylineGroup]:
        return (self.agents, self.lanes, self.regions)


def _one_hot(kind: torch.Tensor) -> torch.Tensor:
    """[...] long -> [..., 6] float one-hot of PolylineType."""
    return torch.nn.functional.one_hot(kind, len(PolylineType))


def _av_pose(obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(xy [B, 2], yaw [B]) of agent 0 at t_now."""
    xy, yaw = obs["agent_xy"], obs["agent_yaw"]
    B, _, T = yaw.shape
    t = obs["t_now"].to(device=yaw.device, dtype=torch.long).reshape(B).clamp(0, T - 1)
    rows = torch.arange(B, device=yaw.device)
    return xy[rows, 0, t], yaw[rows, 0, t]


def _agent_vectors(obs, cfg: PolylineConfig, origin, c, s, dtype) -> PolylineGroup:
    xy = obs["agent_xy"].to(dtype)
    yaw = obs["agent_yaw"].to(dtype)
    speed = obs["agent_speed"].to(dtype)
    valid = obs["agent_valid"].bool()
    B, N, T = valid.shape
    steps = torch.arange(T, device=valid.device)
    t_now = obs["t_now"].to(device=valid.device, dtype=torch.long).reshape(B, 1, 1)
    if cfg.agent_window is AgentWindow.HISTORY:
        valid = valid & (steps <= t_now)
    local = rotate(xy - origin[:, None, None], c[:, None, None], s[:, None, None]) * cfg.scale
    prev_ok = torch.cat([torch.zeros_like(valid[..., :1]), valid[..., :-1]], -1)
    prev = torch.cat([local[..., :1, :], local[..., :-1, :]], -2)
    start = torch.where(prev_ok[..., None], prev, local)
    rel = yaw - torch.atan2(s, c)[:, None, None]
    kind = torch.where(
        obs["agent_type"] <= _VEHICLE_MAX,
        int(PolylineType.VEHICLE),
        torch.where(
            obs["agent_type"] <= _VULNERABLE_MAX,
            int(PolylineType.VULNERABLE),
            int(PolylineType.OTHER),
        ),
    ).to(valid.device)
    kind[:, 0] = int(PolylineType.AV)
    size = obs["agent_size"].to(dtype) / cfg.size_scale
    time = ((steps - t_now) * (cfg.dt / cfg.time_scale)).to(dtype)
    feats = torch.cat(
        [
            start,
            local,
            (speed / cfg.speed_scale)[..., None],
            torch.sin(rel)[..., None],
            torch.cos(rel)[..., None],
            size[:, :, None].expand(B, N, T, 2),
            _one_hot(kind)[:, :, None].expand(B, N, T, len(PolylineType)).to(dtype),
            time.expand(B, N, T)[..., None],
        ],
        -1,
    )
    return PolylineGroup(torch.where(valid[..., None], feats, 0.0), valid)


def _lane_vectors(obs, cfg: PolylineConfig, origin, c, s, dtype) -> PolylineGroup:
    xy = obs["lane_xy"].to(dtype)
    valid = obs["lane_valid"].bool()
    B, L, P = valid.shape
    local = rotate(xy - origin[:, None, None], c[:, None, None], s[:, None, None]) * cfg.scale
    idx = torch.arange(0, P, cfg.lane_stride, device=valid.device)
    # the last valid point of each lane (validity is any pattern; the highest valid index)
    pos = torch.arange(P, device=valid.device).expand(B, L, P)
    last = torch.where(valid, pos, -1).amax(-1, keepdim=True)  # [B, L, 1]
    end_idx = torch.minimum(idx + cfg.lane_stride, last.clamp(min=0))  # [B, L, V]
    V = idx.numel()
    start = local[:, :, idx]
    end = torch.gather(local, 2, end_idx[..., None].expand(B, L, V, 2))
    vvalid = valid[:, :, idx] & (idx < last)
    width = obs["lane_width"].to(dtype)[:, :, None, None].expand(B, L, V, 1) / cfg.size_scale
    kind = _one_hot(torch.full((1,), int(PolylineType.LANE), device=valid.device)).to(dtype)
    zeros = torch.zeros(B, L, V, 1, dtype=dtype, device=valid.device)
    feats = torch.cat(
        [
            start,
            end,
            zeros,  # speed
            zeros,  # sin
            zeros,  # cos
            width,
            zeros,
            kind.expand(B, L, V, len(PolylineType)),
            zeros,  # time
        ],
        -1,
    )
    return PolylineGroup(torch.where(vvalid[..., None], feats, 0.0), vvalid)


def _region_vectors(obs, cfg: PolylineConfig, origin, c, s, dtype) -> PolylineGroup:
    box = obs["region_box"].to(dtype)
    valid = obs["region_valid"].bool()
    B, R = valid.shape
    corners = box_corners(box)  # [B, R, 4, 2]
    local = rotate(corners - origin[:, None, None], c[:, None, None], s[:, None, None]) * cfg.scale
    end = torch.roll(local, -1, dims=2)
    rel = box[..., 2] - torch.atan2(s, c)[:, None]
    size = box[..., 3:5] / cfg.size_scale
    kind = _one_hot(torch.full((1,), int(PolylineType.REGION), device=valid.device)).to(dtype)
    zeros = torch.zeros(B, R, 4, 1, dtype=dtype, device=valid.device)
    feats = torch.cat(
        [
            local,
            end,
            zeros,
            torch.sin(rel)[:, :, None, None].expand(B, R, 4, 1),
            torch.cos(rel)[:, :, None, None].expand(B, R, 4, 1),
            size[:, :, None].expand(B, R, 4, 2),
            kind.expand(B, R, 4, len(PolylineType)),
            zeros,
        ],
        -1,
    )
    vvalid = valid[:, :, None].expand(B, R, 4)
    return PolylineGroup(torch.where(vvalid[..., None], feats, 0.0), vvalid)


def scene_polylines(
    obs: Mapping[str, torch.Tensor], cfg: PolylineConfig = PolylineConfig(), dtype=torch.float32
) -> Polylines:
    """The observation ``obs`` as AV-centric polylines (module docstring); on ``obs``'s device.

    Padding-safe: invalid steps, points and slots give all-zero vectors marked invalid.
    """
    origin, yaw = _av_pose(obs)
    origin, yaw = origin.to(dtype), yaw.to(dtype)
    c, s = torch.cos(yaw), torch.sin(yaw)
    return Polylines(
        agents=_agent_vectors(obs, cfg, origin, c, s, dtype),
        lanes=_lane_vectors(obs, cfg, origin, c, s, dtype),
        regions=_region_vectors(obs, cfg, origin, c, s, dtype),
    )


SCENE_KEYS = (
    "agent_xy",
    "agent_yaw",
    "agent_speed",
    "agent_valid",
    "agent_size",
    "agent_type",
    "lane_xy",
    "lane_valid",
    "lane_width",
    "region_box",
    "region_valid",
)
"""The scene keys of the editor's observation (``EditorCore.observation``) the encoder reads."""
OBSERVATION_KEYS = (*SCENE_KEYS, "meta_mask", "agent_mask", "edit_count", "t_now")
"""Every key of the editor's observation, in the order the flat ``"policy"`` vector takes them:
the one schema of the env (which builds it) and the models (which read it)."""
AGENT_TIME_KEYS = ("agent_xy", "agent_yaw", "agent_speed", "agent_valid")


def history_view(obs: Mapping[str, torch.Tensor], cfg: PolylineConfig) -> dict[str, torch.Tensor]:
    """``obs`` without the agent steps after the batch's latest t_now when ``cfg`` reads history
    only (the encoder ignores them then: the same output, a fifth of the vectors on a 1 s + 5 s
    window). One host read of ``t_now``."""
    out = dict(obs)
    if cfg.agent_window is not AgentWindow.HISTORY:
        return out
    t = int(obs["t_now"].max()) + 1
    for k in AGENT_TIME_KEYS:
        out[k] = obs[k][:, :, :t]
    return out
