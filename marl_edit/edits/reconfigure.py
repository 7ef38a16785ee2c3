"""Reconfigure: resample one agent's whole trajectory from a new start state near the old one.

Parameters (``params[:, i]`` in [-1, 1]), in the order of :data:`PARAM_NAMES`:

0. ``shift``: arc length along the new lane, ahead (+) / behind (-) of the agent's projection on
   it, x = lo + (p + 1) / 2 (hi - lo) on [-max_shift, max_shift] [m].
1. ``lane``: the lane relative to the agent's current one, [-1, 1] in thirds: p < -1/3 -> the
   driver's left (``lane_left``), p > 1/3 -> the right (``lane_right``), else the same lane.
2. ``speed``: offset to the agent's logged speed at t_now, [-max_speed_offset,
   max_speed_offset] [m/s]; the new speed is clamped to [0, max_speed].

The current lane is :func:`~marl_edit.geometry.lanes.closest_lane` of the agent's pose at t_now
(lateral offset, overshoot and heading). The new start: s = the projection of the agent's
position on the new lane + shift, at the lateral offset it had from its current lane's centre
(``keep_lateral_offset``; else on the centreline), heading = the new lane's heading there.

History (steps <= t_now): constant speed v back along the new lane at that lateral offset,
s_t = s - v (t_now - t) dt, position ``position_at(lane, s_t, lat)``, yaw the lane heading there,
speed v; valid at the history steps where the original agent was valid (an agent that entered
the log at t_now - 3 keeps 3 steps of history). Future (steps > t_now): sampled from the
plausibility model in the new context (the scenario with the new history, the old future
removed): H = ``model.horizon`` states (x, y, yaw, speed), written at t_now + 1 .. t_now + H
(truncated to the scenario's F = T - 1 - t_now future steps; steps past H, if F > H, are left
invalid). The model's noise comes from the row's seed only
(:func:`~marl_edit.edits.noise.row_normal`), so a row's result does not depend on the batch it
runs in: for the CVAE, standard normals eps_z (draws 0 .. Z - 1) through its learned prior,
z = mu_p + sigma_p eps_z, and its per-step noise (``CVAEConfig.sample_noise``, draws
Z .. Z + 2H - 1), via :meth:`~marl_edit.plausibility.cvae.CVAE.sample_from_noise`; for other
models (the autoregressive one) ``z`` = draws 0 .. Z - 1 in ``model.z_shape``.

Checks, first failing reason per row: BAD_NUMBER, BAD_INDEX / AV_SELECTED / EMPTY_SLOT
(:func:`~marl_edit.edits.base.check_pointer`), NOT_VEHICLE, EMPTY_SLOT where the agent is not
valid at t_now (it has no pose to start from), NO_LANE (no lane at all, or the side lane does not
exist), START_OVERLAP (the new box at t_now overlaps another agent valid then, the AV included, or
a valid region), OFF_ROAD (a corner of the new box at t_now beyond the drivable area by more than
``road_margin``), KINEMATIC_LIMIT (:func:`~marl_edit.sim.rules.kinematic_infeasibility` flags
more than ``max_infeasible_share`` of the checked steps of the agent's new track, history and
future together; also where the model returned a non-finite state). A rejected row is its
input row bit for bit.

If ``model`` is None the shipped CVAE (:func:`~marl_edit.plausibility.loading.load_default`,
~40 ms) is loaded once per device and kept (:func:`default_model`).
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_number
from marl_edit.edits import base
from marl_edit.edits.base import EditResult, Reason
from marl_edit.edits.noise import row_normal
from marl_edit.edits.perturb import agent_track
from marl_edit.geometry import lanes as L
from marl_edit.plausibility.base import PlausibilityModel, displacements_to_states
from marl_edit.plausibility.cvae import CVAE
from marl_edit.plausibility.loading import load_default
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.bicycle import MAX_SPEED
from marl_edit.sim.collision import overlap_with
from marl_edit.sim.rules import KinematicLimits, kinematic_infeasibility

PARAM_NAMES = ("shift", "lane", "speed")
NUM_PARAMS = len(PARAM_NAMES)


@dataclasses.dataclass(frozen=True)
class ReconfigureConfig:
    """Ranges of the Reconfigure parameters and its checks."""

    max_shift: float = 10.0
    """Largest |shift| along the lane from the agent's projection [m]."""
    max_speed_offset: float = 5.0
    """Largest |offset| to the agent's speed at t_now [m/s]."""
    max_speed: float = MAX_SPEED
    """The new start speed is clamped to [0, max_speed] [m/s] (highway-env ``MAX_SPEED``)."""
    keep_lateral_offset: bool = True
    """Keep the agent's offset from its lane's centre (False: start on the centreline)."""
    road_margin: float = L.OFFROAD_MARGIN
    """Tolerance beyond the drivable area before the start box counts as off road [m]."""
    limits: KinematicLimits = KinematicLimits()
    """Limits of the KINEMATIC_LIMIT check."""
    max_infeasible_share: float = 0.1
    """Largest share of the new track's checked steps the kinematic rule may flag, in [0, 1]."""

    def __post_init__(self):
        name = type(self).__name__
        for f in ("max_shift", "max_speed_offset", "road_margin"):
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        check_number(f"{name}.max_speed", self.max_speed, low=0.0)
        check_number(
            f"{name}.max_infeasible_share", self.max_infeasible_share, low=0.0, strict=False
        )
        if self.max_infeasible_share > 1.0:
            raise ConfigError(
                f"{name}.max_infeasible_share must be <= 1, got {self.max_infeasible_share}"
            )
        if not isinstance(self.keep_lateral_offset, bool):
            raise ConfigError(
                f"{name}.keep_lateral_offset must be a bool, got {self.keep_lateral_offset!r}"
            )
        if not isinstance(self.limits, KinematicLimits):
            raise ConfigError(f"{name}.limits must be a KinematicLimits, got {self.limits!r}")


