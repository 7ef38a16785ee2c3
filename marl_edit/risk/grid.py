"""Grid anchors: lane keep / change left / change right x constant-acceleration profiles.

Kinematically feasible: each one is rolled out with the kinematic bicycle
(:func:`~marl_edit.sim.bicycle.bicycle_step`) steered by highway-env's lateral controller
(:func:`~marl_edit.sim.controllers.steering_control`) along the actual lane polylines of each
scenario, batched over the B scenarios and M anchors (the only Python loop is over time).

A lane change towards a neighbour lane that does not exist is still rolled out, towards a
*virtual* lane: the AV's current lane shifted by one lane width off the road on that side. The
anchor is marked ``exists = False`` (the risk model neither counts it nor calls it safe), and its
trajectory leaves the drivable area by construction, so it is unsafe even to a reader that ignores
the mask.
"""

from __future__ import annotations

import dataclasses
import enum

import torch

from marl_edit.geometry import lanes as L
from marl_edit.risk.anchors import Anchors, av_start
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim.bicycle import MAX_SPEED, bicycle_step

__all__ = ["GridAnchorConfig", "Lateral", "grid_anchors", "virtual_lane_scenario"]


class Lateral(enum.IntEnum):
    """Lateral manoeuvre of a grid anchor."""

    KEEP = 0
    LEFT = 1
    RIGHT = 2


@dataclasses.dataclass(frozen=True)
class GridAnchorConfig:
    """Grid anchors = ``lateral`` x ``accelerations`` (lateral-major order)."""

    lateral: tuple[Lateral, ...] = (Lateral.KEEP, Lateral.LEFT, Lateral.RIGHT)
    """Lateral options; anchor m has lateral option m // len(accelerations)."""
    accelerations: tuple[float, ...] = (-4.0, 0.0, 2.0)
    """Constant longitudinal accelerations [m/s^2]: brake, hold, accelerate."""
    horizon: int = 50
    """Future steps H (5 s at dt = 0.1 s)."""
    max_speed: float = MAX_SPEED
    """Speed cap of the accelerating profiles [m/s] (speed is also clamped at 0)."""

    def __post_init__(self):
        lat = tuple(Lateral(x) for x in self.lateral)
        object.__setattr__(self, "lateral", lat)
        object.__setattr__(self, "accelerations", tuple(float(a) for a in self.accelerations))
        if not lat or not self.accelerations:
            raise ValueError("GridAnchorConfig: lateral and accelerations must be non-empty")
        if len(set(lat)) != len(lat):
            raise ValueError(f"GridAnchorConfig.lateral has duplicates: {lat}")
        if self.horizon < 1:
            raise ValueError(f"GridAnchorConfig.horizon must be >= 1, got {self.horizon}")
        if not self.max_speed > 0:
            raise ValueError(f"GridAnchorConfig.max_speed must be > 0, got {self.max_speed}")

    @property
    def num_anchors(self) -> int:
        return len(self.lateral) * len(self.accelerations)

    @property
    def names(self) -> tuple[str, ...]:
        """``"keep:-4.0"``, ``"left:+2.0"``, ... in anchor order."""
        return tuple(
            f"{lat.name.lower()}:{a:+.1f}" for lat in self.lateral for a in self.accelerations
        )


def _point_normals(sc: Scenario) -> torch.Tensor:
    """Unit lateral normals (-sin h, cos h) at each polyline point, h the mean heading of the
    adjacent real segments (driver's right in the y-right frame). Shape: [B, L, P, 2]."""
    xy, pv = sc.lane_xy, sc.lane_valid
    seg = xy[:, :, 1:] - xy[:, :, :-1]
    seg_valid = (pv[:, :, 1:] & pv[:, :, :-1])[..., None]
    d = seg / seg.norm(dim=-1, keepdim=True).clamp(min=1e-9) * seg_valid  # [B, L, Q, 2]
    zero = torch.zeros_like(d[:, :, :1])
    tangent = torch.cat([zero, d], 2) + torch.cat([d, zero], 2)  # previous + next segment
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return torch.stack([-tangent[..., 1], tangent[..., 0]], -1)


def virtual_lane_scenario(sc: Scenario) -> Scenario:
    """The scenario's lanes plus two shifted copies of every lane, as lane-following targets.

    Lane ``i < L`` is the real lane; ``L + i`` is lane i shifted one lane width to the driver's
    left (towards -lat), ``2 L + i`` one width to the right (each point moved along the mean
    normal of its two segments). The copies keep the lane's width, speed limit and successors
    (shifted the same way); the left copy's right neighbour and the right copy's left neighbour
    are the real lane, whose own neighbours are unchanged. Only the lane fields are replaced.
    Shape: lanes [B, L, ...] -> [B, 3 L, ...].
    """
    n = sc.num_lanes
    shift = (sc.lane_width[:, :, None, None] * _point_normals(sc)) * sc.lane_valid[..., None]
    xy = torch.cat([sc.lane_xy, sc.lane_xy - shift, sc.lane_xy + shift], 1)

    def moved(idx: torch.Tensor, k: int) -> torch.Tensor:
        return torch.where(idx >= 0, idx + k * n, idx)

    ids = torch.arange(n, device=sc.device).expand(sc.batch_size, n)
    none = torch.full_like(ids, -1)
    return sc.replace(
        lane_xy=xy,
        lane_valid=sc.lane_valid.repeat(1, 3, 1),
        lane_width=sc.lane_width.repeat(1, 3),
        lane_speed_limit=sc.lane_speed_limit.repeat(1, 3),
        lane_left=torch.cat([sc.lane_left, none, ids], 1),
        lane_right=torch.cat([sc.lane_right, ids, none], 1),
        lane_succ=torch.cat([sc.lane_succ, moved(sc.lane_succ, 1), moved(sc.lane_succ, 2)], 1),
    )


