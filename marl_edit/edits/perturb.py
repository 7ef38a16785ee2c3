"""PerturbAgent: bend one agent's logged future, feasible by construction.

Parameters (``params[:, i]`` in [-1, 1], mapped linearly x = lo + (p + 1) / 2 (hi - lo)), in the
order of :data:`PARAM_NAMES`:

0-2. ``accel_0..2``: acceleration offsets [-max_accel_offset, max_accel_offset] [m/s^2].
3-5. ``steer_0..2``: front-wheel angle offsets [-s, s] [rad], s = min(max_steer_offset,
     delta_lat(u_0)): at the agent's speed u_0 at t_now the offset alone may turn it with at most
     ``max_lateral_accel`` (a = u_0^2 sin(beta) / l_half, tan(delta) = 2 tan(beta)). Why: a fixed
     0.15 rad at highway speed is a 9 m/s^2 swerve; 97-98 % of random highway perturbations left
     the road and were refused (OFF_ROAD). At 2 m/s^2 the bound is 0.016 rad at 25 m/s and the
     full 0.15 rad below ~7 m/s.

Control step k drives step t = t_now + k to t + 1 (k = 0 .. F - 1, F = T - 1 - t_now). The
agent's logged controls are estimated by inverting highway-env's kinematic bicycle
(:mod:`marl_edit.sim.bicycle`: p' = p + v (cos, sin)(psi + beta) dt, psi' = psi + v sin(beta) /
l_half dt, v' = v + a dt, tan(beta) = tan(delta) / 2) on the logged *positions*, so that zero
parameters replay the log step for step:

    u_t     = |p_{t+1} - p_t| / dt,   phi_t = atan2(p_{t+1} - p_t)   (travel speed, direction)
    beta_t  = wrap(phi_t - psi_t),    delta_t = atan(2 tan(beta_t)),
    psi_0   = the logged yaw at t_now, psi_{t+1} = psi_t + u_t sin(beta_t) / l_half dt,

and the speed follows the reference w_{k+1} = u_{k+1}, from v_0 = u_0. Where a logged step is
missing the last u is held and the wheels stay straight; steps shorter than ``min_move`` keep
them straight too (their direction is noise). Why positions, not the speed and yaw channels
(a_t = (v_{t+1} - v_t) / dt, steer from the yaw rate, as ``sim.rules`` infers it from smoothed
motion): highway-env logs satisfy both, but in recorded logs (NGSIM) yaw is the noisy direction
of travel, not the body yaw, and speed and position disagree by ~0.1 m/s; on 600 NGSIM windows
the channel inversion replayed zero parameters with 0.14 m median / 1.5 m p90 drift over 5 s and
broke the limits in 8 % of them, the position inversion with 0 / 0.24 m and 1.5 %.

The offsets, interpolated linearly between K = 3 knots evenly spaced over the F control steps
(knot j at step j (F - 1) / (K - 1)), are added: steer_k = delta_k + d_off_k, and the reference
speed moves by the integrated acceleration offsets, w_{k+1} = u_{k+1} + dt sum_{j<=k} a_off_j
(u_F = u_{F-1}). Each step is clamped at the *current* state to a share ``limit_share`` of
:class:`~marl_edit.sim.rules.KinematicLimits`:

    a     = clamp((w_{k+1} - v_k) / dt, -share max_decel, share max_accel),  v_k + a dt in [0, v_cap]
    delta in +- min(share max_steer, atan(2 tan(beta_max))),
          sin(beta_max) = min(1, share max_yaw_rate l_half / v_k)     (|r| = |v sin b| / l_half)

Without clamps this is exactly the open-loop a_k = (u_{k+1} - u_k) / dt + a_off_k; tracking w
instead means a clamped step (a noisy logged speed jump) is caught up afterwards rather than
shifting the speed for the rest of the horizon. v_cap = min(share limits.max_speed,
highway-env ``MAX_SPEED``), so the bicycle's own speed clip never acts. The rollout runs from the
logged pose at t_now (speed u_0) with :func:`~marl_edit.sim.bicycle.bicycle_step` in float64
relative to the agent's position at t_now, and writes x, y, yaw (the bicycle's body yaw) and
speed over the whole future, valid at every future step. The history (steps <= t_now), the other
agents and the map are untouched.

Why the share (default 0.9): the rule judges the motion through a Savitzky-Golay filter whose
kernel has small negative lobes, so a step change in the acceleration (at t_now, where the new
controls meet the logged history, or where a clamp starts) overshoots by up to ~6 % of the step;
and the heading it differentiates is psi + beta, which moves when the steer does. As a safety net
(``check_rule``) the rule itself is run on the agent's edited track and on its log: a step it
flags on the edit but not on the log rejects the row (KINEMATIC_LIMIT; 4 % of random parameter
draws on the NGSIM windows above, none on smooth tracks). ``seed`` and ``model`` are not used
(the edit is deterministic); the map serves only ``check_road``.

Checks, first failing reason per row: BAD_NUMBER, BAD_INDEX / AV_SELECTED / EMPTY_SLOT
(:func:`~marl_edit.edits.base.check_pointer`), NOT_VEHICLE, EMPTY_SLOT again where the agent is
not valid at t_now (it is not in the scene "now": there is no start state to integrate from),
KINEMATIC_LIMIT, OFF_ROAD (``check_road``: the edited box leaves the drivable area at a step
where the logged one did not). A rejected row is its input row bit for bit.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_number
from marl_edit.edits import base
from marl_edit.edits.base import EditResult, Reason
from marl_edit.geometry import lanes as L
from marl_edit.geometry.angles import wrap_angle
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.bicycle import HALF_LENGTH, MAX_SPEED, bicycle_step, steer_for_slip
from marl_edit.sim.rules import KinematicLimits, kinematic_infeasibility

KNOTS = 3
"""Offset knots per channel (acceleration, steering)."""
PARAM_NAMES = (
    *(f"accel_{j}" for j in range(KNOTS)),
    *(f"steer_{j}" for j in range(KNOTS)),
)
NUM_PARAMS = len(PARAM_NAMES)


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    """Ranges of the PerturbAgent offsets and the limits the perturbed controls keep to."""

    max_accel_offset: float = 3.0
    """Largest |acceleration offset| added to the logged acceleration [m/s^2]."""
    max_steer_offset: float = 0.15
    """Largest |front-wheel angle offset| added to the logged steer [rad]."""
    max_lateral_accel: float = 2.0
    """Speed-aware steer bound: the offset alone may add at most this lateral acceleration at
    the agent's speed at t_now [m/s^2] (module docstring); ``inf``: ``max_steer_offset`` only."""
    limits: KinematicLimits = KinematicLimits()
    """Limits of :func:`~marl_edit.sim.rules.kinematic_infeasibility`: the controls are clamped
    to ``limit_share`` of them, and the safety net checks the edit against them."""
    limit_share: float = 0.9
    """Share of each limit the clamped controls may use, in (0, 1] (module docstring)."""
    min_move: float = 0.02
    """Logged steps shorter than this keep the wheels straight: their direction is noise [m]."""
    check_rule: bool = True
    """Reject (KINEMATIC_LIMIT) an edit the rule flags at a step where it does not flag the log."""
    check_road: bool = True
    """Reject (OFF_ROAD) an edit whose box leaves the drivable area (a corner beyond
    ``geometry.lanes.OFFROAD_MARGIN``) at a future step where the logged box is on it: a car
    driven off the road is neither plausible nor the planner's problem."""

    def __post_init__(self):
        name = type(self).__name__
        check_number(f"{name}.max_accel_offset", self.max_accel_offset, low=0.0, strict=False)
        check_number(f"{name}.max_steer_offset", self.max_steer_offset, low=0.0, strict=False)
        if self.max_lateral_accel != math.inf:  # inf: no speed-aware bound
            check_number(f"{name}.max_lateral_accel", self.max_lateral_accel, low=0.0)
        check_number(f"{name}.limit_share", self.limit_share, low=0.0)
        if self.limit_share > 1.0:
            raise ConfigError(f"{name}.limit_share must be <= 1, got {self.limit_share}")
        if not isinstance(self.limits, KinematicLimits):
            raise ConfigError(f"{name}.limits must be a KinematicLimits, got {self.limits!r}")
        lim = self.limits
        for f in ("max_accel", "max_decel", "max_yaw_rate", "max_steer", "max_speed"):
            check_number(f"{name}.limits.{f}", getattr(lim, f), low=0.0)
        check_number(
            f"{name}.limits.min_speed_for_steer", lim.min_speed_for_steer, low=0.0, strict=False
        )
        check_number(f"{name}.min_move", self.min_move, low=0.0, strict=False)
        for f in ("check_rule", "check_road"):
            if not isinstance(getattr(self, f), bool):
                raise ConfigError(f"{name}.{f} must be a bool, got {getattr(self, f)!r}")


