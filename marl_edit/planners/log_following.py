"""A planner that drives the AV along its own logged trajectory: the closed loop's sanity check.

On an unedited scenario it should reproduce the log, so with replayed (or replay-IDM) traffic it
should collide and leave the road (almost) never; a collision it does have points at the
simulator or the data, not at a planner.

Steering: highway-env's lateral controller (:func:`~marl_edit.sim.controllers.steering_control`)
on the AV's logged path, taken as a lane polyline. Speed: a feed-forward of the logged speed one
step ahead plus a feedback on the arc-length error (the AV's projection on the path vs the log's
arc length now), a = (v_log(t + 1) + (S_log(t) - s) / tau - v) / dt, clipped to
[-``max_brake``, ``max_accel``].
"""

from __future__ import annotations

import torch

from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim.planner import ActionKind, Observation
from marl_edit.sim.traffic import log_path

PATH_WIDTH = 4.0
"""Width given to the logged path's lane [m] (the lateral controller does not use it)."""


class LogFollowingPlanner:
    """Tracks the AV's logged path and schedule (see the module docstring)."""

    action_kind = ActionKind.CONTINUOUS

    def __init__(self, tau: float = 1.0, max_accel: float = 6.0, max_brake: float = 8.0):
        if not (tau > 0 and max_accel > 0 and max_brake > 0):
            raise ValueError(
                f"LogFollowingPlanner: tau, max_accel, max_brake must be > 0, got "
                f"{tau}, {max_accel}, {max_brake}"
            )
        self.tau = tau
        self.max_accel = max_accel
        self.max_brake = max_brake
        self.path: L.LaneGeometry | None = None
        """The AV's logged path as a one-lane geometry per scenario."""
        self.path_s: torch.Tensor | None = None
        """Logged arc length of the AV at every step [m]. Shape: [B, T]."""
        self.speed: torch.Tensor | None = None
        """Logged speed of the AV at every step [m/s]. Shape: [B, T]."""

    def reset(
        self, scenario: Scenario, geometry: L.LaneGeometry, mask: torch.Tensor | None = None
    ) -> None:
        xy, valid = scenario.agent_xy[:, :1], scenario.agent_valid[:, :1]  # [B, 1, T(, 2)]
        # the valid points as a prefix (a lane polyline), in time order
        order = torch.argsort((~valid).to(torch.uint8), dim=-1, stable=True)
        xy = xy.gather(2, order[..., None].expand_as(xy))
        width = torch.full(xy.shape[:2], PATH_WIDTH, dtype=xy.dtype, device=xy.device)
        path = L.LaneGeometry.from_lanes(xy, valid.gather(2, order), width)
        path_s = log_path(scenario.agent_xy, scenario.agent_valid)[:, 0]
        speed = scenario.agent_speed[:, 0] * scenario.agent_valid[:, 0]
        if mask is None or self.path is None:
            self.path, self.path_s, self.speed = path, path_s, speed
            return
        m = mask.to(xy.device).bool()
        rows = m.nonzero()[:, 0]
        fields = {
            f: getattr(self.path, f).index_copy(0, rows, getattr(path, f)[rows])
            for f in self.path.__dataclass_fields__
        }
        self.path = L.LaneGeometry(**fields)
        self.path_s = torch.where(m[:, None], path_s, self.path_s)
        self.speed = torch.where(m[:, None], speed, self.speed)

    def act(self, obs: Observation) -> torch.Tensor:
        B = obs.ego.shape[0]
        T = self.path_s.shape[1]
        t = (obs.scenario.t_now + obs.step).clamp(max=T - 1)[:, None]  # [B, 1]
        t1 = (t + 1).clamp(max=T - 1)
        state = obs.ego[:, None]  # [B, 1, 4]
        lane = torch.zeros(B, 1, dtype=torch.long, device=state.device)
        s, lat, _ = L.project(self.path, lane, state[..., :2])
        steer = C.steering_control(self.path, lane, state, coords=(s, lat))
        # arc length along the path polyline: the log's S(t) is measured on the same points
        v_ref = self.speed.gather(1, t1) + (self.path_s.gather(1, t) - s) / self.tau
        accel = ((v_ref - state[..., 3]) / obs.scenario.dt).clamp(-self.max_brake, self.max_accel)
        return torch.stack([accel[:, 0], steer[:, 0]], -1)
