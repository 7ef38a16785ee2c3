"""What makes an undrivable region (a parked car, a construction box) one that could be on a
real road: the gates of the Undrivable edit and the region rules of the violations metric.

One implementation for both: :func:`check_regions` judges regions of a scenario (the edit asks
about the slot it just filled, the metric about every valid region), each rule a bool [B, K]:

- ``overlap``: the region overlaps another valid region (two parked cars in one place).
- ``driven_through``: another agent's box intersects the region at a valid step of its history
  (t <= t_now: nobody has driven through a parked car), or of its logged future unless that
  agent reacts to regions in the closed loop (``reacts``: replay-IDM and IDM traffic brake or
  pull out; a replayed log drives on through). The AV counts with its history only: its future
  is what the planner drives.
- ``misaligned``: the box is turned more than ``max_heading_error`` from the lane it stands on
  (the closest lane to its centre); a box is the same box turned by pi, so the error is taken
  modulo pi: e = |wrap(2 (yaw - heading))| / 2.
- ``between_lanes``: its centre is neither within ``lane_centre_tolerance`` of that lane's
  centre nor on the shoulder beyond an outermost lane (no neighbour on that side), intruding at
  most ``shoulder_intrusion`` into it: intrusion = h - (|lat| - w / 2) with h the lane's
  half-width on that side, w the box's width. A box also violates it where its centre lies
  beyond the ends of every lane.
- ``in_stopping_path``: the box overlaps the AV's stopping path from t_now: its box swept over
  d = v t_r + v^2 / (2 a) (reaction time t_r, braking a, speed v >= 0) straight along its
  heading, along its lane's centre line, and along the target lane of a lane change in progress
  (the neighbour on the side where its lateral offset, predicted 1 s ahead as
  lat + v sin(yaw - heading) * 1 s, exceeds ``lane_centre_tolerance``). A parked car the AV could
  not have stopped for is neither plausible nor a failure of the planner.
- ``too_many``: more than ``max_regions`` valid regions up to and including this one (by slot).

Frame as everywhere: lat > 0 is the driver's right, whose neighbour is ``lane_right``.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.config.fields import check_int, check_number
from marl_edit.geometry import lanes as L
from marl_edit.geometry.angles import wrap_angle
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import overlap_with

RULES = (
    "overlap",
    "driven_through",
    "misaligned",
    "between_lanes",
    "in_stopping_path",
    "too_many",
)
"""The region rules, in the order the Undrivable edit reports its first failing one."""

LANE_CHANGE_LOOKAHEAD = 1.0
"""Time over which the AV's lateral drift at t_now is extrapolated to tell a lane change in
progress [s]."""


@dataclasses.dataclass(frozen=True)
class RegionRules:
    """Limits of a plausible undrivable region (module docstring)."""

    max_heading_error: float = 0.1
    """Largest turn of the box from the lane it stands on, modulo pi [rad]."""
    lane_centre_tolerance: float = 0.5
    """Largest distance of an in-lane box's centre from the lane centre [m]."""
    shoulder_intrusion: float = 1.0
    """Largest width of an outermost lane a shoulder box may cover [m]."""
    reaction_time: float = 0.5
    """The AV's reaction time before braking in the stopping-path rule [s]."""
    brake: float = 7.0
    """The AV's deceleration in the stopping-path rule [m/s^2] (0.7 g); 0 turns the rule off."""
    max_regions: int = 2
    """Largest number of regions in one scene."""
    path_samples: int = 16
    """Boxes along each lane path of the stopping-path rule."""

    def __post_init__(self):
        name = type(self).__name__
        for f in ("max_heading_error", "lane_centre_tolerance"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0)
        for f in ("shoulder_intrusion", "reaction_time", "brake"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        check_int(f"{name}.max_regions", self.max_regions, 1)
        check_int(f"{name}.path_samples", self.path_samples, 2)


def stopping_distance(v: torch.Tensor, rules: RegionRules) -> torch.Tensor:
    """d = v t_r + v^2 / (2 a) [m] for speeds v >= 0 (0 where ``rules.brake`` is 0)."""
    v = v.clamp(min=0.0)
    if rules.brake <= 0:
        return torch.zeros_like(v)
    return v * rules.reaction_time + v * v / (2.0 * rules.brake)


def _straight_path(sc: Scenario, d: torch.Tensor) -> torch.Tensor:
    """The AV's box swept straight along its heading over d [B] from t_now. [B, 1, 5]."""
    t0 = sc.t_now
    xy, yaw = sc.agent_xy[:, 0, t0], sc.agent_yaw[:, 0, t0]
    length, width = sc.agent_size[:, 0, 0], sc.agent_size[:, 0, 1]
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    centre = xy + heading * (0.5 * d)[:, None]
    return torch.stack([centre[:, 0], centre[:, 1], yaw, length + d, width], -1)[:, None]


def _lane_path(
    sc: Scenario, geom: L.LaneGeometry, lane: torch.Tensor, d: torch.Tensor, n: int
) -> torch.Tensor:
    """The AV's box swept along the centre line of ``lane`` [B] from its projection there over
    d [B]: ``n`` boxes tiling the arc-length interval [s0 - l / 2, s0 + d + l / 2] (l the AV's
    length), each as wide as the AV, turned with the lane at its centre. [B, n, 5]."""
    t0 = sc.t_now
    s0, _, _ = L.project(geom, lane[:, None], sc.agent_xy[:, 0, t0, None])  # [B, 1]
    av_len = sc.agent_size[:, 0, 0:1]
    step = (d[:, None] + av_len) / n  # [B, 1]
    k = torch.arange(n, dtype=d.dtype, device=d.device) + 0.5
    s = s0 - av_len / 2 + step * k  # [B, n] centres
    lanes = lane[:, None].expand_as(s)
    xy = L.position_at(geom, lanes, s, torch.zeros_like(s))
    yaw = L.heading_at(geom, lanes, s)
    width = sc.agent_size[:, 0, 1:2].expand_as(s)
    return torch.cat([xy, yaw[..., None], step.expand_as(s)[..., None], width[..., None]], -1)


def stopping_path(sc: Scenario, geom: L.LaneGeometry, rules: RegionRules):
    """Boxes covering the AV's stopping path (module docstring, ``in_stopping_path``):
    (boxes [B, 1 + 2 n, 5], valid [B, 1 + 2 n]) with n = ``rules.path_samples``."""
    t0 = sc.t_now
    xy, yaw = sc.agent_xy[:, 0, t0], sc.agent_yaw[:, 0, t0]
    v = sc.agent_speed[:, 0, t0].clamp(min=0.0)
    d = stopping_distance(v, rules)
    lane = L.closest_lane(geom, xy[:, None], yaw[:, None])[:, 0]
    has_lane = geom.lane_valid.any(-1)
    s_av, lat, _ = L.project(geom, lane[:, None], xy[:, None])
    heading = L.heading_at(geom, lane[:, None], s_av)[:, 0]
    drift = lat[:, 0] + v * torch.sin(wrap_angle(yaw - heading)) * LANE_CHANGE_LOOKAHEAD
    tol = rules.lane_centre_tolerance
    side = torch.where(
        drift > tol,
        L.gather_lane(sc.lane_right, lane[:, None])[:, 0],
        torch.where(
            drift < -tol,
            L.gather_lane(sc.lane_left, lane[:, None])[:, 0],
            torch.full_like(lane, -1),
        ),
    )
    n = rules.path_samples
    own = _lane_path(sc, geom, lane, d, n)
    target = _lane_path(sc, geom, side.clamp(min=0), d, n)
    boxes = torch.cat([_straight_path(sc, d), own, target], 1)
    av = sc.agent_valid[:, 0, t0]
    valid = torch.cat(
        [
            av[:, None],
            (av & has_lane)[:, None].expand(-1, n),
            (av & has_lane & (side >= 0))[:, None].expand(-1, n),
        ],
        1,
    )
    return boxes, valid & (d > 0)[:, None]


def _half_width_towards(
    geom: L.LaneGeometry,
    lane: torch.Tensor,
    s: torch.Tensor,
    seg: torch.Tensor,
    right: torch.Tensor,
) -> torch.Tensor:
    """The lane's half-width [m] at arc length s on segment seg (a point's projection), on its
    right (+lat) side where ``right``, else its left. lane, s, seg, right [B, K] -> [B, K]."""
    ext = L.gather_lane(geom.extent, lane)  # [B, K, Q, 5]
    row = ext.gather(-2, seg[..., None, None].expand(*seg.shape, 1, 5))[..., 0, :]
    s0 = L.gather_lane(geom.s0, lane).gather(-1, seg[..., None])[..., 0]
    t = (s - s0).clamp(min=0)
    t = torch.minimum(t, row[..., 0])
    left = row[..., 1] + row[..., 2] * t
    right_h = row[..., 3] + row[..., 4] * t
    return torch.where(right, right_h, left)


def check_regions(
    sc: Scenario,
    geom: L.LaneGeometry | None = None,
    rules: RegionRules = RegionRules(),
    slots: torch.Tensor | None = None,
    reacts: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The region rules (module docstring) for the regions in ``slots`` [B, K] (long; default
    every slot, K = R): name -> violated bool [B, K], False where the slot is not a valid region.

    ``reacts`` [B, N]: agents that react to regions in the closed loop (their logged future is
    not held against a region); default none (every logged step counts). Batched: no loop over
    scenarios or regions.
    """
    geom = geom if geom is not None else L.LaneGeometry.from_scenario(sc)
    B, N, T = sc.agent_valid.shape
    R = sc.region_valid.shape[1]
    dev = sc.device
    if slots is None:
        slots = torch.arange(R, device=dev).expand(B, R)
    K = slots.shape[1]
    if R == 0 or K == 0:
        return {r: torch.zeros(B, K, dtype=torch.bool, device=dev) for r in RULES}
    idx = slots.clamp(0, R - 1)
    box = sc.region_box.gather(1, idx[..., None].expand(B, K, 5)).to(sc.dtype)  # [B, K, 5]
    valid = sc.region_valid.gather(1, idx) & (slots >= 0) & (slots < R)

    # overlap with another region
    others = torch.arange(R, device=dev) != idx[..., None]  # [B, K, R]
    overlap = (overlap_with(box, sc.region_box.to(sc.dtype), sc.region_valid) & others).any(-1)

    # driven through: every agent's box at every step it counts
    t = torch.arange(T, device=dev)
    counts = sc.agent_valid & (t <= sc.t_now)
    future = sc.agent_valid & (t > sc.t_now)
    logged = torch.ones(B, N, dtype=torch.bool, device=dev) if reacts is None else ~reacts
    logged = logged.clone()
    logged[:, 0] = False  # the AV's future is the planner's
    counts = counts | (future & logged[..., None])
    hit = overlap_with(box, sc.agent_box.reshape(B, N * T, 5), counts.reshape(B, N * T))
    driven = hit.any(-1)

    # alignment and placement on the lane the box stands on
    xy, yaw = box[..., :2], box[..., 2]
    lane = L.closest_lane(geom, xy)  # [B, K]
    s, lat, seg = L.project(geom, lane, xy)
    heading = L.heading_at(geom, lane, s)
    misaligned = wrap_angle(2.0 * (yaw - heading)).abs() / 2.0 > rules.max_heading_error
    right = lat > 0
    neighbour = torch.where(
        right, L.gather_lane(sc.lane_right, lane), L.gather_lane(sc.lane_left, lane)
    )
    h = _half_width_towards(geom, lane, s, seg, right)
    intrusion = h - (lat.abs() - box[..., 4] / 2)
    in_lane = lat.abs() <= rules.lane_centre_tolerance
    shoulder = (neighbour < 0) & (intrusion <= rules.shoulder_intrusion)
    length = L.gather_lane(geom.lane_length, lane)
    on_map = (s >= 0) & (s <= length) & L.gather_lane(geom.lane_valid, lane)
    between = ~((in_lane | shoulder) & on_map)

    # the AV's stopping path
    if rules.brake > 0:
        path, path_valid = stopping_path(sc, geom, rules)
        in_path = overlap_with(box, path, path_valid).any(-1)
    else:
        in_path = torch.zeros_like(valid)

    # how many regions, counting slots up to this one
    rank = sc.region_valid.long().cumsum(-1).gather(1, idx)
    too_many = rank > rules.max_regions

    out = {
        "overlap": overlap,
        "driven_through": driven,
        "misaligned": misaligned,
        "between_lanes": between,
        "in_stopping_path": in_path,
        "too_many": too_many,
    }
    return {k: v & valid for k, v in out.items()}
