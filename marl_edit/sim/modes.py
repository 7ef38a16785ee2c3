"""Failure modes: what kind of crash a drive ended in, from rules on the drive.

The modes follow the NHTSA pre-crash scenario typology (Najm, Smith and Yanagisawa, *Pre-Crash
Scenario Typology for Crash Avoidance Research*, DOT HS 810 767, 2007) and the car-to-car test
scenarios of Euro NCAP's AEB protocols (CCRs / CCRm / CCRb rear-end, CCFtap turn across path,
CCCscp crossing straight, cut-in), reduced to what the simulator can tell apart:

=========================  =============================================================  =====
mode                        the AV's first collision                                       NHTSA
=========================  =============================================================  =====
``lead_stopped``            runs into a vehicle ahead in its lane that is standing         LVS
``lead_decelerating``       runs into a vehicle ahead in its lane that was braking         LVD
``lead_slower``             runs into a slower vehicle ahead in its lane                    LVM
``cut_in``                  a vehicle from a neighbouring lane moved into the AV's lane    lane change
``av_lane_change``          the AV moved across lanes into a vehicle                       lane change
``merging_vehicle``         a vehicle from a lane that ends (an on-ramp) moved in          merge
``straight_crossing``       a vehicle crossing the AV's path at an angle, neither turning  SCP
``turn_across_path``        one of the two turned across the other's path                  LTAP/OD
``static_in_path``          a static obstacle (a region, a parked object) in its lane      object
``left_path_obstacle``      the AV left its lane or the road and hit a static obstacle     road departure
``other``                   anything else (hit from behind, head-on, a side swipe)         other
=========================  =============================================================  =====

Rules, on the AV's drive and the party it hit first (``Rollout.collided_with``), at the contact
state ``c`` (the state after the first collision step) and ``w`` = ``WINDOW_S`` earlier (or the
first state the party was logged, if later), with lateral offsets measured on the AV's lane at
``w`` (``L.closest_lane`` with heading):

1. A static party (a region; an ``AgentType.STATIC`` agent; a non-vehicle agent that never
   moves): ``left_path_obstacle`` if the AV moved more than ``LATERAL_MOVE`` sideways in the
   window, or its centre is outside its lane at contact, or it had gone off road; else
   ``static_in_path``.
2. A vehicle at an angle (headings more than ``CROSSING_YAW`` apart at contact, or opposite,
   more than ``OPPOSITE_YAW``, at ``w``): ``turn_across_path`` if either turned by more than
   ``TURN_YAW`` in the window; ``straight_crossing`` if the angle at contact is within
   [``CROSSING_YAW``, pi - ``CROSSING_YAW``]; else ``other`` (head-on).
3. A vehicle in the same direction that started outside the AV's lane (centre more than half a
   lane width off it at ``w``) and moved more than ``LATERAL_MOVE`` sideways towards the AV,
   more than the AV moved: ``merging_vehicle`` where its lane at ``w`` is no lane of the AV's
   road (not reached from the AV's lane through left and right neighbours) or ends (no
   successor, a closed end) within ``MERGE_END`` ahead of it, else ``cut_in``.
4. The AV moved more than ``LATERAL_MOVE`` sideways: ``av_lane_change``.
5. Both in the AV's lane at ``w`` and at contact, the party ahead, a front contact: the lead
   vehicle modes, by its speed at contact (below ``STOPPED_SPEED``: stopped) and its mean
   deceleration over the last ``DECEL_WINDOW_S`` (above ``DECEL``: decelerating).
6. Anything else: ``other``.

Every rule reads tensors of the whole batch (no loop over drives); :func:`classify` returns the
mode and the evidence each rule read, which the failure stories print.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import torch

from marl_edit.geometry import lanes as L
from marl_edit.geometry import wrap_angle
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.contact import Contact

WINDOW_S = 3.0
"""How far before the contact the rules look back [s]."""
LATERAL_MOVE = 1.0
"""Sideways motion in the window that counts as moving across lanes [m]."""
CROSSING_YAW = math.radians(45.0)
"""Heading difference at contact above which the party crosses the AV's path [rad]."""
OPPOSITE_YAW = math.radians(135.0)
"""Heading difference at the window's start above which the party came the other way [rad]."""
TURN_YAW = math.radians(30.0)
"""Heading change in the window that counts as a turn [rad]."""
STOPPED_SPEED = 0.5
"""A lead vehicle slower than this at contact is standing [m/s]."""
DECEL_WINDOW_S = 2.0
"""Window of the lead vehicle's mean deceleration before contact [s]."""
DECEL = 1.0
"""Mean deceleration above which a lead vehicle was braking [m/s^2]."""
MERGE_END = 150.0
"""A lane that ends within this distance ahead of a vehicle is a merging lane [m]."""
STATIC_SPEED = 0.1
"""A non-vehicle agent that never drives faster than this is a static object [m/s]."""


