"""Closed-loop rollout of an AV planner in a batch of scenarios.

From ``t_now`` on, the AV (agent 0) is driven by the planner through the kinematic bicycle; the
other agents replay their logged trajectories, or, where ``reactive`` is set, are driven by
batched IDM/MOBIL from their state at ``t_now``. Each step checks the AV against every agent and
undrivable region (exact SAT) and the drivable area. A scenario's AV stops moving after its first
collision (the episode ends there); the other scenarios go on. No Python loop runs over scenarios.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.planners.base import ActionKind, Observation, Planner
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import idm
from marl_edit.sim import lanes as L
from marl_edit.sim.collision import box_corners, overlap_with
from marl_edit.sim.kinematics import bicycle_step
from marl_edit.sim.observation import KinematicsConfig, kinematics_observation


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Result of :func:`rollout`. H = horizon steps."""

    ego: torch.Tensor
    """AV states (x, y, yaw, speed), step 0 = t_now. Shape: [B, H + 1, 4]."""
    ego_action: torch.Tensor
    """Applied (accel, steer) per step. Shape: [B, H, 2]."""
    agent_state: torch.Tensor
    """All agents' states as simulated (AV at 0). Shape: [B, N, H + 1, 4]."""
    agent_valid: torch.Tensor
    """Shape: [B, N, H + 1]."""
    collision: torch.Tensor
    """AV overlaps an agent or region after step k (k = 0..H-1). Shape: [B, H]."""
    offroad: torch.Tensor
    """An AV box corner is outside the drivable area after step k. Shape: [B, H]."""
    first_collision: torch.Tensor
    """First step index with a collision, -1 if none. Shape: [B]."""
    collided_with: torch.Tensor
    """Agent index hit first (>= 1), or -(1 + r) for region r, 0 if none. Shape: [B]."""

    @property
    def collided(self) -> torch.Tensor:
        """Shape: [B]."""
        return self.first_collision >= 0

    @property
    def went_offroad(self) -> torch.Tensor:
        """Shape: [B]."""
        return self.offroad.any(-1)


