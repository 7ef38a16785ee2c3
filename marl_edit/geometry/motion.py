"""Speed, longitudinal acceleration and jerk from positions, with one smoothing step.

Real logs (CommonRoad/NGSIM, Argoverse) carry position noise, generated trajectories do not; a
realism histogram of raw finite differences would mostly measure that noise. So both real and
generated data go through exactly the same pipeline, with exactly one smoothing step:

1. **Savitzky-Golay velocity** (the one smoothing step). At every step t whose whole window
   ``[t - h, t + h]`` (``window = 2h + 1`` samples, default 11 = 1.0 s at 10 Hz) lies inside one
   valid run, fit a polynomial of degree ``polyorder`` (default 3) to x and y by least squares and
   take its derivative at the centre. This is a fixed linear filter, applied as a convolution:

       v_t = (1 / dt) * sum_{k=-h..h} c_k * p_{t+k}            (c = SG derivative-1 coefficients)

   Window 11 / order 3: long enough (1 s) to suppress the 10 Hz position noise of real logs, short
   enough to keep a 1-2 s braking or lane-change manoeuvre; order 3 reproduces every cubic
   exactly, so constant-acceleration and constant-jerk tracks pass through unchanged.
2. **Speed** s_t = ||v_t|| [m/s].
3. **Longitudinal acceleration** = derivative of speed, by a central difference (no smoothing):

       a_t = (s_{t+1} - s_{t-1}) / (2 dt)                       [m/s^2]

4. **Jerk** = derivative of that acceleration, again a central difference:

       j_t = (a_{t+1} - a_{t-1}) / (2 dt)                       [m/s^3]

Why "smooth once, then finite-difference speed" rather than SG derivative-2/-3 kernels projected
on the heading: the projection a = v_hat . p'' and its derivative
j = v_hat . p''' + |p''_perp|^2 / |v| divide by the speed, which blows up in the slow
stop-and-go traffic that dominates real logs. Differencing the (already band-limited) speed never
divides by it, and the known answers still hold exactly: a straight track
x = x0 + v0 t + a t^2 / 2 (with v0 + a t > 0) gives s = v0 + a t, a = const, j = 0; a circle at
constant speed gives constant s (the SG filter is linear and time-invariant, so it scales a
rotating phasor by one complex gain), hence a = j = 0.

Validity: speed needs ``window`` consecutive valid samples centred on t; accel needs valid speed
at t +- 1 (so ``window + 2`` samples); jerk valid accel at t +- 1 (``window + 4`` samples).
Outputs are 0 where invalid. Positions are recentred on the mean valid point of each track and
processed in float64, so float32 inputs far from the origin (x ~ 1000 m) lose nothing to
cancellation; outputs come back in the input dtype.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.signal
import torch
import torch.nn.functional as F

from marl_edit.geometry.angles import wrap_angle

SG_WINDOW = 11
"""Savitzky-Golay window length [samples] (1.0 s at 10 Hz). Must be odd."""
SG_POLYORDER = 3
"""Savitzky-Golay polynomial degree."""
QUANTITIES = ("speed", "accel", "jerk")
"""Names of the motion quantities, in order (also the histogram keys)."""


@dataclasses.dataclass(frozen=True)
class Motion:
    """Smoothed motion of a batch of tracks. All fields share the shape ``[..., T]``."""

    speed: torch.Tensor
    """Speed ||v|| [m/s]; 0 where invalid."""
    speed_valid: torch.Tensor
    """True where the whole SG window around t is valid."""
    accel: torch.Tensor
    """Longitudinal acceleration, ds/dt [m/s^2]; 0 where invalid."""
    accel_valid: torch.Tensor
    """True where speed is valid at t - 1 and t + 1."""
    jerk: torch.Tensor
    """Longitudinal jerk, da/dt [m/s^3]; 0 where invalid."""
    jerk_valid: torch.Tensor
    """True where accel is valid at t - 1 and t + 1."""
    yaw_rate: torch.Tensor
    """Rate of the smoothed velocity's direction, wrap(psi_{t+1} - psi_{t-1}) / (2 dt) [rad/s];
    0 where invalid."""
    yaw_rate_valid: torch.Tensor
    """True where speed is valid at t - 1 and t + 1 (the direction of a near-zero velocity is
    noise: callers should also require a minimum speed)."""

    def get(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(value, valid) of one quantity in :data:`QUANTITIES`."""
        if name not in QUANTITIES:
            raise KeyError(f"unknown motion quantity {name!r}; known: {', '.join(QUANTITIES)}")
        return getattr(self, name), getattr(self, f"{name}_valid")


@functools.lru_cache(maxsize=16)
def savgol_kernel(window: int, polyorder: int, deriv: int) -> np.ndarray:
    """SG coefficients c_k, k = -h..h, for cross-correlation (``c . p[t-h:t+h+1]``), unit dt.

    Shape: [window]. Read-only (cached).
    """
    if window % 2 != 1 or window <= polyorder:
        raise ValueError(
            f"SG window must be odd and > polyorder, got window={window}, polyorder={polyorder}"
        )
    c = scipy.signal.savgol_coeffs(window, polyorder, deriv=deriv, delta=1.0, use="dot")
    c = np.asarray(c, dtype=np.float64)
    c.setflags(write=False)
    return c


