"""Batched port of highway-env's low-level controllers and discrete meta-actions.

``ControlledVehicle.steering_control`` / ``speed_control`` and ``MDPVehicle.act``, following our
lane polylines instead of highway-env's analytic lanes. All functions act on ``[B, K]`` controlled
vehicles at once.
"""

from __future__ import annotations

import dataclasses
import enum

import torch

from marl_edit.geometry import lanes as L
from marl_edit.geometry.angles import wrap_angle
from marl_edit.sim.bicycle import HALF_LENGTH, MAX_STEER, steer_for_slip

TAU_ACC = 0.6
"""Speed-controller time constant [s]."""
TAU_HEADING = 0.2
"""Heading-controller time constant [s]."""
TAU_LATERAL = 0.6
"""Lateral-position controller time constant [s]."""
TAU_PURSUIT = 0.5 * TAU_HEADING
"""Look-ahead time for the lane heading [s]."""
KP_A = 1 / TAU_ACC
KP_HEADING = 1 / TAU_HEADING
KP_LATERAL = 1 / TAU_LATERAL
VEHICLE_LENGTH = 5.0
"""highway-env ``AbstractLane.VEHICLE_LENGTH`` used by ``after_end``/``is_reachable_from`` [m]."""
DEFAULT_TARGET_SPEEDS = (20.0, 25.0, 30.0)
"""highway-env ``MDPVehicle.DEFAULT_TARGET_SPEEDS`` [m/s]."""


class MetaAction(enum.IntEnum):
    """highway-env ``DiscreteMetaAction.ACTIONS_ALL`` indices."""

    LANE_LEFT = 0
    IDLE = 1
    LANE_RIGHT = 2
    FASTER = 3
    SLOWER = 4


def not_zero(x: torch.Tensor, eps: float = 1e-2) -> torch.Tensor:
    """highway-env ``utils.not_zero``: x if |x| > eps else +-eps (sign of x, + at 0)."""
    return torch.where(
        x.abs() > eps, x, torch.where(x >= 0, torch.full_like(x, eps), torch.full_like(x, -eps))
    )


def speed_control(speed: torch.Tensor, target_speed: torch.Tensor) -> torch.Tensor:
    """a = KP_A (v* - v) [m/s^2]."""
    return KP_A * (target_speed - speed)


