"""Batched lane-polyline geometry: projection to lane coordinates, headings, drivable area.

Lane-local coordinates follow highway-env's ``AbstractLane.local_coordinates``: ``s`` is the arc
length along the centreline, ``lat`` the signed offset along the lane's lateral direction
``(-sin h, cos h)`` (positive = driver's right in the project's y-right frame). Beyond the first
and last point the end segments are extended straight, as highway-env's straight lanes are.

On curved lanes the polyline is a chord approximation of highway-env's exact arcs; headings are
piecewise constant per segment.

Drivable area: lane l covers the points whose coordinates on its nearest segment satisfy
``-left(s) <= lat <= right(s)`` and ``0 <= s <= length``, where (left, right) are the distances
from the centreline to the lane's boundaries (``Scenario.lane_half_width``: CommonRoad's real
left/right bounds), linear along each segment. Lanes given only a width get ``width / 2`` on
both sides: the old centre-line +- width / 2 strip, to the bit (highway-env worlds). An open
end (``Scenario.lane_open``) extends the range of s by :data:`OPEN_END_RUNOUT`.
"""

from __future__ import annotations

import dataclasses
import functools

import torch

from marl_edit.geometry.angles import wrap_angle
from marl_edit.geometry.boxes import box_corners, corner_xy

OFFROAD_MARGIN = 0.5
"""Tolerance beyond the drivable area before a box corner counts as off road [m], the same in
the simulator (``SimConfig.offroad_margin``), the risk model (``RiskConfig.road_margin``) and
the off-road rule (``sim.rules.offroad``). Recorded lane widths and vehicle boxes are noisy: on
NGSIM US-101 (train file 10_1, every 10th step) 16% of logged vehicle steps have a corner outside
the old mean-width strips with no margin, 3% with 0.5 m, 2% with 1 m; every box centre is on the
road. With the lanelets' bounds and open ends, NGSIM US-101 held-out has 0.03 % of vehicle steps
(0.4 % of vehicles) beyond 0.5 m, Lankershim held-out 0.75 % (5.4 %)."""
OPEN_END_RUNOUT = 5.0
"""How far the drivable area runs past an open lane end (``Scenario.lane_open``: the map stops
there, the road does not) [m], along the end segment with the end's half-widths. 5 m is
highway-env's ``Vehicle.LENGTH``, the tolerance its ``AbstractLane.on_lane`` allows past every
lane end; here closed ends keep none."""
MAX_PROJECTIONS = 1 << 23
"""Point-segment pairs evaluated at once by the all-lanes queries (bounds their memory)."""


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
    packed: torch.Tensor
    """[B, L, Q, 9]: start(2), direction(2), lo, hi, s0, valid, penalty; one gather per query."""
    extent: torch.Tensor
    """[B, L, Q, 5]: per segment length, left0, left slope, right0, right slope; the lane's
    half-widths at t in [0, length] along the segment are left0 + left_slope * t [m] and
    right0 + right_slope * t (0 slopes on padding)."""
    reach: torch.Tensor
    """[B, L, 2]: the range of s the drivable strip covers [m]: (0, lane_length), widened by
    :data:`OPEN_END_RUNOUT` at open ends."""

    @staticmethod
    def from_scenario(sc) -> LaneGeometry:
        """Segments of ``sc.lane_xy`` / ``sc.lane_valid`` / ``sc.lane_width`` and the drivable
        extent ``sc.lane_half_width`` (a Scenario)."""
        return LaneGeometry.from_lanes(
            sc.lane_xy,
            sc.lane_valid,
            sc.lane_width,
            getattr(sc, "lane_half_width", None),
            getattr(sc, "lane_open", None),
        )

    @staticmethod
    def from_lanes(
        xy: torch.Tensor,
        lane_valid: torch.Tensor,
        width: torch.Tensor,
        half_width: torch.Tensor | None = None,
        lane_open: torch.Tensor | None = None,
    ) -> LaneGeometry:
        """xy [B, L, P, 2] polylines, lane_valid [B, L, P], width [B, L] [m]; half_width
        [B, L, P, 2] (left, right) distances to the boundaries [m], default width / 2;
        lane_open [B, L, 2] (start, end) ends where the map stops, default none."""
        if half_width is None:
            half_width = (width * 0.5)[:, :, None, None].expand(*lane_valid.shape, 2)
        seg = xy[:, :, 1:] - xy[:, :, :-1]
        valid = lane_valid[:, :, 1:] & lane_valid[:, :, :-1]
        length = seg.norm(dim=-1)
        valid = valid & (length > 1e-9)
        length = torch.where(valid, length, torch.ones_like(length))
        direction = seg / length[..., None]
        length = length * valid
        s0 = torch.cumsum(length, -1) - length
        n_valid = valid.sum(-1)
        # Clamp range of the along-segment parameter: the first and last real segments extend
        # to infinity (as highway-env's straight lanes do); padded segments are never chosen.
        q = torch.arange(length.shape[-1], device=xy.device)
        inf = torch.full_like(length, torch.inf)
        lo = torch.where(q == 0, -inf, torch.zeros_like(length))
        hi = torch.where(q == n_valid[..., None] - 1, inf, length)
        penalty = torch.where(valid, torch.zeros_like(length), inf)
        cols = [lo, hi, s0, valid.to(xy.dtype), penalty]
        packed = torch.cat([xy[:, :, :-1], direction] + [c[..., None] for c in cols], -1)
        h0 = half_width[:, :, :-1].to(xy.dtype) * valid[..., None]  # [B, L, Q, 2]
        h1 = half_width[:, :, 1:].to(xy.dtype) * valid[..., None]
        slope = (h1 - h0) / torch.where(valid, length, torch.ones_like(length))[..., None]
        extent = torch.stack(
            [length, h0[..., 0], slope[..., 0], h0[..., 1], slope[..., 1]], -1
        )  # slope = (h1 - h0) / length: the half-widths are linear along the segment
        lane_length = length.sum(-1)
        reach = torch.stack([torch.zeros_like(lane_length), lane_length], -1)
        if lane_open is not None:
            sign = torch.tensor(
                [-OPEN_END_RUNOUT, OPEN_END_RUNOUT], dtype=xy.dtype, device=xy.device
            )
            reach = reach + sign * lane_open.to(xy.dtype)
        return LaneGeometry(
            start=xy[:, :, :-1],
            direction=direction,
            length=length,
            s0=s0,
            valid=valid,
            n_valid=n_valid,
            lane_length=lane_length,
            width=width,
            lane_valid=valid.any(-1),
            packed=packed,
            extent=extent,
            reach=reach,
        )

    @functools.cached_property
    def uniform(self) -> bool:
        """True if every lane's extent is its constant ``width / 2`` on both sides, so the
        drivable-area tests may take the symmetric strip ``|lat| <= width / 2`` (one host sync,
        computed once per geometry)."""
        e, half = self.extent, (self.width * 0.5)[..., None]
        same = (e[..., 1] == half) & (e[..., 3] == half) & (e[..., 2] == 0) & (e[..., 4] == 0)
        return bool((same | ~self.valid).all())

    def rows(self, sl: slice) -> LaneGeometry:
        """The geometry of scenarios ``sl`` (batch rows); keeps :attr:`uniform` if known."""
        sub = dataclasses.replace(
            self, **{f.name: getattr(self, f.name)[sl] for f in dataclasses.fields(self)}
        )
        if "uniform" in self.__dict__ and self.uniform:
            sub.__dict__["uniform"] = True  # a subset of uniform lanes is uniform
        return sub


