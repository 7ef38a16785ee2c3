"""The PlausibilityModel contract, checked on both models (untrained tiny ones: fast)."""

import math

import pytest
import torch

from marl_edit.plausibility.base import PlausibilityModel, displacements_to_states
from marl_edit.testing.plausibility import tiny, traffic, transform

KINDS = ["cvae", "ar"]


@pytest.mark.parametrize("kind", KINDS)
def test_score_shape_and_agent_index_forms(kind):
    model = tiny(kind)
    assert isinstance(model, PlausibilityModel)
    sc = traffic(5)
    with torch.no_grad():
        s0 = model.score(sc, 0)
        s2 = model.score(sc, 2)
        mixed = model.score(sc, torch.tensor([0, 2, 0, 2, 1]))
        s1 = model.score(sc, 1)
    assert s0.shape == (5,) and torch.isfinite(s0).all()
    want = torch.stack([s0[0], s2[1], s0[2], s2[3], s1[4]])
    torch.testing.assert_close(mixed, want)
    assert not torch.allclose(s0, s2)


@pytest.mark.parametrize("kind", KINDS)
def test_frame_invariance(kind):
    model = tiny(kind)
    sc = traffic(4)
    moved = transform(sc, angle=2.3, shift=(812.0, -455.0))
    with torch.no_grad():
        a, b = model.score(sc, 1), model.score(moved, 1)
        # a tiny rotation changes the scene for real if the frame transform were wrong
        c = model.score(transform(sc, 0.0, (0.0, 0.0)).replace(agent_xy=sc.agent_xy * 1.05), 1)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    assert not torch.allclose(a, c, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("kind", KINDS)
def test_invalid_future_steps_are_masked(kind):
    model = tiny(kind)
    sc = traffic(3)
    valid = sc.agent_valid.clone()
    valid[:, 0, 40:] = False
    masked = sc.replace(agent_valid=valid, agent_xy=sc.agent_xy * valid[..., None])
    junk = masked.agent_xy.clone()
    junk[:, 0, 40:] = 1e4  # garbage where invalid must not matter
    with torch.no_grad():
        a = model.score(masked, 0)
        b = model.score(masked.replace(agent_xy=junk), 0)
        full = model.score(sc, 0)
        # fewer future steps in the scenario = those steps invalid
        short = model.score(
            sc.index([0, 1, 2]).replace(
                **{
                    k: getattr(sc, k)[:, :, :40]
                    for k in ("agent_xy", "agent_yaw", "agent_speed", "agent_valid")
                }
            ),
            0,
        )
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, short)
    assert not torch.allclose(a, full)
    none = sc.replace(
        agent_valid=sc.agent_valid.clone().index_fill_(2, torch.arange(11, 61), False)
    )
    with torch.no_grad():
        assert (model.score(none, 0) == 0).all()


@pytest.mark.parametrize("kind", KINDS)
def test_sample_shape_frame_and_seed(kind):
    model = tiny(kind)
    sc = transform(traffic(4), angle=0.7, shift=(100.0, 50.0))
    with torch.no_grad():
        a = model.sample(sc, 1, generator=torch.Generator().manual_seed(3))
        b = model.sample(sc, 1, generator=torch.Generator().manual_seed(3))
        c = model.sample(sc, 1, generator=torch.Generator().manual_seed(4))
    assert a.shape == (4, model.horizon, 4)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)
    # starts next to the agent's position at t_now, in the scenario's frame
    p0 = sc.agent_xy[:, 1, sc.t_now].float()
    assert ((a[:, 0, :2] - p0).norm(dim=-1) < 10.0).all()
    # speed = |displacement| / dt and yaw = path direction where moving
    d = torch.diff(a[..., :2], dim=1)
    torch.testing.assert_close(a[:, 1:, 3], d.norm(dim=-1) / sc.dt, rtol=1e-4, atol=1e-3)
    moving = d.norm(dim=-1) > 0.05
    yaw = torch.atan2(d[..., 1], d[..., 0])
    err = torch.remainder(a[:, 1:, 2] - yaw + math.pi, 2 * math.pi) - math.pi
    assert err[moving].abs().max() < 1e-3


def test_displacements_to_states_known_answer():
    disp = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.0, 2.0]]])
    origin = torch.tensor([[10.0, 5.0, math.pi / 2]])  # heading +y
    st = displacements_to_states(disp, origin, 0.5)
    torch.testing.assert_close(st[0, :, :2], torch.tensor([[10.0, 6.0], [10.0, 6.0], [8.0, 6.0]]))
    yaw = torch.tensor([math.pi / 2, math.pi / 2, math.pi])  # the still step keeps its yaw
    torch.testing.assert_close(torch.cos(st[0, :, 2]), torch.cos(yaw))
    torch.testing.assert_close(torch.sin(st[0, :, 2]), torch.sin(yaw))
    torch.testing.assert_close(st[0, :, 3], torch.tensor([2.0, 0.0, 4.0]))
