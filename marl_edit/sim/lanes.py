"""Batched lane-polyline geometry: projection to lane coordinates, headings, drivable area.

Lane-local coordinates follow highway-env's ``AbstractLane.local_coordinates``: ``s`` is the arc
length along the centreline, ``lat`` the signed offset along the lane's lateral direction
``(-sin h, cos h)`` (positive = driver's right in the project's y-right frame). Beyond the first
and last point the end segments are extended straight, as highway-env's straight lanes are.

On curved lanes the polyline is a chord approximation of highway-env's exact arcs; headings are
piecewise constant per segment.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.scenario import Scenario


@dataclasses.dataclass(frozen=True)
class LaneGeometry:
    """Segments of every lane polyline. Shapes: [B, L, Q] with Q = P - 1 segments."""

    start: torch.Tensor  # [B, L, Q, 2] segment start points [m]
    direction: torch.Tensor  # [B, L, Q, 2] unit tangents
    length: torch.Tensor  # [B, L, Q] segment lengths [m]
    s0: torch.Tensor  # [B, L, Q] arc length at segment start [m]
    valid: torch.Tensor  # [B, L, Q] real segments
    n_valid: torch.Tensor  # [B, L] number of real segments
    lane_length: torch.Tensor  # [B, L] total length [m]
    width: torch.Tensor  # [B, L] [m]
    lane_valid: torch.Tensor  # [B, L] lanes with at least one segment

    @staticmethod
    def from_scenario(sc: Scenario) -> LaneGeometry:
        xy = sc.lane_xy
        seg = xy[:, :, 1:] - xy[:, :, :-1]
        valid = sc.lane_valid[:, :, 1:] & sc.lane_valid[:, :, :-1]
        length = seg.norm(dim=-1)
        valid = valid & (length > 1e-9)
        length = torch.where(valid, length, torch.ones_like(length))
        direction = seg / length[..., None]
        length = length * valid
        s0 = torch.cumsum(length, -1) - length
        return LaneGeometry(
            start=xy[:, :, :-1],
            direction=direction,
            length=length,
            s0=s0,
            valid=valid,
            n_valid=valid.sum(-1),
            lane_length=length.sum(-1),
            width=sc.lane_width,
            lane_valid=valid.any(-1),
        )


def _gather_lane(t: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """t [B, L, ...], lane [B, K...] -> [B, K..., ...] (lane -1 reads lane 0; mask it yourself)."""
    B, n_lanes = t.shape[:2]
    offset = torch.arange(0, B * n_lanes, n_lanes, device=t.device)
    flat = (lane.clamp(min=0) + offset.view(-1, *([1] * (lane.dim() - 1)))).reshape(-1)
    out = t.reshape(B * n_lanes, *t.shape[2:]).index_select(0, flat)
    return out.view(*lane.shape, *t.shape[2:])


def _project_segments(start, direction, length, valid, n_valid, point):
    """Project points onto segment sets.

    start/direction [..., Q, 2], length/valid [..., Q], n_valid [...], point [..., 2].
    Returns (t [..., Q] along-segment parameter, lat [..., Q], dist [..., Q]) where the first
    and last real segments extend infinitely backwards/forwards.
    """
    d = point[..., None, :] - start
    t = (d * direction).sum(-1)
    lat = direction[..., 0] * d[..., 1] - direction[..., 1] * d[..., 0]
    q = torch.arange(start.shape[-2], device=start.device)
    first = q == 0
    last = q == (n_valid[..., None] - 1)
    lo = torch.where(first, torch.full_like(t, -torch.inf), torch.zeros_like(t))
    hi = torch.where(last, torch.full_like(t, torch.inf), length)
    tc = torch.minimum(torch.maximum(t, lo), hi)
    # distance to the (extended) segment: lateral part plus the clamped along-track overshoot
    dist = torch.sqrt(lat**2 + (t - tc) ** 2)
    dist = torch.where(valid, dist, torch.full_like(dist, torch.inf))
    return tc, lat, dist


def project(geom: LaneGeometry, lane: torch.Tensor, xy: torch.Tensor):
    """Lane coordinates of points on given lanes.

    lane [B, K] (long), xy [B, K, 2] -> (s [B, K], lat [B, K], seg [B, K]) on each point's lane.
    """
    start = _gather_lane(geom.start, lane)
    direction = _gather_lane(geom.direction, lane)
    length = _gather_lane(geom.length, lane)
    valid = _gather_lane(geom.valid, lane)
    n_valid = _gather_lane(geom.n_valid, lane)
    tc, lat, dist = _project_segments(start, direction, length, valid, n_valid, xy)
    seg = dist.argmin(-1, keepdim=True)
    s = (_gather_lane(geom.s0, lane).gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1)
    return s, lat.gather(-1, seg).squeeze(-1), seg.squeeze(-1)


def project_many(geom: LaneGeometry, lane: torch.Tensor, xy: torch.Tensor):
    """Coordinates of M points on each of K lanes: lane [B, K], xy [B, M, 2] -> s, lat [B, K, M]."""
    start = _gather_lane(geom.start, lane)[:, :, None]  # [B, K, 1, Q, 2]
    direction = _gather_lane(geom.direction, lane)[:, :, None]
    length = _gather_lane(geom.length, lane)[:, :, None]
    valid = _gather_lane(geom.valid, lane)[:, :, None]
    n_valid = _gather_lane(geom.n_valid, lane)[:, :, None]
    tc, lat, dist = _project_segments(start, direction, length, valid, n_valid, xy[:, None])
    seg = dist.argmin(-1, keepdim=True)
    s0 = _gather_lane(geom.s0, lane)[:, :, None].expand_as(tc)
    s = (s0.gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1)
    return s, lat.gather(-1, seg).squeeze(-1)


def heading_at(geom: LaneGeometry, lane: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Heading [rad] of the segment containing arc length s (clamped to the lane). [B, K]."""
    s0 = _gather_lane(geom.s0, lane)
    valid = _gather_lane(geom.valid, lane)
    inside = (s0 <= s[..., None]) & valid
    seg = inside.long().cumsum(-1).argmax(-1, keepdim=True)  # last segment starting before s
    d = _gather_lane(geom.direction, lane).gather(-2, seg[..., None].expand(*seg.shape, 2))
    return torch.atan2(d[..., 0, 1], d[..., 0, 0])