_OFFSETS: dict = {}


def chunk_starts(n: int, chunk: int):
    """Start indices of the chunks of ``chunk`` items that cover ``n``: ``(0,)`` when one chunk
    covers them (in a compiled graph this is a bound on the symbolic size ``n``, where a
    ``range`` over it would fix ``n`` to its traced value)."""
    return (0,) if n <= chunk else range(0, n, chunk)


def _batch_offsets(B: int, n_lanes: int, device: torch.device) -> torch.Tensor:
    """Cached row offsets b * L of a flattened [B * L, ...] table (made anew inside a compiled
    graph, where the sizes are symbols and the cache would fix them). Shape: [B]."""
    if torch.compiler.is_compiling():
        return torch.arange(0, B * n_lanes, n_lanes, device=device)
    key = (B, n_lanes, device)
    off = _OFFSETS.get(key)
    if off is None:
        if len(_OFFSETS) > 64:
            _OFFSETS.clear()
        off = _OFFSETS[key] = torch.arange(0, B * n_lanes, n_lanes, device=device)
    return off


def gather_lane(t: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """Per-lane values at lane indices: t [B, L, ...], lane [B, K...] -> [B, K..., ...].

    Lane -1 (none) reads lane 0; mask the result yourself.
    """
    B, n_lanes = t.shape[:2]
    offset = _batch_offsets(B, n_lanes, t.device).view(-1, *([1] * (lane.dim() - 1)))
    flat = (lane.clamp(min=0) + offset).view(-1)
    return (
        t.reshape(B * n_lanes, *t.shape[2:]).index_select(0, flat).view(*lane.shape, *t.shape[2:])
    )


def _project_segments(g: torch.Tensor, point: torch.Tensor):
    """Project points onto packed segment rows.

    g [..., Q, 9] (see ``LaneGeometry.packed``), point [..., 2]. Returns (t [..., Q] clamped
    along-segment parameter, lat [..., Q], dist2 [..., Q] squared distance to the extended
    segment, +inf on padding).
    """
    d = point[..., None, :] - g[..., 0:2]
    t = d[..., 0] * g[..., 2] + d[..., 1] * g[..., 3]
    lat = g[..., 2] * d[..., 1] - g[..., 3] * d[..., 0]
    tc = torch.minimum(torch.maximum(t, g[..., 4]), g[..., 5])
    dist2 = lat**2 + (t - tc) ** 2 + g[..., 8]
    return tc, lat, dist2


def project(geom: LaneGeometry, lane: torch.Tensor, xy: torch.Tensor):
    """Lane coordinates of points on given lanes.

    lane [B, K] (long), xy [B, K, 2] -> (s [B, K], lat [B, K], seg [B, K]) on each point's lane.
    """
    g = gather_lane(geom.packed, lane)
    tc, lat, dist2 = _project_segments(g, xy)
    if g.shape[-2] == 1:  # single-segment lanes (straight maps): nothing to choose
        return g[..., 0, 6] + tc[..., 0], lat[..., 0], torch.zeros_like(lane)
    seg = dist2.argmin(-1, keepdim=True)
    s = (g[..., 6].gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1)
    return s, lat.gather(-1, seg).squeeze(-1), seg.squeeze(-1)


def project_many(geom: LaneGeometry, lane: torch.Tensor, xy: torch.Tensor):
    """Coordinates of M points on each of K lanes: lane [B, K], xy [B, M, 2] -> s, lat [B, K, M]."""
    g = gather_lane(geom.packed, lane)[:, :, None]  # [B, K, 1, Q, 9]
    tc, lat, dist2 = _project_segments(g, xy[:, None])
    if g.shape[-2] == 1:  # single-segment lanes (straight maps): nothing to choose
        return g[..., 0, 6] + tc[..., 0], lat[..., 0]
    seg = dist2.argmin(-1, keepdim=True)
    s = (g[..., 6].expand_as(tc).gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1)
    return s, lat.gather(-1, seg).squeeze(-1)


def _segment_at(geom: LaneGeometry, lane: torch.Tensor, s: torch.Tensor):
    """Packed row of the segment containing arc length s (clamped to the lane). [B, K, 9]."""
    g = gather_lane(geom.packed, lane)  # [B, K, Q, 9]
    if g.shape[-2] == 1:  # single-segment lanes
        return g[..., 0, :]
    inside = (g[..., 6] <= s[..., None]) & (g[..., 7] > 0.5)
    seg = inside.long().cumsum(-1).argmax(-1)  # last segment starting before s
    return g.gather(-2, seg[..., None, None].expand(*seg.shape, 1, g.shape[-1]))[..., 0, :]


def heading_at(geom: LaneGeometry, lane: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Heading [rad] of the segment containing arc length s (clamped to the lane). [B, K]."""
    row = _segment_at(geom, lane, s)
    return torch.atan2(row[..., 3], row[..., 2])


def position_at(geom: LaneGeometry, lane: torch.Tensor, s: torch.Tensor, lat: torch.Tensor):
    """World point at lane coordinates (s, lat). lane, s, lat [B, K] -> [B, K, 2]."""
    row = _segment_at(geom, lane, s)
    p0, d, ds = row[..., 0:2], row[..., 2:4], s - row[..., 6]
    normal = torch.stack([-d[..., 1], d[..., 0]], -1)
    return p0 + d * ds[..., None] + normal * lat[..., None]


@dataclasses.dataclass(frozen=True)
class LaneCoords:
    """Lane coordinates of M points on every lane of their scenario, computed once
    (:func:`project_points`) and read by every consumer of a step (lane tracking, IDM/MOBIL,
    the controllers, the observation, the contact classification) instead of projecting again.
    ``s``, ``lat`` equal :func:`project` / :func:`project_many` of the same points, bit for bit.
    Shapes: [B, L, M] [m]."""

    s: torch.Tensor
    lat: torch.Tensor

    def rows(self, lane: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(s, lat) of every point on lanes ``lane`` [B, K] (-1 reads lane 0, as
        :func:`project_many`). Returns [B, K, M] each."""
        return gather_lane(self.s, lane), gather_lane(self.lat, lane)

    def at(self, lane: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(s, lat) of point ``index`` on lane ``lane`` (both [B, K...]; lane -1 reads lane 0,
        as :func:`project`). Returns [B, K...] each."""
        B, n_lanes, M = self.s.shape
        flat = (lane.clamp(min=0) * M + index).reshape(B, -1)
        pick = lambda t: t.reshape(B, n_lanes * M).gather(1, flat).view(lane.shape)  # noqa: E731
        return pick(self.s), pick(self.lat)

    def cat(self, other: LaneCoords) -> LaneCoords:
        """These points, then ``other``'s (along M)."""
        return LaneCoords(torch.cat([self.s, other.s], -1), torch.cat([self.lat, other.lat], -1))


def project_points(geom: LaneGeometry, xy: torch.Tensor) -> LaneCoords:
    """Coordinates of M points on every lane: xy [B, M, 2] -> :class:`LaneCoords` [B, L, M]
    (:func:`project_many` on all lanes, without its lane gather; chunked like :func:`on_road`)."""
    B, n_lanes = geom.lane_length.shape
    Q = geom.packed.shape[2]
    g = geom.packed[:, :, None]  # [B, L, 1, Q, 9]
    chunk = max(1, MAX_PROJECTIONS // max(1, B * n_lanes * Q))
    out_s, out_lat = [], []
    for lo in chunk_starts(xy.shape[1], chunk):
        tc, lat, dist2 = _project_segments(g, xy[:, None, lo : lo + chunk])
        if Q == 1:  # single-segment lanes (straight maps): nothing to choose
            out_s.append(g[..., 0, 6] + tc[..., 0])
            out_lat.append(lat[..., 0])
            continue
        seg = dist2.argmin(-1, keepdim=True)
        out_s.append((g[..., 6].expand_as(tc).gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1))
        out_lat.append(lat.gather(-1, seg).squeeze(-1))
    if len(out_s) == 1:
        return LaneCoords(out_s[0], out_lat[0])
    return LaneCoords(torch.cat(out_s, -1), torch.cat(out_lat, -1))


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
        err = wrap_angle(yaw[:, None, :] - h.view_as(s))
        dist = dist + heading_weight * err.abs()
    dist = torch.where(geom.lane_valid[..., None], dist, torch.full_like(dist, torch.inf))
    return dist.argmin(1)


def on_road(geom: LaneGeometry, xy: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """True where a point lies on some lane, within ``margin`` of its boundaries.

    On lane l, with (s, lat) the point's coordinates on its nearest segment and t in
    [0, length] the clamped along-segment parameter: -left(t) - margin <= lat <= right(t) +
    margin and reach_lo - margin <= s <= reach_hi + margin, (left, right)(t) the lane's
    half-widths (``LaneGeometry.extent``) and reach its range of s (``LaneGeometry.reach``:
    0 and the lane length, past which open ends run on). The drivable area is the union of the lanes. xy [B, M, 2] ->
    [B, M]. Points are taken in chunks so that at most :data:`MAX_PROJECTIONS` point-segment
    pairs are in memory at once.
    """
    B, L = geom.lane_length.shape
    Q = geom.packed.shape[2]
    lanes = torch.arange(L, device=xy.device).expand(B, L)
    chunk = max(1, MAX_PROJECTIONS // max(1, B * L * Q))
    uniform = geom.uniform
    g = gather_lane(geom.packed, lanes)[:, :, None]  # [B, L, 1, Q, 9]
    ext = geom.extent[:, :, None]  # [B, L, 1, Q, 5]
    ends = geom.lane_valid[..., None]
    lo_s = geom.reach[..., 0, None] - margin
    hi = geom.reach[..., 1, None] + margin
    out = []
    for lo in chunk_starts(xy.shape[1], chunk):
        if uniform:  # constant symmetric strips: the old |lat| <= width / 2 test, exactly
            s, lat = project_many(geom, lanes, xy[:, lo : lo + chunk])  # [B, L, m]
            inside = lat.abs() <= geom.width[..., None] / 2 + margin
        else:
            tc, lat, dist2 = _project_segments(g, xy[:, None, lo : lo + chunk])  # [B, L, m, Q]
            seg = dist2.argmin(-1, keepdim=True)
            s = (g[..., 6].expand_as(tc).gather(-1, seg) + tc.gather(-1, seg)).squeeze(-1)
            lat = lat.gather(-1, seg).squeeze(-1)
            row = ext.expand(*tc.shape, 5).gather(-2, seg[..., None].expand(*seg.shape, 5))
            row = row.squeeze(-2)  # [B, L, m, 5]: the nearest segment's extent
            t = torch.minimum(tc.gather(-1, seg).squeeze(-1).clamp(min=0), row[..., 0])
            left = torch.addcmul(row[..., 1], row[..., 2], t)
            right = torch.addcmul(row[..., 3], row[..., 4], t)
            inside = (-lat <= left + margin) & (lat <= right + margin)
        inside = inside & (s >= lo_s) & (s <= hi) & ends
        out.append(inside.any(1))
    return torch.cat(out, 1)


def _boxes_off_road_straight(
    geom: LaneGeometry, box: torch.Tensor, margin: float, chunk: int
) -> torch.Tensor:
    """:func:`boxes_off_road` where every lane is one straight segment (P = 2, highway worlds).

    Same test as :func:`on_road` (on one segment, s = t and no nearest-segment search is
    needed), point by point: t = (p - p0) . d, lat = (p - p0) x d, inside lane l iff
    |lat| <= w_l / 2 + margin and reach_lo - margin <= t <= reach_hi + margin. Evaluated for
    every lane at once on chunks of ``chunk`` scenarios (about ``max_pairs`` corner-lane pairs
    live). box [B, K, 5] -> [B, K].
    """
    if not geom.uniform:
        return _boxes_off_road_straight_extent(geom, box, margin, chunk)
    lane = (slice(None), slice(None), None, None)  # [b, L] -> [b, L, 1, 1]
    sx, sy = geom.start[..., 0, 0][lane], geom.start[..., 0, 1][lane]
    ux, uy = geom.direction[..., 0, 0][lane], geom.direction[..., 0, 1][lane]
    never = torch.full_like(geom.width, -1.0)
    half = torch.where(geom.lane_valid, geom.width / 2 + margin, never)[lane]  # invalid: nothing
    lo_t, hi = (geom.reach[..., 0] - margin)[lane], (geom.reach[..., 1] + margin)[lane]
    out = []
    for lo in chunk_starts(box.shape[0], chunk):
        sl = slice(lo, lo + chunk)
        px, py = corner_xy(box[sl][:, None])  # [b, 1, K, 4] each
        dx, dy = px - sx[sl], py - sy[sl]  # [b, L, K, 4]
        t = torch.addcmul(dx * ux[sl], dy, uy[sl])
        lat = torch.addcmul(dy * ux[sl], dx, uy[sl], value=-1).abs_()
        hit = (lat <= half[sl]) & (t >= lo_t[sl]) & (t <= hi[sl])
        out.append(~hit.any(1).all(-1))
    return torch.cat(out, 0)


def _boxes_off_road_straight_extent(
    geom: LaneGeometry, box: torch.Tensor, margin: float, chunk: int
) -> torch.Tensor:
    """:func:`_boxes_off_road_straight` for lanes with their own (left, right) half-widths:
    inside lane l iff -left(t) - margin <= lat <= right(t) + margin, t clamped to [0, length]
    for the half-widths, and reach_lo - margin <= t <= reach_hi + margin. box [B, K, 5] ->
    [B, K]."""
    lane = (slice(None), slice(None), None, None)  # [b, L] -> [b, L, 1, 1]
    sx, sy = geom.start[..., 0, 0][lane], geom.start[..., 0, 1][lane]
    ux, uy = geom.direction[..., 0, 0][lane], geom.direction[..., 0, 1][lane]
    e = geom.extent[..., 0, :]  # [B, L, 5]
    never = torch.full_like(geom.width, -torch.inf)
    l0 = torch.where(geom.lane_valid, e[..., 1] + margin, never)[lane]  # invalid: nothing
    r0 = torch.where(geom.lane_valid, e[..., 3] + margin, never)[lane]
    length, dl, dr = e[..., 0][lane], e[..., 2][lane], e[..., 4][lane]
    lo_t, hi = (geom.reach[..., 0] - margin)[lane], (geom.reach[..., 1] + margin)[lane]
    out = []
    for lo in chunk_starts(box.shape[0], chunk):
        sl = slice(lo, lo + chunk)
        px, py = corner_xy(box[sl][:, None])  # [b, 1, K, 4] each
        dx, dy = px - sx[sl], py - sy[sl]  # [b, L, K, 4]
        t = torch.addcmul(dx * ux[sl], dy, uy[sl])
        lat = torch.addcmul(dy * ux[sl], dx, uy[sl], value=-1)
        tw = torch.minimum(t.clamp(min=0), length[sl])
        left = torch.addcmul(l0[sl], dl[sl], tw)
        right = torch.addcmul(r0[sl], dr[sl], tw)
        hit = (-lat <= left) & (lat <= right) & (t >= lo_t[sl]) & (t <= hi[sl])
        out.append(~hit.any(1).all(-1))
    return torch.cat(out, 0)


def beyond_open_end(
    lane_xy: torch.Tensor,
    lane_valid: torch.Tensor,
    lane_open: torch.Tensor,
    lane: torch.Tensor,
    xy: torch.Tensor,
) -> torch.Tensor:
    """Whether points lie beyond an open end of their lane: past its last point along its last
    segment, (p - p_end) . u_end > 0, where the end is open, or before its first point,
    (p - p_start) . u_start < 0, where the start is open (``Scenario.lane_open``: the map stops
    there, the road does not, so what lies beyond is unknown, not off road).

    lane_xy [B, L, P, 2], lane_valid [B, L, P] (a prefix), lane_open [B, L, 2], lane [B] (-1:
    none, never beyond), xy [B, 2] -> bool [B].
    """
    pts = gather_lane(lane_xy, lane[:, None])[:, 0]  # [B, P, 2]
    n = gather_lane(lane_valid, lane[:, None])[:, 0].sum(-1)  # [B]
    opened = gather_lane(lane_open, lane[:, None])[:, 0] & (lane >= 0)[:, None] & (n >= 2)[:, None]
    last = (n - 1).clamp(min=1)
    idx = torch.stack([torch.zeros_like(last), torch.ones_like(last), last - 1, last], -1)
    p = pts.gather(1, idx[..., None].expand(-1, -1, 2))  # [B, 4, 2]: p0, p1, p_{n-2}, p_{n-1}
    past_end = ((xy - p[:, 3]) * (p[:, 3] - p[:, 2])).sum(-1) > 0
    before_start = ((xy - p[:, 0]) * (p[:, 1] - p[:, 0])).sum(-1) < 0
    return (past_end & opened[:, 1]) | (before_start & opened[:, 0])


def boxes_off_road(
    geom: LaneGeometry, box: torch.Tensor, margin: float = 0.0, max_pairs: int = 1 << 18
) -> torch.Tensor:
    """True where a corner of an oriented box is off the drivable area (the union of the lanes
    between their real boundaries, :func:`on_road`), chunked over the batch so that about ``max_pairs`` point-segment
    pairs are live at once; straight single-segment maps take a faster path with the same result.

    box [B, ..., 5] (x, y, yaw, length, width) -> bool [B, ...].
    """
    b, lead = box.shape[0], box.shape[1:-1]
    flat = box.reshape(b, -1, 5)
    k = flat.shape[1]
    n_lanes, n_seg = geom.valid.shape[1:]
    step = max(1, max_pairs // max(1, n_lanes * n_seg * k * 4))
    if n_seg == 1:
        return _boxes_off_road_straight(geom, flat, margin, step).view(b, *lead)
    geom.uniform  # noqa: B018 - computed once here, kept by the row slices below
    out = []
    for lo in chunk_starts(b, step):
        sl = slice(lo, lo + step)
        sub = geom.rows(sl)
        corners = box_corners(flat[sl]).reshape(-1, k * 4, 2)
        out.append(~on_road(sub, corners, margin).view(-1, k, 4).all(-1))
    return torch.cat(out, 0).view(b, *lead)


def project_all(geom: LaneGeometry, xy: torch.Tensor, with_segment: bool = False):
    """Coordinates of M points on every lane, with the lane heading there (chunked like
    :func:`on_road`). xy [B, M, 2] -> (s, lat, heading), each [B, L, M]; ``with_segment``: and
    the index of the segment each was measured on (long [B, L, M])."""
    B, L = geom.lane_length.shape
    Q = geom.packed.shape[2]
    lanes = torch.arange(L, device=xy.device).expand(B, L)
    chunk = max(1, MAX_PROJECTIONS // max(1, B * L * Q))
    outs = []
    g = gather_lane(geom.packed, lanes)[:, :, None]  # [B, L, 1, Q, 9]
    for lo in chunk_starts(xy.shape[1], chunk):
        tc, lat, dist2 = _project_segments(g, xy[:, None, lo : lo + chunk])
        seg = dist2.argmin(-1, keepdim=True)
        rows = g.expand(*tc.shape, g.shape[-1]).gather(-2, seg[..., None].expand(*seg.shape, 9))
        rows = rows.squeeze(-2)  # [B, L, m, 9]: the chosen segment of each lane
        s = rows[..., 6] + tc.gather(-1, seg).squeeze(-1)
        heading = torch.atan2(rows[..., 3], rows[..., 2])
        outs.append((s, lat.gather(-1, seg).squeeze(-1), heading, seg.squeeze(-1)))
    return tuple(torch.cat([o[i] for o in outs], -1) for i in range(4 if with_segment else 3))


def track_lane(
    geom: LaneGeometry,
    lane: torch.Tensor,
    candidates: torch.Tensor,
    xy: torch.Tensor,
    coords: LaneCoords | None = None,
    index: torch.Tensor | None = None,
) -> torch.Tensor:
    """Update the lane a vehicle is on by choosing the closest among candidate lanes.

    Approximates highway-env's per-step ``get_closest_lane_index`` over a short candidate list
    (current lane, its neighbours and successors, the target lane). lane [B, K];
    candidates [B, K, C] (-1 = none); xy [B, K, 2]; ``coords`` / ``index`` [B, K]: the points'
    coordinates already computed (:func:`project_points`), xy being point ``index`` of them.
    Returns [B, K].
    """
    B, K, C = candidates.shape
    cand = candidates.clamp(min=0).reshape(B, K * C)
    if coords is not None:  # the points' coordinates are known on every lane
        s, lat = coords.at(cand, index[:, :, None].expand(B, K, C).reshape(B, K * C))
    else:
        s, lat, _ = project(geom, cand, xy[:, :, None].expand(B, K, C, 2).reshape(B, K * C, 2))
    length = gather_lane(geom.lane_length, cand)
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
        gather_lane(lane_left, lane)[..., None],
        gather_lane(lane_right, lane)[..., None],
        gather_lane(lane_succ, lane),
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
            cur = torch.where(cur >= 0, gather_lane(side, cur), cur)
            count = count + (cur >= 0).long()
    return count