def _window_valid(valid: torch.Tensor, window: int) -> torch.Tensor:
    """True at t where valid[t - h .. t + h] are all True (and inside [0, T)). [M, T] -> [M, T]."""
    h = window // 2
    ones = torch.ones(1, 1, window, dtype=torch.float32, device=valid.device)
    count = F.conv1d(valid[:, None].to(torch.float32), ones, padding=h)[:, 0]
    return count > window - 0.5


def _central_diff(x: torch.Tensor, valid: torch.Tensor, dt: float):
    """d_t = (x_{t+1} - x_{t-1}) / (2 dt), valid where x is valid at t +- 1. [M, T] -> [M, T]."""
    d = torch.zeros_like(x)
    v = torch.zeros_like(valid)
    if x.shape[-1] >= 3:
        d[:, 1:-1] = (x[:, 2:] - x[:, :-2]) / (2.0 * dt)
        v[:, 1:-1] = valid[:, 2:] & valid[:, :-2]
    return torch.where(v, d, torch.zeros_like(d)), v


def smoothed_motion(
    xy: torch.Tensor,
    valid: torch.Tensor,
    dt: float,
    *,
    window: int = SG_WINDOW,
    polyorder: int = SG_POLYORDER,
) -> Motion:
    """Speed, longitudinal acceleration and jerk from positions (see the module docstring).

    Args:
        xy: positions [m]. Shape: [..., T, 2]. Invalid entries may hold anything finite or not.
        valid: True where the position is observed. Shape: [..., T].
        dt: time step [s].
        window, polyorder: SG filter parameters (defaults :data:`SG_WINDOW`, :data:`SG_POLYORDER`).

    Returns:
        :class:`Motion` with fields of shape [..., T] in ``xy.dtype``.
    """
    if xy.shape[-1] != 2 or xy.shape[:-1] != valid.shape:
        raise ValueError(
            f"xy must be [..., T, 2] and valid [..., T]; got {tuple(xy.shape)} and "
            f"{tuple(valid.shape)}"
        )
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    lead, T = valid.shape[:-1], valid.shape[-1]
    out_dtype = xy.dtype if xy.is_floating_point() else torch.float32
    m = valid.reshape(-1, T).to(torch.bool)
    p = xy.reshape(-1, T, 2).to(torch.float64)
    p = torch.where(m[..., None], p, torch.zeros_like(p))
    # Recentre each track on its mean valid point (exact cancellation in float64).
    n = m.sum(-1, keepdim=True).clamp(min=1).to(torch.float64)
    p = p - (p.sum(-2) / n)[:, None, :]
    p = torch.where(m[..., None], p, torch.zeros_like(p))

    # (1) SG velocity: v_t = (1/dt) sum_k c_k p_{t+k}, on x and y as two channels of one batch.
    c = torch.tensor(
        savgol_kernel(window, polyorder, 1).copy(), dtype=torch.float64, device=xy.device
    )
    chans = p.permute(0, 2, 1).reshape(-1, 1, T)  # [M*2, 1, T]
    vel = F.conv1d(chans, c.view(1, 1, -1), padding=window // 2).view(-1, 2, T) / dt
    speed_valid = _window_valid(m, window)
    # (2) speed s_t = ||v_t||.
    speed = vel.norm(dim=1)
    speed = torch.where(speed_valid, speed, torch.zeros_like(speed))
    # (3) a_t = (s_{t+1} - s_{t-1}) / (2 dt); (4) j_t = (a_{t+1} - a_{t-1}) / (2 dt).
    accel, accel_valid = _central_diff(speed, speed_valid, dt)
    jerk, jerk_valid = _central_diff(accel, accel_valid, dt)
    # heading of the smoothed velocity and its central-difference rate (angles unwrapped per step)
    psi = torch.atan2(vel[:, 1], vel[:, 0])
    yaw_rate = torch.zeros_like(psi)
    yaw_rate_valid = torch.zeros_like(speed_valid)
    if T >= 3:
        dpsi = wrap_angle(psi[:, 2:] - psi[:, :-2])
        yaw_rate[:, 1:-1] = dpsi / (2.0 * dt)
        yaw_rate_valid[:, 1:-1] = speed_valid[:, 2:] & speed_valid[:, :-2]
    yaw_rate = torch.where(yaw_rate_valid, yaw_rate, torch.zeros_like(yaw_rate))

    def back(x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*lead, T).to(out_dtype)

    def back_m(x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*lead, T)

    return Motion(
        speed=back(speed),
        speed_valid=back_m(speed_valid),
        accel=back(accel),
        accel_valid=back_m(accel_valid),
        jerk=back(jerk),
        jerk_valid=back_m(jerk_valid),
        yaw_rate=back(yaw_rate),
        yaw_rate_valid=back_m(yaw_rate_valid),
    )