def steer_offset_bound(u0: torch.Tensor, cfg: PerturbConfig) -> torch.Tensor:
    """Per-row bound of the steer offsets at start speed ``u0`` [B]: min(max_steer_offset,
    atan(2 tan(beta))), sin(beta) = min(1, max_lateral_accel l_half / u0^2). [B] float64."""
    cap = torch.full_like(u0, cfg.max_steer_offset, dtype=torch.float64)
    if cfg.max_lateral_accel == math.inf:
        return cap
    v2 = u0.to(torch.float64).square().clamp(min=1e-6)
    sin_b = (cfg.max_lateral_accel * HALF_LENGTH / v2).clamp(max=1.0)
    return torch.minimum(cap, torch.atan(2.0 * torch.tan(torch.asin(sin_b).clamp(max=1.2))))


def logged_path(
    xy: torch.Tensor, valid: torch.Tensor, speed: torch.Tensor, dt: float, min_move: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-step travel speed and direction of a logged track (module docstring).

    u_t = |p_{t+1} - p_t| / dt and phi_t = atan2(p_{t+1} - p_t), where steps t and t + 1 are
    both logged (else u_t = max(v_t, 0) from the speed channel); ``moving`` where the step is
    logged and at least ``min_move`` long (phi is trusted there).
    xy [B, S, 2], valid / speed [B, S] -> (u, phi, moving) [B, S - 1].
    """
    d = xy[:, 1:] - xy[:, :-1]
    ok = valid[:, 1:] & valid[:, :-1]
    step = d.norm(dim=-1)
    u = torch.where(ok, step / dt, speed[:, :-1].clamp(min=0.0))
    phi = torch.atan2(d[..., 1], d[..., 0])
    return u, phi, ok & (step >= min_move)


def steer_bound(v: torch.Tensor, limits: KinematicLimits, share: float) -> torch.Tensor:
    """Largest |front-wheel angle| at speed v: min(share max_steer, atan(2 tan(beta_max))),
    sin(beta_max) = min(1, share max_yaw_rate l_half / v), so |r| = |v sin(beta)| / l_half <=
    share max_yaw_rate. v [...] -> [...]."""
    sin_max = (share * limits.max_yaw_rate * HALF_LENGTH / v.clamp(min=1e-6)).clamp(max=1.0)
    return steer_for_slip(sin_max).clamp(max=share * limits.max_steer)


def logged_steer(
    yaw0: torch.Tensor,
    speed: torch.Tensor,
    phi: torch.Tensor,
    moving: torch.Tensor,
    dt: float,
    limits: KinematicLimits,
    share: float,
) -> torch.Tensor:
    """Front-wheel angles that make the bicycle travel in the logged directions (module
    docstring): from psi_0 = ``yaw0``, beta_t = wrap(phi_t - psi_t) (0 where not ``moving``),
    delta_t = atan(2 tan beta_t) clamped by :func:`steer_bound` at v_t, then
    psi_{t+1} = psi_t + v_t sin(beta_t) / l_half dt.
    yaw0 [B], speed / phi / moving [B, F] (speed = the replay's speed at each step) -> [B, F].
    """
    psi, out = yaw0, []
    for k in range(phi.shape[1]):
        v = speed[:, k]
        beta = wrap_angle(phi[:, k] - psi).clamp(-0.5 * math.pi, 0.5 * math.pi)
        lim = steer_bound(v, limits, share)
        delta = torch.maximum(torch.minimum(steer_for_slip(torch.sin(beta)), lim), -lim)
        delta = torch.where(moving[:, k], delta, torch.zeros_like(delta))
        out.append(delta)
        psi = psi + v * torch.sin(torch.atan(0.5 * torch.tan(delta))) / HALF_LENGTH * dt
    if not out:
        return phi.new_zeros(phi.shape)
    return torch.stack(out, 1)


def rollout(
    start: torch.Tensor,
    ref_speed: torch.Tensor,
    steer: torch.Tensor,
    dt: float,
    limits: KinematicLimits,
    share: float,
) -> torch.Tensor:
    """Bicycle rollout that tracks a reference speed under clamped controls (module docstring).

    Step k: a = clamp((w_{k+1} - v_k) / dt, -share max_decel, share max_accel), then
    v_k + a dt kept in [0, v_cap]; delta = steer_k clamped by :func:`steer_bound` at v_k; one
    :func:`~marl_edit.sim.bicycle.bicycle_step`. start [B, 4] (x, y, yaw, v), ref_speed
    [B, F] (w_1 .. w_F), steer [B, F] -> states after each step [B, F, 4].
    """
    a_lo, a_hi = -share * limits.max_decel, share * limits.max_accel
    v_cap = min(share * limits.max_speed, MAX_SPEED)
    state, out = start, []
    for k in range(steer.shape[1]):
        v = state[:, 3]
        a = ((ref_speed[:, k] - v) / dt).clamp(a_lo, a_hi)
        a = torch.maximum(torch.minimum(a, (v_cap - v) / dt), -v / dt).clamp(min=a_lo)
        lim = steer_bound(v, limits, share)
        delta = torch.maximum(torch.minimum(steer[:, k], lim), -lim)
        state = bicycle_step(state, a, delta, dt)
        out.append(state)
    if not out:
        return start.new_zeros(start.shape[0], 0, 4)
    return torch.stack(out, 1)


def _hold_last(x: torch.Tensor, ok: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    """x where ``ok``, else the last x where ok before it (``first`` [B] before any).
    x / ok [B, F] -> [B, F]."""
    steps = torch.arange(x.shape[1], device=x.device).expand_as(x)
    last = torch.where(ok, steps, torch.full_like(steps, -1)).cummax(1).values
    held = x.gather(1, last.clamp(min=0))
    return torch.where(last >= 0, held, first[:, None].expand_as(x))


def agent_track(sc: Scenario, idx: torch.Tensor) -> Scenario:
    """The one-agent scenarios of agent ``idx[b]`` of each row (every agent field narrowed to
    that slot; the map is shared). idx [B] -> N = 1."""

    def one(t: torch.Tensor) -> torch.Tensor:
        i = idx.view(-1, 1, *([1] * (t.dim() - 2))).expand(-1, 1, *t.shape[2:])
        return t.gather(1, i)

    return sc.replace(
        agent_xy=one(sc.agent_xy),
        agent_yaw=one(sc.agent_yaw),
        agent_speed=one(sc.agent_speed),
        agent_valid=one(sc.agent_valid),
        agent_size=one(sc.agent_size),
        agent_type=one(sc.agent_type),
    )


def new_infeasible_steps(
    edited: Scenario, original: Scenario, idx: torch.Tensor, limits: KinematicLimits
) -> torch.Tensor:
    """Steps at which :func:`~marl_edit.sim.rules.kinematic_infeasibility` flags agent
    ``idx[b]`` of ``edited`` but not of ``original``. idx [B] -> bool [B, T]."""
    new = kinematic_infeasibility(agent_track(edited, idx), limits)
    old = kinematic_infeasibility(agent_track(original, idx), limits)
    return (new.violated & new.checked & ~(old.violated & old.checked))[:, 0]


def apply(
    scenario: Scenario,
    agent: torch.Tensor,
    params: torch.Tensor,
    cfg: PerturbConfig = PerturbConfig(),
    *,
    seed: torch.Tensor,
    geometry: L.LaneGeometry | None = None,
    model=None,
) -> EditResult:
    """Perturb agent ``agent[b]``'s future in each row (module docstring).

    agent [B] long, params [B, NUM_PARAMS]; ``seed`` and ``model`` are not used; ``geometry``
    (the rows' lanes, built from the scenario if None) serves ``check_road``.
    """
    del seed, model
    sc = scenario
    B, N, T = sc.agent_valid.shape
    t0, dev, dtype = sc.t_now, sc.device, sc.dtype
    F = T - 1 - t0

    finite = base.finite_params(params)
    p = torch.where(torch.isfinite(params), params, torch.zeros_like(params))
    p = p.to(torch.float64).clamp(-1.0, 1.0)
    p = torch.where(finite[:, None], p, torch.zeros_like(p))
    r_bad = base.code(~finite, Reason.BAD_NUMBER)

    r_ptr, idx = base.check_pointer(sc, agent.to(device=dev, dtype=torch.long))
    ar = torch.arange(B, device=dev)
    vehicle = AgentType.vehicle_mask(sc.agent_type[ar, idx])
    r_type = base.code(~vehicle, Reason.NOT_VEHICLE)
    r_now = base.code(~sc.agent_valid[ar, idx, t0], Reason.EMPTY_SLOT)
    reason = base.first_reason(r_bad, r_ptr, r_type, r_now)
    if F == 0:  # no future to perturb: a valid pointer is accepted and changes nothing
        return base.result(sc, sc, reason, idx)

    # The agent's logged track from t_now on, in float64 relative to its position at t_now.
    xy = sc.agent_xy[ar, idx, t0:].to(torch.float64)  # [B, F + 1, 2]
    origin = xy[:, 0]
    yaw = sc.agent_yaw[ar, idx, t0:].to(torch.float64)
    speed = sc.agent_speed[ar, idx, t0:].to(torch.float64)
    valid = sc.agent_valid[ar, idx, t0:]
    lim, share = cfg.limits, cfg.limit_share
    v_cap = min(share * lim.max_speed, MAX_SPEED)
    u, phi, moving = logged_path(xy - origin[:, None], valid, speed, sc.dt, cfg.min_move)
    u = _hold_last(u, valid[:, 1:] & valid[:, :-1], speed[:, 0].clamp(min=0.0)).clamp(max=v_cap)
    steer = logged_steer(yaw[:, 0], u, phi, moving, sc.dt, lim, share)

    # Offsets: knots interpolated linearly over the F control steps; the acceleration offsets
    # move the reference speed, w_{k+1} = u_{k+1} + dt sum_{j <= k} a_off_j (u_F = u_{F-1}).
    kw = base.knot_weights(F, KNOTS, torch.float64, dev)  # [F, K]
    a_off = base.to_range(p[:, :KNOTS], -cfg.max_accel_offset, cfg.max_accel_offset) @ kw.T
    d_off = (p[:, KNOTS:] @ kw.T) * steer_offset_bound(u[:, 0], cfg)[:, None]
    ref = torch.cat([u[:, 1:], u[:, -1:]], 1) + sc.dt * torch.cumsum(a_off, 1)

    zero = torch.zeros_like(yaw[:, 0])
    start = torch.stack([zero, zero, yaw[:, 0], u[:, 0]], -1)
    fut = rollout(start, ref, steer + d_off, sc.dt, lim, share)  # [B, F, 4]

    # Write the future of the selected slot.
    slot = (torch.arange(N, device=dev)[None] == idx[:, None])[:, :, None]  # [B, N, 1]
    m = slot & (torch.arange(T, device=dev) > t0)  # [B, N, T]

    def put(field: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        full = torch.cat([field.new_zeros(B, t0 + 1, *future.shape[2:]), future.to(dtype)], 1)
        mask = m.view(*m.shape, *([1] * (field.dim() - 3)))
        return torch.where(mask, full[:, None], field)

    edited = sc.replace(
        agent_xy=put(sc.agent_xy, fut[..., :2] + origin[:, None]),
        agent_yaw=put(sc.agent_yaw, fut[..., 2]),
        agent_speed=put(sc.agent_speed, fut[..., 3]),
        agent_valid=sc.agent_valid | m,
    )

    if cfg.check_rule:
        bad = new_infeasible_steps(edited, sc, idx, lim).any(-1)
        reason = base.first_reason(reason, base.code(bad, Reason.KINEMATIC_LIMIT))
    if cfg.check_road and sc.lane_valid.any():
        geom = geometry if geometry is not None else L.LaneGeometry.from_scenario(sc)
        margin = L.OFFROAD_MARGIN
        off_new = L.boxes_off_road(geom, edited.agent_box[ar, idx, t0 + 1 :], margin)  # [B, F]
        off_old = L.boxes_off_road(geom, sc.agent_box[ar, idx, t0 + 1 :], margin)
        on_old = sc.agent_valid[ar, idx, t0 + 1 :] & ~off_old  # logged, and on the road
        left = (off_new & on_old).any(-1)
        reason = base.first_reason(reason, base.code(left, Reason.OFF_ROAD))
    return base.result(sc, edited, reason, idx)
