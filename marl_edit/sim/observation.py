"""highway-env's ``Kinematics`` observation, computed batched from our state.

Layout ``[B, V, F]``: row 0 the ego, then the ``V - 1`` closest vehicles (and obstacles) within
``PERCEPTION_DISTANCE``, sorted by |arc-length distance| along the ego's lane, not behind by more
than 2 ego lengths (``see_behind=False``); relative x, y, vx, vy (``absolute=False``); each feature
mapped from its range to [-1, 1] and clipped (``normalize=True, clip=True``); missing rows zero.
Defaults equal highway-env's ``KinematicObservation`` defaults.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.geometry import lanes as L
from marl_edit.sim.bicycle import MAX_SPEED

PERCEPTION_DISTANCE = 5.0 * MAX_SPEED
"""highway-env ``AbstractEnv.PERCEPTION_DISTANCE`` [m]."""
DEFAULT_LANE_WIDTH = 4.0
"""highway-env ``AbstractLane.DEFAULT_WIDTH`` used in the y normalisation range [m]."""
SEE_BEHIND_LENGTH = 5.0
"""highway-env ``Vehicle.LENGTH`` used by the see-behind filter [m]."""
FEATURES = ("presence", "x", "y", "vx", "vy")
KNOWN_FEATURES = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h")


@dataclasses.dataclass(frozen=True)
class KinematicsConfig:
    """Mirror of highway-env's observation config ``{"type": "Kinematics", ...}``."""

    vehicles_count: int = 5
    features: tuple[str, ...] = FEATURES
    features_range: tuple[tuple[str, float, float], ...] | None = None
    """(feature, low, high) triples; None = highway-env's defaults from the road."""
    absolute: bool = False
    normalize: bool = True
    clip: bool = True
    see_behind: bool = False
    include_obstacles: bool = True

    def __post_init__(self):
        unknown = [f for f in self.features if f not in KNOWN_FEATURES]
        if unknown:
            raise ValueError(
                f"KinematicsConfig.features: unknown feature {unknown[0]!r}; known: {KNOWN_FEATURES}"
            )
        if self.vehicles_count < 1:
            raise ValueError(
                f"KinematicsConfig.vehicles_count must be >= 1, got {self.vehicles_count}"
            )


def kinematics_observation(
    geom: L.LaneGeometry,
    ego_state: torch.Tensor,
    ego_lane: torch.Tensor,
    n_side_lanes: torch.Tensor,
    other_state: torch.Tensor,
    other_valid: torch.Tensor,
    cfg: KinematicsConfig = KinematicsConfig(),
    other_is_vehicle: torch.Tensor | None = None,
    coords: L.LaneCoords | None = None,
) -> torch.Tensor:
    """ego_state [B, 4], ego_lane [B], n_side_lanes [B], other_state [B, C, 4] (agents, then
    obstacles with speed 0), other_valid [B, C], other_is_vehicle [B, C] (obstacles always obey
    the behind filter); ``coords``: the ego's then the others' coordinates on every lane where
    already known (:func:`~marl_edit.geometry.lanes.project_points`, [B, L, 1 + C]).
    Returns [B, V, F] float.
    """
    B = ego_state.shape[0]
    rel = other_state[..., :2] - ego_state[:, None, :2]
    dist = rel.norm(dim=-1)
    if coords is not None:
        s_all = coords.rows(ego_lane[:, None])[0]  # [B, 1, 1 + C]
        s, s_ego = s_all[..., 1:], s_all[..., :1]
    else:
        s, _ = L.project_many(geom, ego_lane[:, None], other_state[..., :2])
        s_ego, _ = L.project_many(geom, ego_lane[:, None], ego_state[:, None, :2])
    lane_dist = (s - s_ego)[:, 0]  # [B, C]
    ok = other_valid & (dist < PERCEPTION_DISTANCE)
    not_behind = lane_dist > -2 * SEE_BEHIND_LENGTH
    if other_is_vehicle is None:
        other_is_vehicle = torch.ones_like(other_valid)
    if not cfg.include_obstacles:
        ok = ok & other_is_vehicle
    behind_filter = not_behind if not cfg.see_behind else (not_behind | other_is_vehicle)
    ok = ok & behind_filter
    key = torch.where(ok, lane_dist.abs(), torch.full_like(lane_dist, torch.inf))
    k = min(cfg.vehicles_count - 1, key.shape[1])
    order = torch.sort(key, dim=1, stable=True).indices[:, :k]
    chosen_ok = ok.gather(1, order)
    sel = other_state.gather(1, order[..., None].expand(B, k, 4))

    def rows(state):
        yaw, v = state[..., 2], state[..., 3]
        feats = {
            "presence": torch.ones_like(v),
            "x": state[..., 0],
            "y": state[..., 1],
            "vx": v * torch.cos(yaw),
            "vy": v * torch.sin(yaw),
            "heading": yaw,
            "cos_h": torch.cos(yaw),
            "sin_h": torch.sin(yaw),
        }
        return feats

    ego = rows(ego_state[:, None])
    oth = rows(sel)
    if not cfg.absolute:
        for f in ("x", "y", "vx", "vy"):
            oth[f] = oth[f] - ego[f]
    ranges = _ranges(cfg, n_side_lanes, ego_state)
    cols = []
    for f in cfg.features:
        col = torch.cat([ego[f], oth[f]], 1)
        if cfg.normalize and f in ranges:
            lo, hi = ranges[f]
            col = -1 + 2 * (col - lo) / (hi - lo)  # utils.lmap(v, [lo, hi], [-1, 1])
            if cfg.clip:
                col = torch.clamp(col, -1, 1)
        cols.append(col)
    obs = torch.stack(cols, -1)  # [B, 1 + k, F]
    present = torch.cat([torch.ones_like(chosen_ok[:, :1]), chosen_ok], 1)
    obs = obs * present[..., None]
    if obs.shape[1] < cfg.vehicles_count:
        pad = torch.zeros(
            B, cfg.vehicles_count - obs.shape[1], obs.shape[2], dtype=obs.dtype, device=obs.device
        )
        obs = torch.cat([obs, pad], 1)
    return obs


def _ranges(cfg: KinematicsConfig, n_side_lanes: torch.Tensor, like: torch.Tensor) -> dict:
    if cfg.features_range is not None:
        return {f: (lo, hi) for f, lo, hi in cfg.features_range}
    y = DEFAULT_LANE_WIDTH * n_side_lanes.to(like.dtype)[:, None]
    return {
        "x": (-5.0 * MAX_SPEED, 5.0 * MAX_SPEED),
        "y": (-y, y),
        "vx": (-2 * MAX_SPEED, 2 * MAX_SPEED),
        "vy": (-2 * MAX_SPEED, 2 * MAX_SPEED),
    }