def position_at(geom: LaneGeometry, lane: torch.Tensor, s: torch.Tensor, lat: torch.Tensor):
    """World point at lane coordinates (s, lat). lane, s, lat [B, K] -> [B, K, 2]."""
    s0 = _gather_lane(geom.s0, lane)
    valid = _gather_lane(geom.valid, lane)
    inside = (s0 <= s[..., None]) & valid
    seg = inside.long().cumsum(-1).argmax(-1, keepdim=True)
    idx2 = seg[..., None].expand(*seg.shape, 2)
    p0 = _gather_lane(geom.start, lane).gather(-2, idx2)[..., 0, :]
    d = _gather_lane(geom.direction, lane).gather(-2, idx2)[..., 0, :]
    ds = s - s0.gather(-1, seg).squeeze(-1)
    normal = torch.stack([-d[..., 1], d[..., 0]], -1)
    return p0 + d * ds[..., None] + normal * lat[..., None]


def closest_lane(
    geom: LaneGeometry,
    xy: torch.Tensor,
    yaw: torch.Tensor | None = None,
    heading_weight: float = 1.0,
) -> torch.Tensor:
    """Index of the closest lane to each point, as highway-env's ``get_closest_lane_index``.

    Distance = |lat| + overshoot beyond the lane ends (+ heading_weight * |heading error| if yaw
    is given). xy [B, K, 2], yaw [B, K] -> [B, K]. Cost O(B K L Q): use at set-up, not per step.
    """
    B, L = geom.lane_length.shape
    lanes = torch.arange(L, device=xy.device).expand(B, L)
    s, lat = project_many(geom, lanes, xy)  # [B, L, K]
    over = (s - geom.lane_length[..., None]).clamp(min=0) + (-s).clamp(min=0)
    dist = lat.abs() + over
    if yaw is not None:
        h = heading_at(geom, lanes[:, :, None].expand_as(s).reshape(B, -1), s.reshape(B, -1))
        err = torch.remainder(yaw[:, None, :] - h.view_as(s) + torch.pi, 2 * torch.pi) - torch.pi
        dist = dist + heading_weight * err.abs()
    dist = torch.where(geom.lane_valid[..., None], dist, torch.full_like(dist, torch.inf))
    return dist.argmin(1)


def on_road(geom: LaneGeometry, xy: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """True where a point lies on some lane: |lat| <= width/2 + margin and 0 <= s <= length.

    The drivable area is the union of lane strips. xy [B, M, 2] -> [B, M].
    """
    B, L = geom.lane_length.shape
    lanes = torch.arange(L, device=xy.device).expand(B, L)
    s, lat = project_many(geom, lanes, xy)  # [B, L, M]
    inside = (lat.abs() <= geom.width[..., None] / 2 + margin) & (s >= -margin)
    inside = inside & (s <= geom.lane_length[..., None] + margin) & geom.lane_valid[..., None]
    return inside.any(1)


def track_lane(
    geom: LaneGeometry, lane: torch.Tensor, candidates: torch.Tensor, xy: torch.Tensor
) -> torch.Tensor:
    """Update the lane a vehicle is on by choosing the closest among candidate lanes.

    Approximates highway-env's per-step ``get_closest_lane_index`` over a short candidate list
    (current lane, its neighbours and successors, the target lane). lane [B, K];
    candidates [B, K, C] (-1 = none); xy [B, K, 2]. Returns [B, K].
    """
    B, K, C = candidates.shape
    cand = candidates.clamp(min=0).reshape(B, K * C)
    s, lat, _ = project(geom, cand, xy[:, :, None].expand(B, K, C, 2).reshape(B, K * C, 2))
    length = _gather_lane(geom.lane_length, cand)
    dist = lat.abs() + (s - length).clamp(min=0) + (-s).clamp(min=0)
    dist = dist.view(B, K, C)
    dist = torch.where(candidates >= 0, dist, torch.full_like(dist, torch.inf))
    best = dist.argmin(-1, keepdim=True)
    return candidates.gather(-1, best).squeeze(-1)


def lane_candidates(
    lane: torch.Tensor,
    target: torch.Tensor,
    lane_left: torch.Tensor,
    lane_right: torch.Tensor,
    lane_succ: torch.Tensor,
) -> torch.Tensor:
    """[B, K, 4 + S] candidate lanes for :func:`track_lane`."""
    parts = [
        lane[..., None],
        target[..., None],
        _gather_lane(lane_left, lane)[..., None],
        _gather_lane(lane_right, lane)[..., None],
        _gather_lane(lane_succ, lane),
    ]
    return torch.cat(parts, -1)


def count_side_lanes(
    lane_left: torch.Tensor, lane_right: torch.Tensor, lane: torch.Tensor, max_hops: int = 8
) -> torch.Tensor:
    """Number of lanes of the road a lane belongs to (itself + all left/right), like
    highway-env's ``all_side_lanes``. lane [B, K] -> [B, K]."""
    count = (lane >= 0).long()
    for side in (lane_left, lane_right):
        cur = lane
        for _ in range(max_hops):
            cur = torch.where(cur >= 0, _gather_lane(side, cur), cur)
            count = count + (cur >= 0).long()
    return count
