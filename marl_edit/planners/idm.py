"""A batched IDM/MOBIL planner for the AV (highway-env's ``IDMVehicle`` behaviour)."""

from __future__ import annotations

import torch

from marl_edit.planners.base import ActionKind, Observation
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import idm
from marl_edit.sim import lanes as L


class IDMPlanner:
    """Follows its lane with IDM, changes lanes with MOBIL, steers with highway-env's controller.

    ``target_speed`` None uses the AV's speed at the start of the rollout, capped by the lane's
    speed limit where one is known.
    """

    action_kind = ActionKind.CONTINUOUS

    def __init__(
        self,
        params: idm.IDMParams = idm.IDMParams(),
        target_speed: float | None = None,
        enable_lane_change: bool = True,
    ):
        self.params = params
        self.target_speed = target_speed
        self.enable_lane_change = enable_lane_change
        self._target_lane: torch.Tensor | None = None
        self._route: torch.Tensor | None = None
        self._v0: torch.Tensor | None = None

    def reset(self, scenario: Scenario, geometry: L.LaneGeometry) -> None:
        ego = scenario.state_at(scenario.t_now)[:, 0]
        self._target_lane = None
        self._v0 = (
            ego[:, 3].clamp(min=0)
            if self.target_speed is None
            else torch.full_like(ego[:, 3], self.target_speed)
        )
        # Route: prefer lanes closest to where the logged AV ends up (its last valid point).
        valid = scenario.agent_valid[:, 0]
        last = (valid.long() * torch.arange(valid.shape[-1], device=valid.device)).argmax(-1)
        dest = scenario.agent_xy[:, 0].gather(1, last.view(-1, 1, 1).expand(-1, 1, 2))  # [B, 1, 2]
        B, n_lanes = geometry.lane_length.shape
        lanes = torch.arange(n_lanes, device=dest.device).expand(B, n_lanes)
        s, lat = L.project_many(geometry, lanes, dest)
        over = (s - geometry.lane_length[..., None]).clamp(min=0) + (-s).clamp(min=0)
        self._route = (lat.abs() + over)[..., 0][:, None, :]  # [B, 1, L]

    def act(self, obs: Observation) -> torch.Tensor:
        sc, geom = obs.scenario, obs.geometry
        lane = obs.ego_lane[:, None]
        if self._target_lane is None:
            self._target_lane = lane.clone()
        state = obs.ego[:, None]
        xy = state[..., :2]
        s_t, lat_t, _ = L.project(geom, self._target_lane, xy)  # reused while the target holds
        target = C.follow_road(geom, sc.lane_succ, self._target_lane, xy, self._route, s=s_t)
        limit = L._gather_lane(sc.lane_speed_limit, lane)[:, 0]
        v0 = torch.where(limit > 0, torch.minimum(self._v0, limit), self._v0)
        target_speed = obs.agent_state[..., 3].clone()
        target_speed[:, 0] = v0
        view = idm.TrafficView(
            obs.agent_state[..., :2],
            obs.agent_state[..., 2],
            obs.agent_state[..., 3],
            obs.agent_valid,
            target_speed,
        )
        index = torch.zeros_like(lane)
        if self.enable_lane_change and obs.step % round(idm.LANE_CHANGE_DELAY / sc.dt) == 0:
            decide = torch.ones_like(lane, dtype=torch.bool)
            target = idm.mobil_decision(
                geom, sc.lane_left, sc.lane_right, lane, target, index, view, self.params, decide
            )
        if bool((target != self._target_lane).any()):  # a new target lane: project again
            s_t, lat_t, _ = L.project(geom, target, xy)
        accel = idm.idm_step(geom, lane, target, index, view, self.params)
        steer = C.steering_control(geom, target, state, coords=(s_t, lat_t))
        self._target_lane = target
        return torch.stack([accel[:, 0], steer[:, 0]], -1)