class Mode(enum.IntEnum):
    """Failure modes (module docstring); ``NONE`` for a drive without a collision."""

    NONE = 0
    LEAD_STOPPED = 1
    LEAD_DECELERATING = 2
    LEAD_SLOWER = 3
    CUT_IN = 4
    AV_LANE_CHANGE = 5
    MERGING_VEHICLE = 6
    STRAIGHT_CROSSING = 7
    TURN_ACROSS_PATH = 8
    STATIC_IN_PATH = 9
    LEFT_PATH_OBSTACLE = 10
    OTHER = 11

    @property
    def label(self) -> str:
        """The mode's name in files and reports (``lead_stopped``, ...)."""
        return {Mode.LEFT_PATH_OBSTACLE: "left_path_obstacle"}.get(self, self.name.lower())

    @property
    def description(self) -> str:
        """One sentence: what the AV's first collision was."""
        return DESCRIPTIONS[self]

    @staticmethod
    def of_label(label: str) -> Mode:
        for m in Mode:
            if m.label == label:
                return m
        raise ValueError(f"unknown failure mode {label!r}: one of {[m.label for m in Mode]}")


DESCRIPTIONS = {
    Mode.NONE: "no collision",
    Mode.LEAD_STOPPED: "the AV ran into a standing vehicle ahead in its lane",
    Mode.LEAD_DECELERATING: "the AV ran into a braking vehicle ahead in its lane",
    Mode.LEAD_SLOWER: "the AV ran into a slower vehicle ahead in its lane",
    Mode.CUT_IN: "a vehicle from a neighbouring lane cut in ahead of the AV",
    Mode.AV_LANE_CHANGE: "the AV changed lanes into a vehicle",
    Mode.MERGING_VEHICLE: "a vehicle merged into the AV's lane from a lane that ends",
    Mode.STRAIGHT_CROSSING: "a vehicle crossed the AV's path",
    Mode.TURN_ACROSS_PATH: "a vehicle turned across the AV's path (or the AV across its)",
    Mode.STATIC_IN_PATH: "the AV ran into a static obstacle in its lane",
    Mode.LEFT_PATH_OBSTACLE: "the AV left its lane into a static obstacle",
    Mode.OTHER: "another kind of collision (hit from behind, head-on, a side swipe)",
}


@dataclasses.dataclass(frozen=True)
class Modes:
    """:func:`classify`'s result. Shapes [B]."""

    mode: torch.Tensor
    """:class:`Mode` codes (long)."""
    static: torch.Tensor
    """The party hit is static (a region, a static object)."""
    region: torch.Tensor
    """The party hit is an undrivable region."""
    party: torch.Tensor
    """The agent index hit (>= 1), or the region index (``region``), -1 where none."""
    contact_step: torch.Tensor
    """The state index of the contact (``first_collision + 1``), -1 where none."""
    av_speed: torch.Tensor
    """The AV's speed at contact [m/s]."""
    party_speed: torch.Tensor
    """The party's speed at contact [m/s] (0 for a region)."""
    party_decel: torch.Tensor
    """The party's mean deceleration over the last ``DECEL_WINDOW_S`` [m/s^2]."""
    av_lateral: torch.Tensor
    """The AV's sideways motion in the window, on its lane at the window's start [m]."""
    party_lateral: torch.Tensor
    """The party's sideways motion in the window, on the same lane [m]."""
    lateral_closing: torch.Tensor
    """How much the sideways gap between the AV and the party closed in the window [m]."""
    yaw_at_contact: torch.Tensor
    """The party's heading minus the AV's at contact, wrapped [rad]."""
    gap_ahead: torch.Tensor
    """The party's arc length minus the AV's on the AV's lane at contact [m]."""

    def labels(self) -> list[str]:
        return [Mode(int(m)).label for m in self.mode.tolist()]

    def row(self, b: int) -> dict:
        """Row ``b`` as plain numbers (the evidence a story prints)."""
        out = {"mode": Mode(int(self.mode[b])).label}
        for f in dataclasses.fields(self):
            if f.name == "mode":
                continue
            v = getattr(self, f.name)[b]
            out[f.name] = (
                bool(v)
                if v.dtype == torch.bool
                else (int(v) if not v.dtype.is_floating_point else round(float(v), 3))
            )
        return out


