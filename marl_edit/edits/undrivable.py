"""Undrivable: a fixed-size undrivable box (a parked car, a construction zone) in the first free
region slot, placed in the AV's lane coordinates at t_now.

Parameters (``params[:, i]`` in [-1, 1], mapped linearly x = lo + (p + 1) / 2 (hi - lo)), in the
order of :data:`PARAM_NAMES`:

0. ``longitudinal``: arc length ahead (+) / behind (-) of the AV's projection on its lane
   [-max_behind, max_ahead] [m].
1. ``lateral``: offset from that lane's centre [-max_lat, max_lat] [m] (+ = driver's right), so
   the box can sit on a neighbouring lane or the shoulder.
2. ``heading``: offset from the lane heading there [-max_heading, max_heading] [rad].

The AV's lane is :func:`~marl_edit.edits.add_agent.av_lane`. Checks, first failing reason per
row: BAD_NUMBER, NO_FREE_SLOT (every region slot taken), NO_LANE (the scenario has no lane),
START_OVERLAP (the box overlaps an agent valid at t_now, the AV included), IN_STOPPING_DISTANCE
(the box overlaps the AV's straight stopping path: its box swept along its heading over
v^2 / (2 av_brake) from its speed v at t_now; a parked car the AV could not stop for is neither
plausible nor a failure of the planner). The box is not
checked against the drivable area or other regions, nor against agents' later steps (blocking a
car's logged path is what the op is for). ``EditResult.agent`` is -1 in every row.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.config.fields import check_number
from marl_edit.edits import base
from marl_edit.edits.add_agent import av_lane
from marl_edit.edits.base import EditResult, Reason
from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import overlap_with

PARAM_NAMES = ("longitudinal", "lateral", "heading")
NUM_PARAMS = len(PARAM_NAMES)


@dataclasses.dataclass(frozen=True)
class UndrivableConfig:
    """Size of the undrivable box and the ranges of its placement (default: a parked car)."""

    length: float = 4.8
    """Box length along its heading [m]."""
    width: float = 1.9
    """Box width [m]."""
    max_behind: float = 10.0
    """Largest longitudinal offset behind the AV, along the AV's lane [m]."""
    max_ahead: float = 60.0
    """Largest longitudinal offset ahead of the AV, along the AV's lane [m]."""
    max_lat: float = 4.0
    """Largest |lateral offset| from the AV's lane centre [m]."""
    max_heading: float = 0.3
    """Largest |heading offset| from the lane heading [rad]."""
    av_brake: float = 7.0
    """Deceleration [m/s^2] of the stopping-distance check (0.7 g, an emergency stop on a dry
    road); 0 switches the check off."""

    def __post_init__(self):
        name = type(self).__name__
        for f in ("length", "width"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0)
        for f in ("max_behind", "max_ahead", "max_lat", "max_heading", "av_brake"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)


PARKED_CAR = UndrivableConfig()
"""A parked car, 4.8 m x 1.9 m (the default)."""
CONSTRUCTION_ZONE = UndrivableConfig(length=15.0, width=3.0)
"""A lane closure, 15 m x 3 m: most of a 3.5-4 m lane over three car lengths."""


def apply(
    scenario: Scenario,
    agent: torch.Tensor,
    params: torch.Tensor,
    cfg: UndrivableConfig = UndrivableConfig(),
    *,
    seed: torch.Tensor,
    geometry: L.LaneGeometry | None = None,
    model=None,
) -> EditResult:
    """Place one undrivable box per row (module docstring). ``agent``, ``seed`` and ``model``
    are ignored. params [B, NUM_PARAMS] -> EditResult with ``agent`` -1."""
    del seed, model
    sc = scenario
    B, t0, dtype = sc.batch_size, sc.t_now, sc.dtype
    geom = geometry if geometry is not None else L.LaneGeometry.from_scenario(sc)
    none = torch.full((B,), -1, dtype=torch.long, device=sc.device)

    finite = base.finite_params(params)
    p = torch.where(torch.isfinite(params), params, torch.zeros_like(params))
    p = p.to(dtype).clamp(-1.0, 1.0)
    p = torch.where(finite[:, None], p, torch.zeros_like(p))
    ok = torch.full_like(none, Reason.OK)
    r_bad = torch.where(finite, ok, torch.full_like(none, Reason.BAD_NUMBER))

    slot = base.first_free_slot(sc.region_valid)
    r_slot = torch.where(slot >= 0, ok, torch.full_like(none, Reason.NO_FREE_SLOT))

    lane = av_lane(sc, geom)
    r_lane = torch.where(lane >= 0, ok, torch.full_like(none, Reason.NO_LANE))
    lane = lane.clamp(min=0)[:, None]  # [B, 1]

    s_av, _, _ = L.project(geom, lane, sc.agent_xy[:, base.AV, t0, None])
    s = s_av + base.to_range(p[:, 0:1], -cfg.max_behind, cfg.max_ahead)
    lat = base.to_range(p[:, 1:2], -cfg.max_lat, cfg.max_lat)
    xy = L.position_at(geom, lane, s, lat)  # [B, 1, 2]
    yaw = L.heading_at(geom, lane, s) + base.to_range(p[:, 2:3], -cfg.max_heading, cfg.max_heading)
    size = torch.tensor([cfg.length, cfg.width], dtype=dtype, device=sc.device).expand(B, 1, 2)
    box = torch.cat([xy, yaw[..., None], size], -1)  # [B, 1, 5]

    hit = overlap_with(box, sc.agent_box[:, :, t0], sc.agent_valid[:, :, t0])[:, 0].any(-1)
    r_overlap = torch.where(hit, torch.full_like(none, Reason.START_OVERLAP), ok)
    r_stop = ok
    if cfg.av_brake > 0:
        path = stopping_path(sc, cfg.av_brake)  # [B, 1, 5]
        blocked = overlap_with(box, path, sc.agent_valid[:, base.AV, t0, None])[:, 0, 0]
        r_stop = torch.where(blocked, torch.full_like(none, Reason.IN_STOPPING_DISTANCE), ok)

    m = torch.arange(sc.region_valid.shape[1], device=sc.device)[None] == slot[:, None]  # [B, R]
    edited = sc.replace(
        region_box=torch.where(m[..., None], box.to(sc.region_box.dtype), sc.region_box),
        region_valid=sc.region_valid | m,
    )
    reason = base.first_reason(r_bad, r_slot, r_lane, r_overlap, r_stop)
    return base.result(sc, edited, reason, none)


def stopping_path(sc: Scenario, brake: float) -> torch.Tensor:
    """The AV's box swept straight along its heading over its stopping distance
    v^2 / (2 brake) from t_now (v = its speed then, >= 0). [B] -> boxes [B, 1, 5]."""
    t0 = sc.t_now
    xy = sc.agent_xy[:, base.AV, t0]
    yaw = sc.agent_yaw[:, base.AV, t0]
    v = sc.agent_speed[:, base.AV, t0].clamp(min=0.0)
    length, width = sc.agent_size[:, base.AV, 0], sc.agent_size[:, base.AV, 1]
    d = v * v / (2.0 * brake)
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    centre = xy + heading * (0.5 * d)[:, None]
    return torch.stack([centre[:, 0], centre[:, 1], yaw, length + d, width], -1)[:, None]
