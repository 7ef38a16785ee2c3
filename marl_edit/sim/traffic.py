"""How the other agents move in the closed loop: replay, IDM/MOBIL, or their log with IDM braking.

- ``REPLAY``: every agent replays its logged states (it cannot react to an AV that drives
  differently from its log).
- ``IDM``: every agent valid at ``t_now`` is a highway-env IDM/MOBIL driver from its state there
  (it reacts, but it no longer drives the recorded traffic).
- ``REPLAY_IDM``: every agent follows its *logged path* on its logged schedule, unless IDM against
  its leader on that path (the AV included) demands less speed: then it brakes, falls behind its
  schedule, and catches up again when the way is clear (at most ``comfort_acc_max`` harder than
  its log). This is the reactive log agent of nuPlan and Waymax: a replayed car brakes for an AV
  in front of it instead of driving through it. An agent that IDM never constrains reproduces
  its log exactly (its state is the logged one, bit for bit).

Replay-IDM per agent n and step (arc length ``s`` along the logged path, ``S(t)`` the logged
arc length at step t, speed ``v``)::

    v_sched = (S(t + 1) - s) / dt                              speed that meets the log at t + 1
    v_idm   = v + dt a_max [1 - (d* / g)^2]                    IDM with v0 = inf, leader gap g
    v'      = max(0, min(v_sched, v_idm)),   s' = S(t + 1) if v_sched <= v_idm else s + v' dt

The leader of n is the nearest agent m ahead of n in n's frame (x > 0) whose box overlaps n's
lane laterally (|y| <= (w_n + w_m) / 2), among the agents that are *off their log*: the AV, IDM
drivers, and log agents that have fallen behind their schedule, and among the undrivable
regions (standing obstacles: a logged path that runs into a parked car brakes behind it). An agent on its log is never a
leader: its follower's log already keeps the gap that really happened (counting it would make
every logged platoon closer than IDM's desired gap brake for nothing). g = x (centre to centre,
as IDM's d* expects), dv = v_n - v_m cos(yaw_m - yaw_n). No Python loop runs over agents or
scenarios.
"""

from __future__ import annotations

import enum

import torch

from marl_edit.geometry.frames import pairwise_local
from marl_edit.sim.idm import IDMParams


class TrafficMode(enum.Enum):
    """How non-AV agents move in the closed loop."""

    REPLAY = "replay"
    """Logged states, no reaction."""
    IDM = "idm"
    """IDM/MOBIL drivers from their state at ``t_now``."""
    REPLAY_IDM = "replay-idm"
    """Logged path and schedule, IDM braking for a leader on the path."""


def log_path(agent_xy: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """S(t) = sum_{k < t} |p(k + 1) - p(k)| over steps whose both ends are valid.

    agent_xy [B, N, T, 2], agent_valid [B, N, T]. Computed in float64 and returned in the
    input's dtype. Shape: [B, N, T] [m] (flat over invalid steps).
    """
    xy = agent_xy.double()
    step = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1)
    step = torch.where(agent_valid[..., 1:] & agent_valid[..., :-1], step, torch.zeros_like(step))
    s = torch.cat([torch.zeros_like(step[..., :1]), torch.cumsum(step, -1)], -1)
    return s.to(agent_xy.dtype)