_DEFAULT_MODELS: dict[str, PlausibilityModel] = {}


def default_model(device: torch.device | str = "cpu") -> PlausibilityModel:
    """The shipped CVAE on ``device`` in float64 (see :mod:`marl_edit.edits.log`, "batch
    invariance"), loaded on first use and kept for the process."""
    key = str(torch.device(device))
    if key not in _DEFAULT_MODELS:
        _DEFAULT_MODELS[key] = load_default().to(key, torch.float64)  # edits.log: batch invariance
    return _DEFAULT_MODELS[key]


def lane_change(p: torch.Tensor) -> torch.Tensor:
    """The ``lane`` parameter in thirds of [-1, 1]: -1 (left) if p < -1/3, +1 (right) if
    p > 1/3, else 0. [B] -> long [B]."""
    return (p > 1 / 3).long() - (p < -1 / 3).long()


def sample_future(
    model: PlausibilityModel, scenario: Scenario, agent: torch.Tensor, seed: torch.Tensor
) -> torch.Tensor:
    """``model``'s future of agent ``agent[b]`` with noise from the row seeds only (module
    docstring), in the scenario's frame, device and dtype. agent / seed [B] -> [B, H, 4]."""
    B = scenario.batch_size
    shape = model.z_shape(B)
    if shape is None:
        raise TypeError(f"{type(model).__name__} gives no z_shape: cannot seed it per row")
    device = next(model.parameters()).device
    dtype = next(model.parameters()).dtype
    n_z = 1
    for d in shape[1:]:
        n_z *= d
    z = row_normal(seed, n_z).view(shape).to(device=device, dtype=dtype)
    with torch.no_grad():
        if isinstance(model, CVAE):
            # the CVAE's own sampler (prior latent and per-step noise) on the row's normals
            f = model.features(scenario, agent)
            H = model.config.features.horizon
            eps_d = row_normal(seed, H * 2, offset=n_z).view(B, H, 2).to(device=device)
            disp = model.sample_from_noise(f, z, eps_d)
            out = displacements_to_states(disp, f.origin, f.dt)
        else:
            out = model.sample(scenario, agent, z=z)
    return out.to(device=scenario.device, dtype=scenario.dtype)