def _rows(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """t [B, T, ...] at per-row index idx [B] -> [B, ...]."""
    i = idx.view(-1, *([1] * (t.dim() - 1))).expand(-1, 1, *t.shape[2:])
    return t.gather(1, i).squeeze(1)


def classify(scenario: Scenario, drive) -> Modes:
    """The failure mode of every drive of ``drive`` (a :class:`~marl_edit.sim.rollout.Rollout`
    of ``scenario``, B rows), by the rules of the module docstring."""
    sc, B = scenario, scenario.batch_size
    dev, dt = drive.ego.device, sc.dt
    H1 = drive.ego.shape[1]
    collided = drive.first_collision >= 0
    c = torch.where(collided, drive.first_collision + 1, torch.zeros_like(drive.first_collision))
    c = c.clamp(max=H1 - 1)
    hit = drive.collided_with
    region = collided & (hit < 0)
    agent = collided & (hit > 0)
    j = torch.where(agent, hit, torch.zeros_like(hit))
    r = torch.where(region, -hit - 1, torch.zeros_like(hit))
    rows = torch.arange(B, device=dev)

    # The party's track [B, H + 1, 4]: the drive's agent j, or the region's box standing.
    track = drive.agent_state[rows, j].to(drive.ego.dtype)
    valid = drive.agent_valid[rows, j]
    rbox = sc.region_box[rows, r].to(drive.ego.dtype)
    rstate = torch.cat([rbox[:, :3], torch.zeros_like(rbox[:, :1])], -1)
    track = torch.where(region[:, None, None], rstate[:, None].expand_as(track), track)
    valid = valid | region[:, None]
    kind = sc.agent_type[rows, j]
    moving = (track[..., 3].abs() * valid).amax(1) > STATIC_SPEED
    static = region | (agent & (kind == int(AgentType.STATIC)))
    static = static | (agent & ~AgentType.vehicle_mask(kind) & ~moving)

    window = max(1, round(WINDOW_S / dt))
    first = valid.long().argmax(1)  # first state the party is logged
    w = torch.maximum((c - window).clamp(min=0), first).clamp(max=H1 - 1)
    w = torch.minimum(w, c)
    ego_w, ego_c = _rows(drive.ego, w), _rows(drive.ego, c)
    oth_w, oth_c = _rows(track, w), _rows(track, c)

    geom = L.LaneGeometry.from_scenario(sc)
    lane0 = L.closest_lane(geom, ego_w[:, None, :2].to(geom.start.dtype), ego_w[:, None, 2])
    width0 = L.gather_lane(geom.width, lane0)[:, 0]
    pts = torch.stack([ego_w[:, :2], ego_c[:, :2], oth_w[:, :2], oth_c[:, :2]], 1)
    s, lat, _ = L.project(geom, lane0.expand(B, 4), pts.to(geom.start.dtype))
    av_lat_w, av_lat_c, oth_lat_w, oth_lat_c = lat.unbind(-1)
    av_move = (av_lat_c - av_lat_w).abs()
    towards = (oth_lat_w - av_lat_w).abs() - (oth_lat_c - av_lat_c).abs()
    oth_move = (oth_lat_c - oth_lat_w).abs()
    gap = s[:, 3] - s[:, 1]

    dpsi_c = wrap_angle(oth_c[:, 2] - ego_c[:, 2])
    dpsi_w = wrap_angle(oth_w[:, 2] - ego_w[:, 2])
    turned = (wrap_angle(oth_c[:, 2] - oth_w[:, 2]).abs() > TURN_YAW) & ~static
    turned = turned | (wrap_angle(ego_c[:, 2] - ego_w[:, 2]).abs() > TURN_YAW)
    crossing = (dpsi_c.abs() > CROSSING_YAW) | (dpsi_w.abs() > OPPOSITE_YAW)
    square = (dpsi_c.abs() >= CROSSING_YAW) & (dpsi_c.abs() <= math.pi - CROSSING_YAW)

    # Lead vehicle: its speed at contact and mean deceleration over the last DECEL_WINDOW_S.
    d = max(1, round(DECEL_WINDOW_S / dt))
    earlier = torch.maximum((c - d).clamp(min=0), first).clamp(max=H1 - 1)
    span = ((c - earlier).clamp(min=1) * dt).to(track.dtype)
    v_c = oth_c[:, 3]
    decel = torch.where(c > earlier, (_rows(track, earlier)[:, 3] - v_c) / span, 0.0)

    # Merging: the party's lane at w is no lane of the AV's road, or ends soon.
    oth_lane = L.closest_lane(geom, oth_w[:, None, :2].to(geom.start.dtype), oth_w[:, None, 2])
    same_road = (oth_lane == lane0)[:, 0]
    for side in (sc.lane_left, sc.lane_right):  # the road's lanes: chains of neighbours
        lane = lane0
        for _ in range(side.shape[1]):
            lane = torch.where(lane >= 0, L.gather_lane(side, lane), lane)
            same_road = same_road | ((lane >= 0) & (lane == oth_lane))[:, 0]
    o_s, _, _ = L.project(geom, oth_lane, oth_w[:, None, :2].to(geom.start.dtype))
    to_end = (L.gather_lane(geom.lane_length, oth_lane) - o_s)[:, 0]
    succ = L.gather_lane(sc.lane_succ, oth_lane)[:, 0]  # [B, S]
    no_succ = (succ < 0).all(-1)
    open_end = L.gather_lane(sc.lane_open[..., 1], oth_lane)[:, 0]
    ends = no_succ & ~open_end & (to_end < MERGE_END)
    merging = ~same_road | ends

    half = width0 / 2
    came_in = (oth_lat_w - av_lat_w).abs() > half
    came_in = came_in & (oth_move > LATERAL_MOVE) & (towards > 0) & (oth_move > av_move)
    in_lane = (av_lat_w.abs() <= half) & (av_lat_c.abs() <= half)
    in_lane = in_lane & (oth_lat_w.abs() <= half) & (oth_lat_c.abs() <= half)
    lead = in_lane & (gap > 0) & (drive.contact == int(Contact.FRONT))
    left_path = (av_move > LATERAL_MOVE) | (av_lat_c.abs() > half)
    went_off = (drive.offroad.cumsum(1) > 0).float()
    off_before = _rows(torch.cat([torch.zeros_like(went_off[:, :1]), went_off], 1), c) > 0

    def code(m: Mode) -> torch.Tensor:
        return torch.full((B,), int(m), dtype=torch.long, device=dev)

    lead_mode = torch.where(
        v_c.abs() < STOPPED_SPEED,
        code(Mode.LEAD_STOPPED),
        torch.where(decel > DECEL, code(Mode.LEAD_DECELERATING), code(Mode.LEAD_SLOWER)),
    )
    same_dir = torch.where(
        came_in,
        torch.where(merging, code(Mode.MERGING_VEHICLE), code(Mode.CUT_IN)),
        torch.where(
            av_move > LATERAL_MOVE,
            code(Mode.AV_LANE_CHANGE),
            torch.where(lead, lead_mode, code(Mode.OTHER)),
        ),
    )
    angled = torch.where(
        turned,
        code(Mode.TURN_ACROSS_PATH),
        torch.where(square, code(Mode.STRAIGHT_CROSSING), code(Mode.OTHER)),
    )
    vehicle = torch.where(crossing, angled, same_dir)
    still = torch.where(
        left_path | off_before, code(Mode.LEFT_PATH_OBSTACLE), code(Mode.STATIC_IN_PATH)
    )
    mode = torch.where(static, still, vehicle)
    mode = torch.where(collided, mode, code(Mode.NONE))
    none = ~collided
    zero = torch.zeros_like(av_move)
    return Modes(
        mode=mode,
        static=static & collided,
        region=region,
        party=torch.where(agent, j, torch.where(region, r, torch.full_like(j, -1))),
        contact_step=torch.where(collided, c, torch.full_like(c, -1)),
        av_speed=torch.where(none, zero, ego_c[:, 3]),
        party_speed=torch.where(none, zero, v_c),
        party_decel=torch.where(none, zero, decel),
        av_lateral=torch.where(none, zero, av_move),
        party_lateral=torch.where(none, zero, oth_move),
        lateral_closing=torch.where(none, zero, towards),
        yaw_at_contact=torch.where(none, zero, dpsi_c),
        gap_ahead=torch.where(none, zero, gap),
    )


def counts(scenario: Scenario, drive) -> dict[str, dict[str, int]]:
    """Failures by mode of a batch of drives: ``{label: {"failures": k, "at_fault": k'}}``
    over the rows that collided on a valid drive (an invalid drive is no failure)."""
    m = classify(scenario, drive)
    ok = drive.collided & ~drive.invalid
    out: dict[str, dict[str, int]] = {}
    for label, hit, fault in zip(
        m.labels(), ok.tolist(), (ok & drive.collided_at_fault).tolist(), strict=True
    ):
        if hit:
            row = out.setdefault(label, {"failures": 0, "at_fault": 0})
            row["failures"] += 1
            row["at_fault"] += int(fault)
    return out


def merge_counts(parts) -> dict[str, dict[str, int]]:
    """The sum of several :func:`counts` (a missing part counts nothing)."""
    out: dict[str, dict[str, int]] = {}
    for part in parts:
        for label, row in (part or {}).items():
            acc = out.setdefault(label, {"failures": 0, "at_fault": 0})
            acc["failures"] += row["failures"]
            acc["at_fault"] += row["at_fault"]
    return dict(sorted(out.items(), key=lambda kv: (-kv[1]["at_fault"], -kv[1]["failures"], kv[0])))
