"""Rule checks on scenarios: off-road, kinematic infeasibility, overlap at the first step.

Every check returns a boolean violation tensor plus the validity mask of what was checked, so
metrics can average over what was actually observed.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim import lanes as L
from marl_edit.sim.collision import agent_region_collisions, box_corners, pairwise_overlap
from marl_edit.sim.controllers import wrap_to_pi
from marl_edit.sim.kinematics import HALF_LENGTH


@dataclasses.dataclass(frozen=True)
class KinematicLimits:
    """Physical limits beyond which a logged or generated motion is infeasible for a car."""

    max_accel: float = 6.0  # [m/s^2] highway-env IDMVehicle.ACC_MAX
    max_decel: float = 9.0  # [m/s^2] about 0.9 g, emergency braking on dry asphalt
    max_yaw_rate: float = 1.0  # [rad/s]
    max_steer: float = torch.pi / 3  # [rad] highway-env MAX_STEERING_ANGLE
    max_speed: float = 45.0  # [m/s]
    min_speed_for_steer: float = 1.0  # [m/s] below this, steer is not inferred from yaw rate


@dataclasses.dataclass(frozen=True)
class RuleResult:
    """Violation flags and the mask of what was checked. Shapes as documented per check."""

    violated: torch.Tensor
    checked: torch.Tensor

    @property
    def any(self) -> torch.Tensor:
        """Per scenario and agent, over time if there is a time axis. Shape: [B, N]."""
        v = self.violated & self.checked
        return v.any(-1) if v.dim() == 3 else v


def offroad(
    scenario: Scenario,
    geometry: L.LaneGeometry | None = None,
    margin: float = 0.0,
    vehicles_only: bool = True,
) -> RuleResult:
    """A box corner outside the drivable area (union of lane strips). Shape: [B, N, T]."""
    geom = geometry or L.LaneGeometry.from_scenario(scenario)
    B, N, T = scenario.agent_valid.shape
    corners = box_corners(scenario.agent_box)  # [B, N, T, 4, 2]
    inside = L.on_road(geom, corners.reshape(B, N * T * 4, 2), margin).view(B, N, T, 4)
    checked = scenario.agent_valid
    if vehicles_only:
        vehicle = scenario.agent_type <= int(AgentType.MOTORCYCLE)
        checked = checked & vehicle[..., None]
    return RuleResult(~inside.all(-1), checked)


def kinematic_infeasibility(
    scenario: Scenario, limits: KinematicLimits = KinematicLimits()
) -> RuleResult:
    """|accel|, |yaw rate| or inferred |steer| beyond ``limits`` between consecutive valid steps.

    a_t = (v_t - v_{t-1}) / dt; r_t = wrap(psi_t - psi_{t-1}) / dt;
    steer from the bicycle's yaw rate: r = v sin(beta) / l_half, delta = atan(2 tan(beta)).
    Shape: [B, N, T - 1].
    """
    dt = scenario.dt
    v = scenario.agent_speed
    accel = (v[..., 1:] - v[..., :-1]) / dt
    yaw_rate = wrap_to_pi(scenario.agent_yaw[..., 1:] - scenario.agent_yaw[..., :-1]) / dt
    vm = 0.5 * (v[..., 1:] + v[..., :-1])
    moving = vm.abs() >= limits.min_speed_for_steer
    sin_beta = torch.clamp(
        yaw_rate * HALF_LENGTH / torch.where(moving, vm, torch.ones_like(vm)), -1, 1
    )
    steer = torch.atan(2 * torch.tan(torch.asin(sin_beta)))
    bad = (accel > limits.max_accel) | (accel < -limits.max_decel)
    bad = bad | (yaw_rate.abs() > limits.max_yaw_rate) | (v[..., 1:].abs() > limits.max_speed)
    bad = bad | (moving & (steer.abs() > limits.max_steer))
    return RuleResult(bad, scenario.accel_valid)


def initial_overlap(scenario: Scenario, t: int | None = None) -> RuleResult:
    """Agent boxes overlapping another agent or an undrivable region at step ``t`` (default t_now).

    Shape: [B, N].
    """
    t = scenario.t_now if t is None else t
    box = scenario.agent_box[:, :, t]
    valid = scenario.agent_valid[:, :, t]
    agents = pairwise_overlap(box, valid).any(-1)
    regions = agent_region_collisions(
        box[:, :, None], valid[:, :, None], scenario.region_box, scenario.region_valid
    )[..., 0].any(-1)
    return RuleResult(agents | regions, valid)