def write_track(
    sc: Scenario, slot: torch.Tensor, track: torch.Tensor, valid: torch.Tensor
) -> Scenario:
    """``sc`` with the whole track of the slot where ``slot`` [B, N] replaced by ``track``
    [B, T, 4] (x, y, yaw, speed) and ``valid`` [B, T]."""
    m = slot[..., None]  # [B, N, 1]
    track = track.to(sc.dtype)[:, None]  # [B, 1, T, 4]
    return sc.replace(
        agent_xy=torch.where(m[..., None], track[..., :2], sc.agent_xy),
        agent_yaw=torch.where(m, track[..., 2], sc.agent_yaw),
        agent_speed=torch.where(m, track[..., 3], sc.agent_speed),
        agent_valid=torch.where(m, valid[:, None], sc.agent_valid),
    )


def apply(
    scenario: Scenario,
    agent: torch.Tensor,
    params: torch.Tensor,
    cfg: ReconfigureConfig = ReconfigureConfig(),
    *,
    seed: torch.Tensor,
    geometry: L.LaneGeometry | None = None,
    model: PlausibilityModel | None = None,
) -> EditResult:
    """Reconfigure agent ``agent[b]`` in each row (module docstring).

    agent [B] long, params [B, NUM_PARAMS], seed [B] integer; ``geometry`` a prebuilt
    ``LaneGeometry.from_scenario(scenario)`` (built if None); ``model`` the plausibility model
    that samples the future (the shipped CVAE if None).
    """
    sc = scenario
    B, N, T = sc.agent_valid.shape
    t0, dev, dtype = sc.t_now, sc.device, sc.dtype
    geom = geometry if geometry is not None else L.LaneGeometry.from_scenario(sc)
    ar = torch.arange(B, device=dev)

    finite = base.finite_params(params)
    p = torch.where(torch.isfinite(params), params, torch.zeros_like(params))
    p = p.to(dtype).clamp(-1.0, 1.0)
    p = torch.where(finite[:, None], p, torch.zeros_like(p))
    r_bad = base.code(~finite, Reason.BAD_NUMBER)

    r_ptr, idx = base.check_pointer(sc, agent.to(device=dev, dtype=torch.long))
    r_type = base.code(~AgentType.vehicle_mask(sc.agent_type[ar, idx]), Reason.NOT_VEHICLE)
    r_now = base.code(~sc.agent_valid[ar, idx, t0], Reason.EMPTY_SLOT)

    # The new lane: the current one (closest at t_now) or its left / right neighbour.
    xy0, yaw0 = sc.agent_xy[ar, idx, t0], sc.agent_yaw[ar, idx, t0]
    cur = L.closest_lane(geom, xy0[:, None], yaw0[:, None])  # [B, 1]
    side = lane_change(p[:, 1])
    left = L.gather_lane(sc.lane_left, cur)[:, 0]
    right = L.gather_lane(sc.lane_right, cur)[:, 0]
    lane = torch.where(side < 0, left, torch.where(side > 0, right, cur[:, 0]))
    lane_ok = (lane >= 0) & geom.lane_valid.any(-1)
    lane_ok = lane_ok & L.gather_lane(geom.lane_valid, lane.clamp(min=0)[:, None])[:, 0]
    r_lane = base.code(~lane_ok, Reason.NO_LANE)
    lane = lane.clamp(min=0)

    # The new start state, in the new lane's coordinates.
    _, lat, _ = L.project(geom, cur, xy0[:, None])
    s_lane, _, _ = L.project(geom, lane[:, None], xy0[:, None])
    lat = lat[:, 0] if cfg.keep_lateral_offset else torch.zeros_like(s_lane[:, 0])
    s = s_lane[:, 0] + base.to_range(p[:, 0], -cfg.max_shift, cfg.max_shift)
    offset = base.to_range(p[:, 2], -cfg.max_speed_offset, cfg.max_speed_offset)
    v = (sc.agent_speed[ar, idx, t0] + offset).clamp(0.0, cfg.max_speed)

    # History (t = 0 .. t_now): constant speed back along the lane, s_t = s - v (t_now - t) dt.
    back = torch.arange(t0, -1, -1, dtype=dtype, device=dev) * sc.dt  # (t_now - t) dt
    s_hist = s[:, None] - v[:, None] * back[None]  # [B, t_now + 1]
    lanes_h = lane[:, None].expand_as(s_hist)
    xy_hist = L.position_at(geom, lanes_h, s_hist, lat[:, None].expand_as(s_hist))
    yaw_hist = L.heading_at(geom, lanes_h, s_hist)
    valid_hist = sc.agent_valid[ar, idx, : t0 + 1]

    # Start-box checks at t_now against everything else valid then.
    slot = torch.arange(N, device=dev)[None] == idx[:, None]  # [B, N]
    box = torch.cat([xy_hist[:, -1], yaw_hist[:, -1:], sc.agent_size[ar, idx]], -1)[:, None]
    others = sc.agent_valid[:, :, t0] & ~slot
    hit = overlap_with(box, sc.agent_box[:, :, t0], others)[:, 0].any(-1)
    hit = hit | overlap_with(box, sc.region_box.to(dtype), sc.region_valid)[:, 0].any(-1)
    r_overlap = base.code(hit, Reason.START_OVERLAP)
    r_road = base.code(L.boxes_off_road(geom, box, cfg.road_margin)[:, 0], Reason.OFF_ROAD)
    reason = base.first_reason(r_bad, r_ptr, r_type, r_now, r_lane, r_overlap, r_road)

    # The context the model samples in: the new history, no future.
    F = T - t0 - 1
    hist = torch.cat([xy_hist, yaw_hist[..., None], v[:, None, None].expand(-1, t0 + 1, 1)], -1)
    hist = hist * valid_hist[..., None]  # [B, t_now + 1, 4] (x, y, yaw, speed), 0 where invalid
    no_future = torch.zeros(B, F, 4, dtype=dtype, device=dev)
    context = write_track(
        sc, slot, torch.cat([hist, no_future], 1), torch.cat([valid_hist, no_future[..., 0] > 0], 1)
    )
    if not bool((reason == Reason.OK).any()):  # nothing to sample for
        return base.result(sc, context, reason, idx)
    model = model if model is not None else default_model(dev)
    fut = sample_future(model, context, idx, seed.to(dev))  # [B, H, 4]
    bad_fut = ~torch.isfinite(fut).all(-1).all(-1)  # a diverged model: rejected below
    fut = torch.where(torch.isfinite(fut), fut, torch.zeros_like(fut))

    # Write the sampled future: steps t_now + 1 .. t_now + min(H, F), invalid after.
    n = min(F, fut.shape[1])
    fut = torch.cat([fut[:, :n], no_future[:, n:]], 1)  # [B, F, 4]
    valid_f = (torch.arange(F, device=dev) < n)[None].expand(B, F)
    edited = write_track(sc, slot, torch.cat([hist, fut], 1), torch.cat([valid_hist, valid_f], 1))

    rule = kinematic_infeasibility(agent_track(edited, idx), cfg.limits)
    flagged = (rule.violated & rule.checked)[:, 0].sum(-1)
    checked = rule.checked[:, 0].sum(-1)
    too_many = (flagged > cfg.max_infeasible_share * checked) | bad_fut
    reason = base.first_reason(reason, base.code(too_many, Reason.KINEMATIC_LIMIT))
    return base.result(sc, edited, reason, idx)