def _logged(sc: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    """Logged states [T, B, N, 4] and validity [T, B, N], time-major for cheap per-step reads."""
    state = torch.cat([sc.agent_xy, sc.agent_yaw[..., None], sc.agent_speed[..., None]], -1)
    return state.permute(2, 0, 1, 3).contiguous(), sc.agent_valid.permute(2, 0, 1).contiguous()


def _states(logged, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    state, valid = logged
    if t < state.shape[0]:
        return state[t], valid[t]
    return torch.zeros_like(state[0]), torch.zeros_like(valid[0])


def rollout(
    scenario: Scenario,
    planner: Planner,
    horizon: int | None = None,
    *,
    reactive: bool | torch.Tensor = False,
    obs_config: KinematicsConfig = KinematicsConfig(),
    idm_params: idm.IDMParams = idm.IDMParams(),
    target_speeds: tuple[float, ...] = C.DEFAULT_TARGET_SPEEDS,
) -> Rollout:
    """Drive ``planner`` for ``horizon`` steps (default: to the end of the logged window).

    ``reactive``: True, or a Bool[B, N] mask, makes those non-AV agents IDM/MOBIL drivers.

    The loop runs under ``torch.inference_mode()`` (about 15 % faster on CPU than plain eager);
    the planner is called inside it, so a planner that must backpropagate does so elsewhere.
    The returned tensors are ordinary tensors (cloned out of inference mode).
    """
    with torch.inference_mode():
        out = _rollout(scenario, planner, horizon, reactive, obs_config, idm_params, target_speeds)
    return Rollout(**{f.name: getattr(out, f.name).clone() for f in dataclasses.fields(out)})


def _rollout(scenario, planner, horizon, reactive, obs_config, idm_params, target_speeds):
    sc = scenario
    B, N = sc.batch_size, sc.num_agents
    dev, dtype = sc.device, sc.dtype
    t0 = sc.t_now
    H = horizon if horizon is not None else sc.num_steps - 1 - t0
    if H < 1:
        raise ValueError(f"rollout: horizon must be >= 1, got {H}")
    geom = L.LaneGeometry.from_scenario(sc)
    planner.reset(sc, geom)

    logged = _logged(sc)
    state, valid = _states(logged, t0)
    if not bool(valid[:, 0].all()):
        bad = int((~valid[:, 0]).nonzero()[0, 0])
        raise ValueError(f"rollout: the AV (agent 0) is not valid at t_now={t0} in scenario {bad}")
    size = sc.agent_size  # [B, N, 2]
    lanes_all = L.closest_lane(geom, state[..., :2], state[..., 2])  # [B, N]
    ego_lane = lanes_all[:, 0]
    n_side = L.count_side_lanes(sc.lane_left, sc.lane_right, ego_lane[:, None])[:, 0]
    regions = sc.region_box
    region_state = torch.cat([regions[..., :3], torch.zeros_like(regions[..., :1])], -1)
    is_vehicle = torch.cat(
        [torch.ones(B, N - 1, dtype=torch.bool, device=dev), torch.zeros_like(sc.region_valid)], 1
    )

    if isinstance(reactive, bool):
        reactive_mask = torch.full((B, N), reactive, dtype=torch.bool, device=dev)
    else:
        reactive_mask = reactive.to(dev).bool().clone()
    reactive_mask[:, 0] = False
    reactive_mask = reactive_mask & valid
    any_reactive = bool(reactive_mask.any())
    if any_reactive:
        r_lane = lanes_all.clone()
        r_target = lanes_all.clone()
        # desired speed: the speed at t_now, capped by the lane's limit (IDMVehicle.acceleration)
        limit = L._gather_lane(sc.lane_speed_limit, lanes_all)
        r_speed0 = state[..., 3].clamp(min=0)
        r_speed0 = torch.where(limit > 0, torch.minimum(r_speed0, limit), r_speed0)
        index = torch.arange(N, device=dev).expand(B, N)

    meta = planner.action_kind == ActionKind.META
    if meta:
        ts = torch.tensor(target_speeds, dtype=dtype, device=dev)
        meta_state = C.init_meta_state(state[:, :1, 3], ego_lane[:, None], ts)

    # rows 0..N-1: agents (AV first), rows N..N+R-1: undrivable regions
    box_buf = torch.cat([torch.cat([state[..., :3], size], -1), regions], 1)
    valid_buf = torch.cat([valid, sc.region_valid], 1)
    ego_hist = [state[:, 0]]
    agents_hist, valid_hist = [state], [valid]
    actions, collisions, offroads = [], [], []
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    first = torch.full((B,), -1, dtype=torch.long, device=dev)
    hit = torch.zeros(B, dtype=torch.long, device=dev)
    decide_every = max(1, round(idm.LANE_CHANGE_DELAY / sc.dt))

    for k in range(H):

        def kin(state=state, valid=valid, ego_lane=ego_lane):
            others = torch.cat([state[:, 1:], region_state], 1)
            others_valid = torch.cat([valid[:, 1:], sc.region_valid], 1)
            return kinematics_observation(
                geom, state[:, 0], ego_lane, n_side, others, others_valid, obs_config, is_vehicle
            )

        obs = Observation(state[:, 0], state, valid, ego_lane, k, sc, geom, kin)
        out = planner.act(obs)
        if meta:
            meta_state, acc, steer = C.meta_action_control(
                geom,
                sc.lane_left,
                sc.lane_right,
                sc.lane_succ,
                meta_state,
                out.view(B, 1).long(),
                state[:, :1],
                ts,
            )
            action = torch.stack([acc[:, 0], steer[:, 0]], -1)
        else:
            action = out.to(dtype).view(B, 2)
        ego_next = bicycle_step(state[:, 0], action[:, 0], action[:, 1], sc.dt)
        ego_next = torch.where(done[:, None], state[:, 0], ego_next)

        next_state, next_valid = _states(logged, t0 + k + 1)
        if any_reactive:
            view = idm.TrafficView(
                state[..., :2],
                state[..., 2],
                state[..., 3],
                valid,
                torch.where(reactive_mask, r_speed0, state[..., 3]),
            )
            r_target = C.follow_road(geom, sc.lane_succ, r_target, state[..., :2])
            if k % decide_every == 0:
                r_target = idm.mobil_decision(
                    geom,
                    sc.lane_left,
                    sc.lane_right,
                    r_lane,
                    r_target,
                    index,
                    view,
                    idm_params,
                    reactive_mask,
                )
            r_acc = idm.idm_step(geom, r_lane, r_target, index, view, idm_params)
            r_steer = C.steering_control(geom, r_target, state)
            r_next = bicycle_step(state, r_acc, r_steer, sc.dt)
            next_state = torch.where(reactive_mask[..., None], r_next, next_state)
            next_valid = next_valid | reactive_mask
            cand = L.lane_candidates(r_lane, r_target, sc.lane_left, sc.lane_right, sc.lane_succ)
            r_lane = L.track_lane(geom, r_lane, cand, next_state[..., :2])
        next_state = next_state.clone()
        next_state[:, 0] = ego_next
        next_valid = next_valid.clone()
        next_valid[:, 0] = True

        # Safety checks of the AV after the step: one [B, N + R] box table, refreshed in place.
        box_buf[:, 0, :3] = ego_next[:, :3]
        box_buf[:, 1:N, :3] = next_state[:, 1:, :3]
        valid_buf[:, :N] = next_valid
        overlap = overlap_with(box_buf[:, :1], box_buf[:, 1:], valid_buf[:, 1:])[:, 0]
        coll = overlap.any(-1) & ~done
        corners = box_corners(box_buf[:, :1])[:, 0]  # [B, 4, 2]
        off = ~L.on_road(geom, corners).all(-1)
        new_hit = overlap.long().argmax(-1)
        code = torch.where(new_hit < N - 1, new_hit + 1, -(1 + new_hit - (N - 1)))
        hit = torch.where(coll & (first < 0), code, hit)
        first = torch.where(coll & (first < 0), torch.full_like(first, k), first)
        done = done | coll

        cand = L.lane_candidates(
            ego_lane[:, None], ego_lane[:, None], sc.lane_left, sc.lane_right, sc.lane_succ
        )
        ego_lane = L.track_lane(geom, ego_lane[:, None], cand, ego_next[:, None, :2])[:, 0]
        state, valid = next_state, next_valid
        ego_hist.append(ego_next)
        agents_hist.append(state)
        valid_hist.append(valid)
        actions.append(action)
        collisions.append(overlap.any(-1))
        offroads.append(off)

    return Rollout(
        ego=torch.stack(ego_hist, 1),
        ego_action=torch.stack(actions, 1),
        agent_state=torch.stack(agents_hist, 2),
        agent_valid=torch.stack(valid_hist, 2),
        collision=torch.stack(collisions, 1),
        offroad=torch.stack(offroads, 1),
        first_collision=first,
        collided_with=hit,
    )