def constant_accel_command(
    speed: torch.Tensor, accel: torch.Tensor, dt: float, max_speed: float
) -> torch.Tensor:
    """Acceleration that follows ``accel`` while keeping the next speed in [0, max_speed].

    a_cmd = clip(a, -v / dt, (v_max - v) / dt), the bounds relaxed to 0 where v is already
    outside [0, v_max] (hold, never jump back). Shape: broadcast of speed and accel.
    """
    lo = torch.clamp(-speed / dt, max=0.0)
    hi = torch.clamp((max_speed - speed) / dt, min=0.0)
    return torch.minimum(torch.maximum(accel, lo), hi)


def grid_anchors(
    scenario: Scenario,
    config: GridAnchorConfig = GridAnchorConfig(),
    *,
    geometry: L.LaneGeometry | None = None,
    ego_lane: torch.Tensor | None = None,
) -> Anchors:
    """Roll out the grid anchors of the AV (agent 0) from its state at ``t_now``.

    Each anchor follows a target lane (the AV's lane at t_now, its ``lane_left`` or ``lane_right``,
    or a virtual lane one width off the road where that neighbour is missing) with highway-env's
    steering controller, switching to the lane's first successor near its end (``follow_road``),
    and applies its constant acceleration (speed clamped to [0, max_speed]) through the kinematic
    bicycle. ``geometry`` (of :func:`virtual_lane_scenario`) and ``ego_lane`` [B] (the AV's lane,
    default: :func:`~marl_edit.geometry.lanes.closest_lane` with heading) may be passed to skip their
    computation.

    Returns :class:`Anchors` with state [B, M, H + 1, 4], M = len(lateral) * len(accelerations).
    """
    sc = scenario
    b, n_lanes = sc.batch_size, sc.num_lanes
    dev, dtype = sc.device, sc.dtype
    n_lat, n_lon = len(config.lateral), len(config.accelerations)
    m = n_lat * n_lon
    start = av_start(sc, "grid_anchors")  # [B, 4]
    if ego_lane is None:
        real = L.LaneGeometry.from_scenario(sc)
        ego_lane = L.closest_lane(real, start[:, None, :2], start[:, None, 2])[:, 0]
    if geometry is None:
        geometry = L.LaneGeometry.from_scenario(virtual_lane_scenario(sc))
    if geometry.lane_length.shape[1] != 3 * n_lanes:
        raise ValueError(
            "grid_anchors: geometry must be built from virtual_lane_scenario(scenario) "
            f"({3 * n_lanes} lanes), got {geometry.lane_length.shape[1]} lanes"
        )

    left = L.gather_lane(sc.lane_left, ego_lane[:, None])[:, 0]
    right = L.gather_lane(sc.lane_right, ego_lane[:, None])[:, 0]
    targets, exists = [], []
    for lat in config.lateral:
        if lat == Lateral.KEEP:
            tgt, ok = ego_lane, torch.ones_like(ego_lane, dtype=torch.bool)
        elif lat == Lateral.LEFT:
            tgt, ok = torch.where(left >= 0, left, ego_lane + n_lanes), left >= 0
        else:
            tgt, ok = torch.where(right >= 0, right, ego_lane + 2 * n_lanes), right >= 0
        targets += [tgt] * n_lon
        exists += [ok] * n_lon
    target = torch.stack(targets, 1)  # [B, M]
    exists_t = torch.stack(exists, 1)
    accel = torch.tensor(config.accelerations, dtype=dtype, device=dev).repeat(n_lat)  # [M]
    accel = accel.expand(b, m)

    succ = torch.cat(  # successors of real and virtual lanes, as in virtual_lane_scenario
        [sc.lane_succ]
        + [
            torch.where(sc.lane_succ >= 0, sc.lane_succ + k * n_lanes, sc.lane_succ) for k in (1, 2)
        ],
        1,
    )
    state = start[:, None, :].expand(b, m, 4).contiguous()
    lane = target
    out = [state]
    has_succ = bool((sc.lane_succ >= 0).any())  # one sync; a straight highway has none
    for _ in range(config.horizon):
        if has_succ:
            lane = C.follow_road(geometry, succ, lane, state[..., :2])
        steer = C.steering_control(geometry, lane, state)
        acc = constant_accel_command(state[..., 3], accel, sc.dt, config.max_speed)
        state = bicycle_step(state, acc, steer, sc.dt)
        out.append(state)
    return Anchors(
        state=torch.stack(out, 2),
        exists=exists_t,
        names=config.names,
        dt=sc.dt,
        target_lane=target,
    )
