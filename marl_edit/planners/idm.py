"""A batched IDM/MOBIL planner for the AV (highway-env's ``IDMVehicle`` behaviour)."""

from __future__ import annotations

import torch

from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import idm
from marl_edit.sim.planner import ActionKind, Observation


class IDMPlanner:
    """Follows its lane with IDM, changes lanes with MOBIL, steers with highway-env's controller.

    Undrivable regions are standing obstacles for its IDM and its MOBIL
    (:func:`~marl_edit.sim.idm.with_obstacles`), as highway-env's ``Obstacle`` objects are for
    its ``IDMVehicle``: it brakes behind a parked car, or pulls out around it where MOBIL finds
    the side lane safe and faster.

    ``target_speed`` None uses the AV's speed at the start of the rollout, capped by the lane's
    speed limit where one is known.

    State per scenario (reset by :meth:`reset`, for all rows or the rows of a mask): the target
    lane (-1 = none yet: the lane the AV is on at its first step), the desired speed and the
    route preference (distance of every lane to where the logged AV ends up).
    """

    action_kind = ActionKind.CONTINUOUS

    def __init__(
        self,
        params: idm.IDMParams = idm.IDMParams(),
        target_speed: float | None = None,
        enable_lane_change: bool = True,
        allow_reverse: bool = False,
    ):
        self.params = params
        self.allow_reverse = allow_reverse
        """False: braking stops the AV at speed 0, a = max(a_IDM, -v / dt). highway-env's
        IDMVehicle has no such floor: behind a leader closer than its jam distance (5 m bumper
        to bumper, where real queues stop at 2-3 m) it rolls backwards; True reproduces that."""
        self.target_speed = target_speed
        self.enable_lane_change = enable_lane_change
        self.target_lane: torch.Tensor | None = None
        """MOBIL target lane of the AV, -1 before the first step. Shape: [B, 1]."""
        self.route: torch.Tensor | None = None
        """Distance of every lane to the logged AV's last position [m]. Shape: [B, 1, L]."""
        self.desired_speed: torch.Tensor | None = None
        """IDM desired speed before the lane's limit [m/s]. Shape: [B]."""

    def reset(
        self, scenario: Scenario, geometry: L.LaneGeometry, mask: torch.Tensor | None = None
    ) -> None:
        ego = scenario.state_at(scenario.t_now)[:, 0]
        v0 = (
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
        route = (lat.abs() + over)[..., 0][:, None, :]  # [B, 1, L]
        target = torch.full((B, 1), -1, dtype=torch.long, device=dest.device)
        if mask is None or self.target_lane is None:
            self.target_lane, self.route, self.desired_speed = target, route, v0
            return
        m = mask.to(dest.device).bool()
        self.target_lane = torch.where(m[:, None], target, self.target_lane)
        self.route = torch.where(m[:, None, None], route, self.route)
        self.desired_speed = torch.where(m, v0, self.desired_speed)

    def act(self, obs: Observation) -> torch.Tensor:
        action, (self.target_lane, _, _) = self.act_with(obs, self.act_state())
        return action

    def act_state(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(target lane, route, desired speed): what :meth:`act_with` reads
        (:class:`~marl_edit.sim.compiled.CompilablePlanner`)."""
        return self.target_lane, self.route, self.desired_speed

    def set_act_state(self, state: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> None:
        self.target_lane, self.route, self.desired_speed = state

    def act_with(
        self, obs: Observation, state: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """:meth:`act` as a function of ``state`` (:meth:`act_state`): (action, next state).
        No host sync, no branch on a tensor value: what the compiled closed loop traces."""
        target_lane, route, desired_speed = state
        sc, geom = obs.scenario, obs.geometry
        lane = obs.ego_lane[:, None]
        current = torch.where(target_lane < 0, lane, target_lane)
        ego = obs.ego[:, None]
        xy = ego[..., :2]
        coords = obs.coords()  # the step's one projection of every agent and region
        index = torch.zeros_like(lane)
        s_t, lat_t = coords.at(current, index)
        target = C.follow_road(geom, sc.lane_succ, current, xy, route, s=s_t)
        limit = L.gather_lane(sc.lane_speed_limit, lane)[:, 0]
        v0 = torch.where(limit > 0, torch.minimum(desired_speed, limit), desired_speed)
        target_speed = torch.cat([v0[:, None], obs.agent_state[:, 1:, 3]], 1)
        view = idm.with_obstacles(
            idm.TrafficView(
                obs.agent_state[..., :2],
                obs.agent_state[..., 2],
                obs.agent_state[..., 3],
                obs.agent_valid,
                target_speed,
            ),
            sc.region_box,
            sc.region_valid,
        )
        if self.enable_lane_change:
            decide, may_decide = idm.decision_steps(
                obs.step, obs.common_step, idm.decision_period(sc.dt), obs.decides
            )
            if may_decide:  # a mask on the step counter, no host sync
                decide = decide[:, None]
                target = idm.mobil_decision(
                    geom,
                    sc.lane_left,
                    sc.lane_right,
                    lane,
                    target,
                    index,
                    view,
                    self.params,
                    decide,
                    coords,
                )
        s_t, lat_t = coords.at(target, index)
        accel = idm.idm_step(geom, lane, target, index, view, self.params, coords)
        if not self.allow_reverse:
            accel = torch.maximum(accel, -ego[..., 3].clamp(min=0) / sc.dt)
        steer = C.steering_control(geom, target, ego, coords=(s_t, lat_t))
        return torch.stack([accel[:, 0], steer[:, 0]], -1), (target, route, desired_speed)