def leaders(
    state: torch.Tensor,
    valid: torch.Tensor,
    size: torch.Tensor,
    candidate: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest agent ahead on each agent's path, in the agent's own frame.

    state [B, N, 4] (x, y, yaw, speed), valid [B, N], size [B, N, 2], candidate [B, N]: the
    agents that may be a leader (default: all valid) -> (gap [B, N] centre to centre [m],
    closing speed dv [B, N] [m/s], has_leader [B, N]).
    """
    B, N, _ = state.shape
    x, y = pairwise_local(state[..., :2], state[..., 2])  # m in n's frame: [B, N (n), N (m)]
    half_w = size[..., 1] / 2
    overlap = y.abs() <= half_w[:, :, None] + half_w[:, None, :]
    eye = torch.eye(N, dtype=torch.bool, device=state.device)
    lead_ok = valid if candidate is None else valid & candidate
    ok = (x > 0) & overlap & lead_ok[:, None, :] & valid[:, :, None] & ~eye
    gap_all = torch.where(ok, x, torch.full_like(x, torch.inf))
    gap, lead = gap_all.min(-1)
    has = torch.isfinite(gap)
    lead_state = state.gather(1, lead[..., None].expand(B, N, 4))
    dv = state[..., 3] - lead_state[..., 3] * torch.cos(lead_state[..., 2] - state[..., 2])
    return torch.where(has, gap, torch.zeros_like(gap)), dv, has


def _at(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x [B, N, T, ...] at per-scenario steps t [B] (clamped to the window) -> [B, N, ...]."""
    T = x.shape[2]
    idx = t.clamp(0, T - 1).view(-1, 1, 1, *([1] * (x.dim() - 3)))
    idx = idx.expand(x.shape[0], x.shape[1], 1, *x.shape[3:])
    return x.gather(2, idx).squeeze(2)


def replay_idm_step(
    agent_xy: torch.Tensor,
    agent_yaw: torch.Tensor,
    path_s: torch.Tensor,
    t_next: torch.Tensor,
    logged_next: torch.Tensor,
    valid_next: torch.Tensor,
    state: torch.Tensor,
    valid: torch.Tensor,
    size: torch.Tensor,
    s: torch.Tensor,
    dt: float,
    p: IDMParams = IDMParams(),
    off_log: torch.Tensor | None = None,
    obstacles: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One replay-IDM step of every agent (the caller masks which agents use it).

    Logged positions [B, N, T, 2] and yaws [B, N, T], ``path_s`` [B, N, T] (:func:`log_path`);
    ``t_next`` [B] the step being entered and ``logged_next`` [B, N, 4] / ``valid_next`` [B, N]
    the logged states there (what replay would give); ``state`` [B, N, 4] and ``valid`` [B, N]
    the current states of all agents (the AV included, as a leader); ``s`` [B, N] each agent's
    arc length now; ``off_log`` [B, N]: agents that do not follow a log (the AV, IDM drivers),
    leaders whatever their position; ``obstacles`` (box [B, R, 5], valid [B, R]): standing
    obstacles (undrivable regions), leaders wherever they stand, so a car whose logged path runs
    into a parked car brakes behind it instead of driving through it. Returns (next state [B, N, 4], next arc length [B, N]);
    validity is the log's. Where an agent is on its log and unconstrained its next state is
    ``logged_next`` exactly.
    """
    S_next = _at(path_s, t_next)  # [B, N]
    v = state[..., 3]
    S_now = _at(path_s, t_next - 1)
    behind = s < S_now - 1e-3
    candidate = behind if off_log is None else behind | off_log
    if obstacles is not None and obstacles[1].shape[1] > 0:
        box, box_valid = obstacles
        N = state.shape[1]
        still = torch.cat([box[..., :3], torch.zeros_like(box[..., :1])], -1).to(state.dtype)
        gap, dv, has = leaders(
            torch.cat([state, still], 1),
            torch.cat([valid, box_valid], 1),
            torch.cat([size, box[..., 3:].to(size.dtype)], 1),
            torch.cat([candidate, torch.ones_like(box_valid)], 1),
        )
        gap, dv, has = gap[:, :N], dv[:, :N], has[:, :N]
    else:
        gap, dv, has = leaders(state, valid, size, candidate)
    ab = -p.comfort_acc_max * p.comfort_acc_min
    d_star = p.distance_wanted + v * p.time_wanted + v * dv / (2 * ab**0.5)
    inter = torch.where(has, (d_star / gap.clamp(min=1e-2)) ** 2, torch.zeros_like(gap))
    v_idm = v + dt * p.comfort_acc_max * (1 - inter)
    v_sched = (S_next - s) / dt
    # A constraint binds an agent that is driving now and stays valid (entering agents start on
    # their log): one behind its schedule catches up at most at IDM's pace; one on its log leaves
    # it only when IDM brakes (a leader nearer than the desired gap), never for the log's own
    # 10 Hz jitter in speed (an increment above v + a_max dt is not IDM braking).
    brakes = has & (inter > 1)
    binding = (v_idm < v_sched) & valid & valid_next & (behind | brakes)
    v_new = torch.minimum(v_sched, v_idm).clamp(min=0)
    s_new = torch.where(binding, s + v_new * dt, S_next)
    # Position at arc length s_new along the logged path (only used where binding).
    T = path_s.shape[-1]
    k = torch.searchsorted(path_s.contiguous(), s_new[..., None].contiguous(), right=True)[..., 0]
    k = k.clamp(1, T - 1)
    k = torch.minimum(k, t_next.clamp(max=T - 1)[:, None].expand_as(k))
    gather = lambda x, i: x.gather(2, i[..., None]).squeeze(2)  # noqa: E731
    s0, s1 = gather(path_s, k - 1), gather(path_s, k)
    frac = ((s_new - s0) / (s1 - s0).clamp(min=1e-6)).clamp(0, 1)
    i0 = (k - 1)[..., None, None].expand(*k.shape, 1, 2)
    p0 = agent_xy.gather(2, i0).squeeze(2)
    p1 = agent_xy.gather(2, i0 + 1).squeeze(2)
    d = p1 - p0
    xy = p0 + frac[..., None] * d
    yaw = torch.where(
        d.norm(dim=-1) > 1e-3, torch.atan2(d[..., 1], d[..., 0]), gather(agent_yaw, k)
    )
    moved = torch.cat([xy, yaw[..., None], v_new[..., None]], -1)
    nxt = torch.where(binding[..., None], moved, logged_next)
    return nxt, torch.where(valid_next, s_new, S_next)
