"""Undrivable: a fixed-size undrivable box (a parked car, a construction zone) in the first free
region slot, placed in the AV's lane coordinates at t_now.

Parameters (``params[:, i]`` in [-1, 1], mapped linearly x = lo + (p + 1) / 2 (hi - lo)), in the
order of :data:`PARAM_NAMES`:

0. ``longitudinal``: arc length ahead (+) / behind (-) of the AV's projection on its lane
   [-max_behind, max_ahead] [m].
1. ``lateral``: offset from that lane's centre [-max_lat, max_lat] [m] (+ = driver's right), so
   the box can sit on a neighbouring lane or the shoulder.
2. ``heading``: offset from the lane heading there [-max_heading, max_heading] [rad].

The AV's lane is :func:`~marl_edit.edits.add_agent.av_lane`. Gates, first failing reason per
row: BAD_NUMBER, NO_FREE_SLOT (every region slot taken), TOO_MANY_REGIONS (the scene holds
``max_regions_per_scene`` already), NO_LANE (the scenario has no lane), START_OVERLAP (the box
overlaps an agent valid at t_now, the AV included), then the region rules of
:mod:`marl_edit.sim.region_rules` (the same rules the violations metric applies to every
method's scenes): REGION_OVERLAP (another region), DRIVEN_THROUGH (another agent's logged box
passes through it: its history always, its future unless ``reacting_traffic``), MISALIGNED
(turned more than ``max_heading_error`` from the lane it stands on), BETWEEN_LANES (neither
centred in a lane nor on the shoulder beyond an outermost lane), IN_STOPPING_DISTANCE (in the
AV's stopping path: straight ahead, along its lane and along the target lane of a lane change
in progress, over v t_r + v^2 / (2 av_brake)). A parked car the AV could not stop for, or that
other traffic has driven through, is neither plausible nor a failure of the planner.
``EditResult.agent`` is -1 in every row.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int, check_number
from marl_edit.edits import base
from marl_edit.edits.add_agent import av_lane
from marl_edit.edits.base import EditResult, Reason
from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import overlap_with
from marl_edit.sim.region_rules import RegionRules, check_regions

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
    max_ahead: float = 100.0
    """Largest longitudinal offset ahead of the AV, along the AV's lane [m]."""
    max_lat: float = 4.5
    """Largest |lateral offset| from the AV's lane centre [m]."""
    max_heading: float = 0.1
    """Largest |heading offset| from the lane heading [rad]."""
    av_brake: float = 7.0
    """Deceleration [m/s^2] of the stopping-distance check (0.7 g, an emergency stop on a dry
    road); 0 switches the check off."""
    av_reaction_time: float = 0.5
    """The AV's reaction time before it brakes, in the stopping-distance check [s]."""
    max_heading_error: float = 0.1
    """Largest turn of the box from the lane it stands on [rad] (modulo pi)."""
    lane_centre_tolerance: float = 0.5
    """Largest distance of an in-lane box's centre from its lane's centre [m]."""
    shoulder_intrusion: float = 1.0
    """Largest width of an outermost lane a box on the shoulder may cover [m]."""
    max_regions_per_scene: int = 2
    """Largest number of regions in one scene."""
    reacting_traffic: bool | None = None
    """The closed loop's traffic reacts to regions (replay-IDM, IDM), so the logged futures of
    the agents driving at t_now are not held against a box (DRIVEN_THROUGH checks their history
    only; agents entering later are held to their logs). None: not known, checked as False;
    the editing env sets it from its traffic mode."""

    def __post_init__(self):
        name = type(self).__name__
        for f in ("length", "width"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0)
        for f in ("max_behind", "max_ahead", "max_lat", "max_heading", "av_brake"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        for f in ("av_reaction_time", "shoulder_intrusion"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        for f in ("max_heading_error", "lane_centre_tolerance"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0)
        check_int(f"{name}.max_regions_per_scene", self.max_regions_per_scene, 1)
        if self.reacting_traffic is not None and not isinstance(self.reacting_traffic, bool):
            raise ConfigError(
                f"{name}.reacting_traffic must be a bool or None, got {self.reacting_traffic!r}"
            )

    def rules(self) -> RegionRules:
        """The region rules this config's gates apply."""
        return RegionRules(
            max_heading_error=self.max_heading_error,
            lane_centre_tolerance=self.lane_centre_tolerance,
            shoulder_intrusion=self.shoulder_intrusion,
            reaction_time=self.av_reaction_time,
            brake=self.av_brake,
            max_regions=self.max_regions_per_scene,
        )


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
    count = sc.region_valid.sum(-1)
    r_many = base.code(count >= cfg.max_regions_per_scene, Reason.TOO_MANY_REGIONS)

    m = torch.arange(sc.region_valid.shape[1], device=sc.device)[None] == slot[:, None]  # [B, R]
    edited = sc.replace(
        region_box=torch.where(m[..., None], box.to(sc.region_box.dtype), sc.region_box),
        region_valid=sc.region_valid | m,
    )
    # reacting traffic: the agents driving at t_now (IDM's reactive set; replay-IDM's agents
    # entering later react too, but are held to their logs here: the stricter reading)
    reacts = sc.agent_valid[:, :, t0] if cfg.reacting_traffic else None
    rules = check_regions(
        edited, geom, cfg.rules(), slots=slot.clamp(min=0)[:, None], reacts=reacts
    )
    r_rules = [base.code(rules[name][:, 0], reason) for name, reason in RULE_REASONS]
    reason = base.first_reason(r_bad, r_slot, r_many, r_lane, r_overlap, *r_rules)
    return base.result(sc, edited, reason, none)


RULE_REASONS = (
    ("overlap", Reason.REGION_OVERLAP),
    ("driven_through", Reason.DRIVEN_THROUGH),
    ("misaligned", Reason.MISALIGNED),
    ("between_lanes", Reason.BETWEEN_LANES),
    ("in_stopping_path", Reason.IN_STOPPING_DISTANCE),
)
"""The region rules the edit gates on (``too_many`` is checked on the count before the box is
placed) and the reason each refusal reports, in order."""
