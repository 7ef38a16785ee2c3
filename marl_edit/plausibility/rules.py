"""Common-sense rules for an added agent: on a lane, heading along it, not too close to others.

An AddAgent edit that a learned model scores as plausible can still put a car across two lanes or
against the traffic; these three batched checks catch that cheaply. At step ``t`` (default
``t_now``) for agent a of every scenario:

- **on_lane**: the centre lies on its closest lane (closest by |lateral offset| + overshoot past
  the ends + heading error, as highway-env's ``get_closest_lane_index``):
  |lat| <= lane_width / 2 + ``lane_margin`` and 0 <= s <= lane length (+ margin).
- **heading**: |wrap(yaw - lane heading at s)| <= ``max_heading_error`` (30 deg).
- **gap**: the smallest distance between the agent's box and any other valid agent's box is at
  least ``min_gap`` (2 m). Box distance = 0 when the boxes overlap (SAT), else the minimum over
  the corner-to-edge distances of both boxes (exact for two disjoint convex polygons).

:func:`check_added_agent` returns ``ok [B]`` (all rules pass) and per-rule *violation* flags.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from marl_edit.geometry import lanes as L
from marl_edit.geometry import wrap_angle
from marl_edit.plausibility.features import as_agent_index
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import box_corners, obb_overlap

RULES = ("on_lane", "heading", "gap")


@dataclasses.dataclass(frozen=True)
class CommonSenseConfig:
    max_heading_error: float = math.radians(30.0)
    """Largest |yaw - lane heading| [rad]."""
    min_gap: float = 2.0
    """Smallest box-to-box distance to any other agent [m]."""
    lane_margin: float = 0.0
    """Slack on |lateral offset| <= width / 2 and on the lane ends [m]."""


@dataclasses.dataclass(frozen=True)
class RuleCheck:
    """Outcome of :func:`check_added_agent`."""

    ok: torch.Tensor
    """All rules pass. Shape: [B]."""
    violations: dict[str, torch.Tensor]
    """Rule name -> True where violated. Each shape: [B]."""
    lateral: torch.Tensor
    """Signed lateral offset from the closest lane's centreline [m]. Shape: [B]."""
    heading_error: torch.Tensor
    """wrap(yaw - lane heading) [rad]. Shape: [B]."""
    gap: torch.Tensor
    """Smallest box distance to another valid agent [m] (inf if none). Shape: [B]."""
    lane: torch.Tensor
    """Index of the closest lane. Shape: [B]."""

    def reasons(self) -> list[list[str]]:
        """Per scenario, the names of the violated rules (for logs and edit records)."""
        flags = torch.stack([self.violations[r] for r in RULES], -1).tolist()
        return [[r for r, f in zip(RULES, row, strict=True) if f] for row in flags]


def point_segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|p - (a + t (b - a))| with t = clamp((p - a).(b - a) / |b - a|^2, 0, 1). [..., 2] -> [...]."""
    u = b - a
    t = (((p - a) * u).sum(-1) / (u * u).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    return (p - a - t[..., None] * u).norm(dim=-1)


def box_distance(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Distance between oriented boxes (x, y, yaw, length, width) [m]; 0 if they overlap.

    d = 0 if SAT overlap else min over corners c of A and edges e of B (and vice versa) of
    dist(c, e). Leading dims broadcast: [..., 5] x [..., 5] -> [...].
    """
    box_a, box_b = torch.broadcast_tensors(box_a, box_b)
    ca, cb = box_corners(box_a), box_corners(box_b)  # [..., 4, 2]

    def corner_to_edges(c: torch.Tensor, poly: torch.Tensor) -> torch.Tensor:
        a, b = poly, poly.roll(-1, dims=-2)  # edges k -> k+1
        d = point_segment_distance(c[..., :, None, :], a[..., None, :, :], b[..., None, :, :])
        return d.flatten(-2).amin(-1)

    d = torch.minimum(corner_to_edges(ca, cb), corner_to_edges(cb, ca))
    return torch.where(obb_overlap(box_a, box_b), torch.zeros_like(d), d)


def check_added_agent(
    scenario: Scenario,
    agent_index: int | torch.Tensor,
    cfg: CommonSenseConfig = CommonSenseConfig(),
    t: int | None = None,
    geometry: L.LaneGeometry | None = None,
) -> RuleCheck:
    """Check agent ``agent_index`` (int or LongTensor[B]) of every scenario at step ``t``."""
    sc = scenario
    t = sc.t_now if t is None else t
    B, N = sc.batch_size, sc.num_agents
    dev = sc.device
    ai = as_agent_index(agent_index, B, dev)
    ar = torch.arange(B, device=dev)
    geom = geometry or L.LaneGeometry.from_scenario(sc)
    xy = sc.agent_xy[ar, ai, t][:, None]  # [B, 1, 2]
    yaw = sc.agent_yaw[ar, ai, t][:, None]
    has_lane = geom.lane_valid.any(-1)  # [B]
    lane = L.closest_lane(geom, xy, yaw)  # [B, 1]
    s, lat, _ = L.project(geom, lane, xy)
    length = L.gather_lane(geom.lane_length, lane)
    width = L.gather_lane(geom.width, lane)
    m = cfg.lane_margin
    on_lane = (lat.abs() <= width / 2 + m) & (s >= -m) & (s <= length + m) & has_lane[:, None]
    h = L.heading_at(geom, lane, s.clamp(min=0.0))
    err = wrap_angle(yaw - h)
    heading_ok = (err.abs() <= cfg.max_heading_error) & has_lane[:, None]

    box = sc.agent_box[:, :, t]  # [B, N, 5]
    me = box[ar, ai][:, None]  # [B, 1, 5]
    d = box_distance(me, box)  # [B, N]
    others = sc.agent_valid[:, :, t] & (torch.arange(N, device=dev)[None] != ai[:, None])
    d = torch.where(others, d, torch.full_like(d, math.inf))
    gap = d.amin(-1)
    violations = {
        "on_lane": ~on_lane[:, 0],
        "heading": ~heading_ok[:, 0],
        "gap": ~(gap >= cfg.min_gap),
    }
    ok = ~(violations["on_lane"] | violations["heading"] | violations["gap"])
    return RuleCheck(
        ok=ok,
        violations=violations,
        lateral=lat[:, 0],
        heading_error=err[:, 0],
        gap=gap,
        lane=lane[:, 0],
    )
