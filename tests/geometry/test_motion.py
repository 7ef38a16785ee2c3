"""Smoothed kinematics: known answers on hand-built tracks, masks, precision."""

import math

import pytest
import torch

from marl_edit.geometry.motion import SG_WINDOW, savgol_kernel, smoothed_motion

DT = 0.1


def straight_track(T=80, x0=0.0, y0=0.0, v0=3.0, a=1.5, j=0.0, heading=0.0, dtype=torch.float64):
    """x = x0 + v0 t + a t^2/2 + j t^3/6 along a fixed heading; returns xy [T, 2] and t [T]."""
    t = torch.arange(T, dtype=torch.float64) * DT
    s = v0 * t + 0.5 * a * t**2 + j * t**3 / 6.0
    xy = torch.stack([x0 + s * math.cos(heading), y0 + s * math.sin(heading)], -1)
    return xy.to(dtype), t


def ones(T):
    return torch.ones(T, dtype=torch.bool)


def test_sg_kernel_differentiates_cubics_exactly():
    c = savgol_kernel(SG_WINDOW, 3, 1)
    k = torch.arange(SG_WINDOW, dtype=torch.float64) - SG_WINDOW // 2
    for poly, deriv0 in ((k, 1.0), (k**2 + 2 * k, 2.0), (k**3 - k, -1.0)):
        assert float(torch.tensor(c) @ poly) == pytest.approx(deriv0, abs=1e-12)


@pytest.mark.parametrize("heading", [0.0, 0.7, -2.5])
def test_constant_acceleration_track(heading):
    xy, t = straight_track(heading=heading, x0=5.0, y0=-3.0)
    k = smoothed_motion(xy, ones(len(t)), DT)
    v = k.speed_valid
    torch.testing.assert_close(k.speed[v], 3.0 + 1.5 * t[v], atol=1e-6, rtol=0)
    torch.testing.assert_close(
        k.accel[k.accel_valid], torch.full_like(t, 1.5)[k.accel_valid], atol=1e-6, rtol=0
    )
    assert k.jerk[k.jerk_valid].abs().max() < 1e-6


def test_constant_jerk_track():
    xy, t = straight_track(v0=2.0, a=0.5, j=0.8)
    k = smoothed_motion(xy, ones(len(t)), DT)
    torch.testing.assert_close(
        k.speed[k.speed_valid], (2.0 + 0.5 * t + 0.4 * t**2)[k.speed_valid], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        k.accel[k.accel_valid], (0.5 + 0.8 * t)[k.accel_valid], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        k.jerk[k.jerk_valid], torch.full_like(t, 0.8)[k.jerk_valid], atol=1e-6, rtol=0
    )


def test_constant_speed_circle():
    T, R, speed = 120, 20.0, 10.0
    t = torch.arange(T, dtype=torch.float64) * DT
    w = speed / R
    xy = torch.stack([R * torch.cos(w * t), R * torch.sin(w * t)], -1)
    k = smoothed_motion(xy, ones(T), DT)
    s = k.speed[k.speed_valid]
    assert (s.max() - s.min()) < 1e-9  # exactly constant: the SG filter is LTI
    assert s.mean() == pytest.approx(speed, rel=1e-3)  # and barely attenuated at 0.5 rad/s
    assert k.accel[k.accel_valid].abs().max() < 1e-6
    assert k.jerk[k.jerk_valid].abs().max() < 1e-6


def test_float32_far_from_origin():
    """Positions ~1000 m in float32: no precision lost beyond the rounding of the input itself."""
    xy64, t = straight_track(x0=1000.0, y0=1000.0, heading=0.3)
    xy32 = xy64.to(torch.float32)
    k32 = smoothed_motion(xy32, ones(len(t)), DT)
    assert k32.speed.dtype == torch.float32
    # Same input values processed in float64 -> identical up to the output cast.
    k_ref = smoothed_motion(xy32.to(torch.float64), ones(len(t)), DT)
    for name in ("speed", "accel", "jerk"):
        torch.testing.assert_close(
            getattr(k32, name).double(), getattr(k_ref, name), atol=1e-6, rtol=1e-6
        )
    # Against the truth, only the float32 rounding of the input (~3e-5 m) remains.
    v = k32.speed_valid
    assert (k32.speed[v].double() - (3.0 + 1.5 * t[v])).abs().max() < 1e-3
    assert (k32.accel[k32.accel_valid] - 1.5).abs().max() < 1e-2
    assert k32.jerk[k32.jerk_valid].abs().max() < 5e-2


def test_validity_follows_runs_and_ignores_garbage():
    T = 60
    xy, _ = straight_track(T=T)
    valid = ones(T)
    valid[20] = False  # runs [0, 20) and [21, 60): lengths 20 and 39
    dirty = xy.clone()
    dirty[20] = torch.tensor([float("nan"), 1e9])
    k = smoothed_motion(dirty, valid, DT)
    h = SG_WINDOW // 2
    for mask, shrink in ((k.speed_valid, h), (k.accel_valid, h + 1), (k.jerk_valid, h + 2)):
        expect = torch.zeros(T, dtype=torch.bool)
        expect[shrink : 20 - shrink] = True
        expect[21 + shrink : T - shrink] = True
        assert torch.equal(mask, expect)
    for name in ("speed", "accel", "jerk"):
        value, m = getattr(k, name), getattr(k, f"{name}_valid")
        assert torch.isfinite(value).all()
        assert (value[~m] == 0).all()
    clean = smoothed_motion(xy, ones(T), DT)
    torch.testing.assert_close(k.speed[k.speed_valid], clean.speed[k.speed_valid])
    torch.testing.assert_close(k.jerk[k.jerk_valid], clean.jerk[k.jerk_valid])


def test_short_track_is_all_invalid():
    xy, _ = straight_track(T=SG_WINDOW - 1)
    k = smoothed_motion(xy, ones(SG_WINDOW - 1), DT)
    assert not k.speed_valid.any() and not k.jerk_valid.any()
    assert (k.speed == 0).all()


def test_batched_matches_per_track():
    g = torch.Generator().manual_seed(0)
    B, N, T = 2, 3, 40
    xy = torch.randn(B, N, T, 2, generator=g, dtype=torch.float64).cumsum(2)
    valid = torch.rand(B, N, T, generator=g) > 0.05
    k = smoothed_motion(xy, valid, DT)
    assert k.speed.shape == k.jerk_valid.shape == (B, N, T)
    for b in range(B):
        for n in range(N):
            one = smoothed_motion(xy[b, n], valid[b, n], DT)
            torch.testing.assert_close(one.jerk, k.jerk[b, n])
            assert torch.equal(one.jerk_valid, k.jerk_valid[b, n])


def test_smoothing_reduces_noise():
    g = torch.Generator().manual_seed(1)
    T = 400
    xy, _ = straight_track(T=T, a=0.0, v0=10.0)
    noisy = xy + 0.05 * torch.randn(T, 2, generator=g, dtype=torch.float64)
    k = smoothed_motion(noisy, ones(T), DT)
    raw_speed = (noisy[1:] - noisy[:-1]).norm(dim=-1) / DT
    assert k.speed[k.speed_valid].std() < 0.3 * raw_speed.std()


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="xy must be"):
        smoothed_motion(torch.zeros(5, 3), ones(5), DT)
    with pytest.raises(ValueError, match="dt"):
        smoothed_motion(torch.zeros(5, 2), ones(5), 0.0)