def steering_control(
    geom: L.LaneGeometry,
    target_lane: torch.Tensor,
    state: torch.Tensor,
    coords: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """highway-env's cascaded lateral controller on the target lane. state [B, K, 4] -> steer [B, K].

    lat_speed_cmd = -KP_LAT * lat;  psi_cmd = asin(clip(lat_speed_cmd / v, -1, 1))
    psi_ref = h(s + v TAU_PURSUIT) + clip(psi_cmd, -pi/4, pi/4)
    psi_dot_cmd = KP_HEADING * wrap(psi_ref - psi)
    beta = asin(clip(l/2 / v * psi_dot_cmd, -1, 1));  delta = atan(2 tan beta), clipped
    """
    xy, yaw, v = state[..., :2], state[..., 2], state[..., 3]
    s, lat = coords if coords is not None else L.project(geom, target_lane, xy)[:2]
    future_heading = L.heading_at(geom, target_lane, s + v * TAU_PURSUIT)
    lat_speed_cmd = -KP_LATERAL * lat
    heading_cmd = torch.asin(torch.clamp(lat_speed_cmd / not_zero(v), -1, 1))
    heading_ref = future_heading + torch.clamp(heading_cmd, -torch.pi / 4, torch.pi / 4)
    heading_rate_cmd = KP_HEADING * wrap_angle(heading_ref - yaw)
    sin_slip = torch.clamp(HALF_LENGTH / not_zero(v) * heading_rate_cmd, -1, 1)
    steer = steer_for_slip(sin_slip)  # atan(2 tan(asin(.))), exact at saturation
    return torch.clamp(steer, -MAX_STEER, MAX_STEER)


def follow_road(
    geom: L.LaneGeometry,
    lane_succ: torch.Tensor,
    target_lane: torch.Tensor,
    xy: torch.Tensor,
    route_choice: torch.Tensor | None = None,
    s: torch.Tensor | None = None,
) -> torch.Tensor:
    """Switch the target lane to a successor past ``length - VEHICLE_LENGTH / 2`` (``follow_road``).

    lane_succ [B, L, S]; target_lane [B, K]; xy [B, K, 2]; route_choice [B, K, L] optional score
    (lower = preferred) to pick among several successors (default: the first); ``s`` [B, K] the
    arc length of xy on target_lane if already known. Returns [B, K].
    """
    if s is None:
        s = L.project(geom, target_lane, xy)[0]
    length = L.gather_lane(geom.lane_length, target_lane)
    succ = L.gather_lane(lane_succ, target_lane)  # [B, K, S]
    has = succ >= 0
    if route_choice is not None:
        score = route_choice.gather(-1, succ.clamp(min=0))
        score = torch.where(has, score, torch.full_like(score, torch.inf))
        pick = score.argmin(-1, keepdim=True)
    else:
        pick = torch.zeros_like(succ[..., :1])
    nxt = succ.gather(-1, pick).squeeze(-1)
    switch = (s > length - VEHICLE_LENGTH / 2) & has.any(-1)
    return torch.where(switch, nxt, target_lane)


@dataclasses.dataclass
class MetaActionState:
    """Per-vehicle targets of a meta-action (MDPVehicle) controller. Shapes: [B, K]."""

    target_lane: torch.Tensor
    speed_index: torch.Tensor
    target_speed: torch.Tensor


def speed_to_index(speed: torch.Tensor, target_speeds: torch.Tensor) -> torch.Tensor:
    """Closest allowed speed index (uniform grid), as ``MDPVehicle.speed_to_index``."""
    n = target_speeds.shape[-1]
    x = (speed - target_speeds[0]) / (target_speeds[-1] - target_speeds[0])
    return torch.clamp(torch.round(x * (n - 1)), 0, n - 1).long()


def init_meta_state(
    speed: torch.Tensor, lane: torch.Tensor, target_speeds: torch.Tensor
) -> MetaActionState:
    """Targets of a freshly created MDPVehicle: its lane and the allowed speed closest to v."""
    idx = speed_to_index(speed, target_speeds)
    return MetaActionState(lane.clone(), idx, target_speeds[idx])


def apply_meta_action(
    geom: L.LaneGeometry,
    lane_left: torch.Tensor,
    lane_right: torch.Tensor,
    st: MetaActionState,
    action: torch.Tensor,
    state: torch.Tensor,
    target_speeds: torch.Tensor,
    coords: L.LaneCoords | None = None,
    index: torch.Tensor | None = None,
) -> MetaActionState:
    """Update targets for meta-action indices ``action [B, K]`` (``MDPVehicle.act``).

    FASTER/SLOWER: index = speed_to_index(v) +- 1, clipped. LANE_LEFT/RIGHT: the neighbour of the
    current target lane if it exists and ``is_reachable_from`` the position
    (|lat| <= 2 width and 0 <= s < length + VEHICLE_LENGTH).
    """
    speed = state[..., 3]
    n = target_speeds.shape[-1]
    cur = speed_to_index(speed, target_speeds)
    idx = torch.where(action == int(MetaAction.FASTER), cur + 1, st.speed_index)
    idx = torch.where(action == int(MetaAction.SLOWER), cur - 1, idx).clamp(0, n - 1)
    changed = (action == int(MetaAction.FASTER)) | (action == int(MetaAction.SLOWER))
    target_speed = torch.where(changed, target_speeds[idx], st.target_speed)
    side = torch.where(
        action == int(MetaAction.LANE_LEFT),
        L.gather_lane(lane_left, st.target_lane),
        torch.where(
            action == int(MetaAction.LANE_RIGHT),
            L.gather_lane(lane_right, st.target_lane),
            torch.full_like(st.target_lane, -1),
        ),
    )
    if coords is not None:
        s, lat = coords.at(side.clamp(min=0), index)
    else:
        s, lat, _ = L.project(geom, side.clamp(min=0), state[..., :2])
    width = L.gather_lane(geom.width, side)
    length = L.gather_lane(geom.lane_length, side)
    reachable = (side >= 0) & (lat.abs() <= 2 * width) & (s >= 0) & (s < length + VEHICLE_LENGTH)
    target_lane = torch.where(reachable, side, st.target_lane)
    return MetaActionState(target_lane, idx, target_speed)


def meta_action_control(
    geom: L.LaneGeometry,
    lane_left: torch.Tensor,
    lane_right: torch.Tensor,
    lane_succ: torch.Tensor,
    st: MetaActionState,
    action: torch.Tensor,
    state: torch.Tensor,
    target_speeds: torch.Tensor,
    route_choice: torch.Tensor | None = None,
    coords: L.LaneCoords | None = None,
    index: torch.Tensor | None = None,
) -> tuple[MetaActionState, torch.Tensor, torch.Tensor]:
    """One ``MDPVehicle.act(action)``: follow the road, update targets, run both controllers.

    ``coords`` / ``index`` [B, K]: the vehicles' coordinates on every lane where already known
    (:func:`~marl_edit.geometry.lanes.project_points`; the vehicles are points ``index``).
    Returns (new targets, accel [B, K], steer [B, K]).
    """
    at = (lambda lane: coords.at(lane, index)) if coords is not None else None  # noqa: E731
    s = at(st.target_lane)[0] if at is not None else None
    st = MetaActionState(
        follow_road(geom, lane_succ, st.target_lane, state[..., :2], route_choice, s=s),
        st.speed_index,
        st.target_speed,
    )
    st = apply_meta_action(
        geom, lane_left, lane_right, st, action, state, target_speeds, coords, index
    )
    steer = steering_control(
        geom, st.target_lane, state, coords=at(st.target_lane) if at is not None else None
    )
    accel = speed_control(state[..., 3], st.target_speed)
    return st, accel, steer
