"""The kinematic bicycle model highway-env integrates in ``Vehicle.step``, and the bounds
highway-env puts on its vehicles' speed, acceleration and steering.

State ``[..., 4] = (x, y, yaw, speed)`` in [m, m, rad, m/s]; actions ``accel`` [m/s^2] and
``steer`` (front-wheel angle) [rad], broadcast against ``state[..., 0]``.

Bounds, each as highway-env 1.12 bounds its vehicles:

- speed, every vehicle, in :func:`bicycle_step` (``Vehicle.clip_actions``): above
  :data:`MAX_SPEED` the acceleration is at most ``MAX_SPEED - v`` (in m/s^2: a 1 s pull back),
  below :data:`MIN_SPEED` at least ``MIN_SPEED - v``. The limit is soft, as highway-env's: with a
  bounded acceleration the speed exceeds it by at most ``MAX_ACCEL * dt`` (0.6 m/s at
  dt = 0.1 s) and then returns towards it geometrically.
- acceleration, +-:data:`MAX_ACCEL` = ``IDMVehicle.ACC_MAX`` (6 m/s^2), and steering,
  +-:data:`MAX_STEER` = ``ControlledVehicle.MAX_STEERING_ANGLE`` (pi/3 rad): the bounds
  highway-env clips the commands of the vehicles it drives itself to (``IDMVehicle.act``,
  ``ControlledVehicle.act`` / ``steering_control``). Our IDM/MOBIL traffic and meta-action
  controllers clip to them as highway-env's do (:func:`marl_edit.sim.controllers.steering_control`,
  :func:`marl_edit.sim.idm.idm_step`; the meta-action speed controller, as highway-env's
  ``MDPVehicle``, clips no acceleration), and :func:`marl_edit.sim.engine.step` holds a
  planner's continuous action to them with :func:`clip_action`, counting the steps that needed
  it (``StepInfo.clipped``), so that an AV can do no more than a highway-env vehicle.

highway-env's ``ContinuousAction`` (the action type of an RL agent, which our ``marl_edit.env``
spaces copy: ``marl_edit.env.drive.MAX_ACCEL`` / ``MAX_STEER``) is narrower, accel +-5 m/s^2 and
steer +-pi/4 rad; a planner inside it is never clipped here.
"""

from __future__ import annotations

import torch

HALF_LENGTH = 2.5
"""Distance from the centre to the axle used by highway-env (LENGTH / 2 of a 5 m car) [m]."""
MAX_SPEED = 40.0
"""highway-env ``Vehicle.MAX_SPEED`` [m/s]."""
MIN_SPEED = -40.0
"""highway-env ``Vehicle.MIN_SPEED`` [m/s]."""
MAX_STEER = torch.pi / 3
"""highway-env ``ControlledVehicle.MAX_STEERING_ANGLE``: the steering bound of every vehicle
the simulator drives, the AV's continuous action included [rad]."""
MAX_ACCEL = 6.0
"""highway-env ``IDMVehicle.ACC_MAX``: the acceleration bound of every vehicle the simulator
drives, the AV's continuous action included [m/s^2]."""
CLIP_TOLERANCE = 1e-6
"""Relative excess over a bound below which :func:`clip_action` clips without flagging: a
bound rounded to float32 (a planner's float32 ``clamp(steer, -MAX_STEER, MAX_STEER)``) is not
a clipped action."""


def clip_accel(speed: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
    """highway-env ``clip_actions``: above MAX_SPEED, a <= (MAX_SPEED - v); below MIN_SPEED, a >= (MIN_SPEED - v)."""
    accel = torch.where(speed > MAX_SPEED, torch.minimum(accel, MAX_SPEED - speed), accel)
    return torch.where(speed < MIN_SPEED, torch.maximum(accel, MIN_SPEED - speed), accel)


def clip_action(
    accel: torch.Tensor, steer: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A planner's continuous action held to the vehicle bounds (module docstring):

    a' = clip(a, -MAX_ACCEL, MAX_ACCEL),  delta' = clip(delta, -MAX_STEER, MAX_STEER)
    clipped = |a| > MAX_ACCEL (1 + tol)  or  |delta| > MAX_STEER (1 + tol)

    (tol = :data:`CLIP_TOLERANCE`; NaN passes through unflagged: non-finite actions are the
    planner checks' to catch). Shape: accel, steer [...]; returns (accel', steer', clipped [...]).
    """
    tol = 1.0 + CLIP_TOLERANCE
    clipped = (accel.abs() > MAX_ACCEL * tol) | (steer.abs() > MAX_STEER * tol)
    accel = accel.clamp(-MAX_ACCEL, MAX_ACCEL)
    steer = steer.clamp(-MAX_STEER, MAX_STEER)
    return accel, steer, clipped


def steer_for_slip(sin_beta: torch.Tensor) -> torch.Tensor:
    """Front-wheel angle of the slip angle beta given by sin(beta) in [-1, 1] (before clipping to
    :data:`MAX_STEER`): delta = atan(2 tan(beta)) = atan2(2 sin(beta), cos(beta)).

    The atan2 form is exact at |sin(beta)| = 1; ``atan(2 * tan(asin(-1.0)))`` in float32 gives
    +pi/2, because asin(-1) rounds below -pi/2 and tan flips sign, so a saturated steering
    command would steer the wrong way.
    """
    cos_beta = torch.sqrt(torch.clamp(1 - sin_beta * sin_beta, min=0.0))
    return torch.atan2(2 * sin_beta, cos_beta)


def bicycle_step(
    state: torch.Tensor,
    accel: torch.Tensor,
    steer: torch.Tensor,
    dt: float,
    half_length: float | torch.Tensor = HALF_LENGTH,
) -> torch.Tensor:
    """One explicit-Euler step of highway-env's kinematic bicycle.

    beta   = atan(tan(delta) / 2)                       (slip angle at the centre)
    p'     = p + v (cos(psi + beta), sin(psi + beta)) dt
    psi'   = psi + v sin(beta) / l_half * dt
    v'     = v + a dt                                    (a clipped at the speed limits)

    Shape: state [..., 4]; accel, steer broadcastable to [...]. Returns [..., 4].
    """
    x, y, yaw, v = state.unbind(-1)
    if not isinstance(accel, torch.Tensor):
        accel = torch.as_tensor(accel, dtype=state.dtype, device=state.device)
    if not isinstance(steer, torch.Tensor):
        steer = torch.as_tensor(steer, dtype=state.dtype, device=state.device)
    accel = clip_accel(v, accel)
    beta = torch.atan(0.5 * torch.tan(steer))
    heading = yaw + beta
    x = x + v * torch.cos(heading) * dt
    y = y + v * torch.sin(heading) * dt
    yaw = yaw + v * torch.sin(beta) / half_length * dt
    v = v + accel * dt
    if x.shape == y.shape == yaw.shape == v.shape:
        return torch.stack((x, y, yaw, v), -1)
    return torch.stack(torch.broadcast_tensors(x, y, yaw, v), -1)
