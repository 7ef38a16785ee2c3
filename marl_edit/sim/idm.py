"""Batched IDM (longitudinal) and MOBIL (lane change) drivers on lane polylines.

A port of highway-env's ``IDMVehicle`` for ``K`` controlled vehicles per scenario reasoning about
all ``N`` agents. Neighbours on a lane are found as highway-env's ``Road.neighbour_vehicles``
does: every agent is projected onto the lane, kept if ``lane.on_lane(margin=1)``, and the closest
ahead/behind in arc length are the leader/follower. Lane-change decisions are taken once per
``LANE_CHANGE_DELAY`` (every vehicle on the same tick, unlike highway-env's per-vehicle timers)
and an ongoing lane change is not aborted.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.geometry import lanes as L
from marl_edit.sim.bicycle import MAX_ACCEL
from marl_edit.sim.controllers import VEHICLE_LENGTH

ACC_MAX = MAX_ACCEL
"""Acceleration bound, highway-env ``IDMVehicle.ACC_MAX`` (:data:`marl_edit.sim.bicycle.MAX_ACCEL`,
the AV's bound too) [m/s^2]."""
ON_LANE_MARGIN = 1.0
"""Lateral margin of ``on_lane`` when searching neighbours [m]."""
LANE_CHANGE_MAX_BRAKING_IMPOSED = 2.0
"""MOBIL safety criterion [m/s^2]."""
LANE_CHANGE_MIN_ACC_GAIN = 0.2
"""MOBIL incentive threshold [m/s^2]."""
LANE_CHANGE_DELAY = 1.0
"""Seconds between lane-change decisions [s]."""


def decision_period(dt: float) -> int:
    """Steps between MOBIL decisions: round(LANE_CHANGE_DELAY / dt), at least 1."""
    return max(1, round(LANE_CHANGE_DELAY / dt))


def decision_steps(
    step: torch.Tensor, common_step: int | None, period: int, decides: bool | None = None
) -> tuple[torch.Tensor, bool]:
    """Which scenarios take a periodic decision now: (mask [B] ``step % period == 0``, whether
    the decision's work can run at all). No host sync: the mask is a tensor op on the step
    counter; the flag is False only where the host already knows that no scenario decides (an
    aligned batch, ``common_step`` not a multiple of ``period``, or ``decides`` False: the
    compiled stepper's hint where ``common_step`` is not kept), so the work is skipped there
    and masked everywhere else."""
    if common_step is not None:
        return step % period == 0, common_step % period == 0
    return step % period == 0, decides is None or decides


@dataclasses.dataclass(frozen=True)
class IDMParams:
    """Driver parameters, broadcastable to [B, K]. Defaults are highway-env's ``IDMVehicle``."""

    comfort_acc_max: float | torch.Tensor = 3.0  # [m/s^2]
    comfort_acc_min: float | torch.Tensor = -5.0  # [m/s^2]
    distance_wanted: float | torch.Tensor = 10.0  # jam distance, centre to centre [m]
    time_wanted: float | torch.Tensor = 1.5  # [s]
    delta: float | torch.Tensor = 4.0
    politeness: float | torch.Tensor = 0.0


@dataclasses.dataclass(frozen=True)
class Neighbours:
    """Leader/follower of K vehicles on some lane. Shapes: [B, K]."""

    front: torch.Tensor  # agent index (0 where none)
    front_gap: torch.Tensor  # s_front - s_self [m]
    has_front: torch.Tensor
    rear: torch.Tensor
    rear_gap: torch.Tensor  # s_self - s_rear [m]
    has_rear: torch.Tensor


def neighbours_on_lane(
    geom: L.LaneGeometry,
    lane: torch.Tensor,
    self_xy: torch.Tensor,
    self_index: torch.Tensor,
    agent_xy: torch.Tensor,
    agent_valid: torch.Tensor,
    coords: L.LaneCoords | None = None,
) -> Neighbours:
    """lane, self_index [B, K]; self_xy [B, K, 2]; agent_xy [B, N, 2]; agent_valid [B, N];
    ``coords``: the coordinates of ``agent_xy`` on every lane where already known
    (:func:`~marl_edit.geometry.lanes.project_points`, [B, L, N]).

    ``self_xy`` must be ``agent_xy`` at ``self_index`` (the vehicle is one of the agents); its own
    arc length is read from the projection of all agents.
    """
    if coords is not None:
        s, lat = coords.rows(lane)  # [B, K, N]
    else:
        s, lat = L.project_many(geom, lane, agent_xy)  # [B, K, N]
    s_self = s.gather(-1, self_index[..., None]).squeeze(-1)  # [B, K]
    width = L.gather_lane(geom.width, lane)[..., None]
    length = L.gather_lane(geom.lane_length, lane)[..., None]
    n = agent_xy.shape[1]
    not_self = torch.arange(n, device=lane.device) != self_index[..., None]
    on = (
        (lat.abs() <= width / 2 + ON_LANE_MARGIN)
        & (s >= -VEHICLE_LENGTH)
        & (s < length + VEHICLE_LENGTH)
    )
    on = on & agent_valid[:, None, :] & not_self & (lane >= 0)[..., None]
    ds = s - s_self[..., None]
    inf = torch.full_like(ds, torch.inf)
    ahead = torch.where(on & (ds >= 0), ds, inf)
    behind = torch.where(on & (ds < 0), -ds, inf)
    front_gap, front = ahead.min(-1)
    rear_gap, rear = behind.min(-1)
    return Neighbours(
        front, front_gap, torch.isfinite(front_gap), rear, rear_gap, torch.isfinite(rear_gap)
    )


def idm_acceleration(
    speed: torch.Tensor,
    target_speed: torch.Tensor,
    gap: torch.Tensor,
    closing_speed: torch.Tensor,
    has_front: torch.Tensor,
    p: IDMParams,
) -> torch.Tensor:
    """Intelligent Driver Model, as ``IDMVehicle.acceleration``.

    a = a_max [1 - (max(v, 0) / v0)^delta] - a_max (d*/d)^2   (second term only with a leader)
    d* = d0 + v T + v dv / (2 sqrt(a_max b)),  dv = (v_self - v_front) . e_self
    """
    free = p.comfort_acc_max * (
        1 - torch.pow(speed.clamp(min=0) / _not_zero_abs(target_speed), p.delta)
    )
    ab = -p.comfort_acc_max * p.comfort_acc_min
    d_star = p.distance_wanted + speed * p.time_wanted + speed * closing_speed / (2 * ab**0.5)
    inter = p.comfort_acc_max * (d_star / _not_zero(gap)) ** 2
    return free - torch.where(has_front, inter, torch.zeros_like(inter))


def _not_zero(x: torch.Tensor, eps: float = 1e-2) -> torch.Tensor:
    return torch.where(
        x.abs() > eps, x, torch.where(x >= 0, torch.full_like(x, eps), torch.full_like(x, -eps))
    )


def _not_zero_abs(x: torch.Tensor) -> torch.Tensor:
    return _not_zero(x).abs()


def _gather(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t [B, N, ...], idx [B, K] -> [B, K, ...]."""
    if t.dim() == 2:
        return t.gather(1, idx)
    return t.gather(1, idx[..., None].expand(*idx.shape, t.shape[-1]))


def _closing(
    v_self: torch.Tensor, v_front: torch.Tensor, yaw_self: torch.Tensor, yaw_front: torch.Tensor
) -> torch.Tensor:
    """Closing speed projected on the follower's heading (``IDMVehicle.desired_gap``):
    dv = (v_s e_s - v_f e_f) . e_s = v_s - v_f cos(psi_f - psi_s)."""
    return v_self - v_front * torch.cos(yaw_front - yaw_self)


@dataclasses.dataclass(frozen=True)
class TrafficView:
    """Everything an IDM/MOBIL decision looks at. Agent shapes [B, N, ...]."""

    xy: torch.Tensor  # [B, N, 2]
    yaw: torch.Tensor  # [B, N]
    speed: torch.Tensor  # [B, N]
    valid: torch.Tensor  # [B, N]
    target_speed: torch.Tensor  # [B, N] (replayed agents: their own speed)
    moving: torch.Tensor | None = None
    """[B, N]: agents with an IDM acceleration of their own; False for standing obstacles
    (highway-env's ``IDMVehicle.acceleration`` is 0 for an ego that is not a ``Vehicle``: an
    ``Obstacle`` neither brakes for MOBIL's safety test nor gains from it). None: every agent."""


def with_obstacles(view: TrafficView, box: torch.Tensor, valid: torch.Tensor) -> TrafficView:
    """``view`` with standing obstacles appended after its agents: ``box`` [B, R, 5] (x, y, yaw,
    length, width), ``valid`` [B, R]; speed 0, target speed 0, not ``moving``.

    highway-env's ``Road.neighbour_vehicles`` iterates ``vehicles + objects``: an ``Obstacle`` is
    a leader for IDM's braking and a neighbour for MOBIL (a car pulls out around it, or does not
    change into a lane where it would have to brake hard behind it). Gaps are centre to centre
    along the lane, as highway-env's ``lane_distance_to`` for every object, so an obstacle much
    longer than a car is approached closer than IDM's jam distance means. Where ``R`` is 0 the
    view is returned unchanged (with ``moving`` set)."""
    moving = view.valid.new_ones(view.valid.shape) if view.moving is None else view.moving
    if valid.shape[1] == 0:
        return dataclasses.replace(view, moving=moving)
    box = box.to(view.xy.dtype)
    zero = torch.zeros_like(box[..., 0])
    return TrafficView(
        torch.cat([view.xy, box[..., :2]], 1),
        torch.cat([view.yaw, box[..., 2]], 1),
        torch.cat([view.speed, zero], 1),
        torch.cat([view.valid, valid], 1),
        torch.cat([view.target_speed, zero], 1),
        torch.cat([moving, torch.zeros_like(valid)], 1),
    )


def _pair_accel(
    view: TrafficView,
    ego: torch.Tensor,
    ego_ok: torch.Tensor,
    front: torch.Tensor,
    front_gap: torch.Tensor,
    has_front: torch.Tensor,
    p: IDMParams,
) -> torch.Tensor:
    """IDM acceleration of agents ``ego`` [B, K] behind ``front`` [B, K]; 0 where not ego_ok or
    where ``ego`` is a standing obstacle (``TrafficView.moving``)."""
    if view.moving is not None:
        ego_ok = ego_ok & _gather(view.moving, ego)
    speed = _gather(view.speed, ego)
    closing = _closing(
        speed, _gather(view.speed, front), _gather(view.yaw, ego), _gather(view.yaw, front)
    )
    a = idm_acceleration(speed, _gather(view.target_speed, ego), front_gap, closing, has_front, p)
    return torch.where(ego_ok, a, torch.zeros_like(a))


def idm_step(
    geom: L.LaneGeometry,
    lane: torch.Tensor,
    target_lane: torch.Tensor,
    index: torch.Tensor,
    view: TrafficView,
    p: IDMParams,
    coords: L.LaneCoords | None = None,
) -> torch.Tensor:
    """IDM acceleration of K controlled agents (``index`` [B, K]) on their lane, and on their
    target lane while changing lanes (the minimum of both), clipped to +-ACC_MAX. Returns [B, K].
    ``coords``: ``view.xy`` on every lane where already known ([B, L, M]).
    """
    K = index.shape[1]
    # Both lanes in one search of 2K rows (a mask where not changing lanes, no host sync).
    both, twice = torch.cat([lane, target_lane], 1), torch.cat([index, index], 1)
    xy = _gather(view.xy, twice)
    nb = neighbours_on_lane(geom, both, xy, twice, view.xy, view.valid, coords)
    ok = torch.ones_like(nb.has_front)
    a_both = _pair_accel(view, twice, ok, nb.front, nb.front_gap, nb.has_front, p)
    a, a_t = a_both[:, :K], a_both[:, K:]
    a = torch.where(lane != target_lane, torch.minimum(a, a_t), a)
    return a.clamp(-ACC_MAX, ACC_MAX)


def mobil_decision(
    geom: L.LaneGeometry,
    lane_left: torch.Tensor,
    lane_right: torch.Tensor,
    lane: torch.Tensor,
    target_lane: torch.Tensor,
    index: torch.Tensor,
    view: TrafficView,
    p: IDMParams,
    decide: torch.Tensor,
    coords: L.LaneCoords | None = None,
) -> torch.Tensor:
    """MOBIL lane choice for K agents; returns the new target lane [B, K].

    Only agents with ``decide`` (their decision tick), not already changing lanes and moving
    (|v| >= 1 m/s) consider the left then the right neighbour (the later accepted one wins, as in
    highway-env's loop). A side lane is taken if it is reachable, safe for the new follower
    (a_new_follower_pred >= -b_safe) and worth it:
    a_self_pred - a_self + politeness (dA_new_follower + dA_old_follower) >= a_threshold.
    ``coords``: ``view.xy`` on every lane where already known ([B, L, M]).
    """
    xy = _gather(view.xy, index)
    speed = _gather(view.speed, index)
    nb_old = neighbours_on_lane(geom, lane, xy, index, view.xy, view.valid, coords)
    a_self = _pair_accel(
        view, index, torch.ones_like(decide), nb_old.front, nb_old.front_gap, nb_old.has_front, p
    )
    # old follower behind me now / with me gone (follows my leader)
    of_gap_to_me = nb_old.rear_gap
    of_gap_to_front = nb_old.rear_gap + nb_old.front_gap
    of_a = _pair_accel(view, nb_old.rear, nb_old.has_rear, index, of_gap_to_me, nb_old.has_rear, p)
    of_pred_a = _pair_accel(
        view, nb_old.rear, nb_old.has_rear, nb_old.front, of_gap_to_front, nb_old.has_front, p
    )
    new_target = target_lane.clone()
    can = decide & (lane == target_lane) & (speed.abs() >= 1.0)
    for side_of in (lane_left, lane_right):
        side = L.gather_lane(side_of, lane)
        exists = side >= 0
        if coords is not None:
            s, lat = coords.at(side.clamp(min=0), index)
        else:
            s, lat, _ = L.project(geom, side.clamp(min=0), xy)
        width = L.gather_lane(geom.width, side)
        length = L.gather_lane(geom.lane_length, side)
        reachable = exists & (lat.abs() <= 2 * width) & (s >= 0) & (s < length + VEHICLE_LENGTH)
        nb = neighbours_on_lane(geom, side.clamp(min=0), xy, index, view.xy, view.valid, coords)
        nf_a = _pair_accel(
            view, nb.rear, nb.has_rear, nb.front, nb.rear_gap + nb.front_gap, nb.has_front, p
        )
        nf_pred_a = _pair_accel(view, nb.rear, nb.has_rear, index, nb.rear_gap, nb.has_rear, p)
        safe = nf_pred_a >= -LANE_CHANGE_MAX_BRAKING_IMPOSED
        self_pred_a = _pair_accel(
            view, index, torch.ones_like(decide), nb.front, nb.front_gap, nb.has_front, p
        )
        gain = self_pred_a - a_self + p.politeness * (nf_pred_a - nf_a + of_pred_a - of_a)
        take = can & reachable & safe & (gain >= LANE_CHANGE_MIN_ACC_GAIN)
        new_target = torch.where(take, side, new_target)
    return new_target
