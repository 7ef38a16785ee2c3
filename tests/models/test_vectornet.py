"""VectorNet encoder: shapes, padding invariance, frame invariance, degenerate scenes, gradients."""

import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.models import (
    FEATURES,
    AgentWindow,
    PolylineConfig,
    VectorNet,
    VectorNetConfig,
    scene_polylines,
)

TINY = VectorNetConfig(hidden=16, subgraph_layers=2, heads=2, ffn=32)


def scene(B=2, N=4, T=12, L=3, P=9, R=2, seed=0, t_now=5) -> dict:
    """Random micro-scenes: agents driving roughly along +x, lanes along x, one region."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(T, dtype=torch.float32)
    v = 5 + 10 * torch.rand(B, N, 1, generator=g)
    y0 = 3.5 * torch.randint(-1, 2, (B, N, 1), generator=g).float()
    x0 = 40 * torch.rand(B, N, 1, generator=g) - 20
    xy = torch.stack([x0 + v * 0.1 * steps, y0 + 0.1 * torch.randn(B, N, T, generator=g)], -1)
    valid = torch.rand(B, N, T, generator=g) > 0.1
    valid[:, 0] = True
    lane_x = torch.linspace(-50, 50, P)
    lane_xy = torch.stack(
        [lane_x.expand(B, L, P), 3.5 * (torch.arange(L) - 1.0)[None, :, None].expand(B, L, P)], -1
    )
    lane_valid = torch.ones(B, L, P, dtype=torch.bool)
    lane_valid[:, -1, P // 2 :] = False
    region = torch.tensor([10.0, 7.0, 0.3, 4.0, 2.0]).expand(B, R, 5).clone()
    region_valid = torch.zeros(B, R, dtype=torch.bool)
    region_valid[:, 0] = True
    return {
        "agent_xy": xy,
        "agent_yaw": 0.05 * torch.randn(B, N, T, generator=g),
        "agent_speed": v.expand(B, N, T).clone(),
        "agent_valid": valid,
        "agent_size": torch.tensor([4.5, 1.8]).expand(B, N, 2).clone(),
        "agent_type": torch.zeros(B, N, dtype=torch.long),
        "lane_xy": lane_xy,
        "lane_valid": lane_valid,
        "lane_width": torch.full((B, L), 3.5),
        "region_box": region,
        "region_valid": region_valid,
        "t_now": torch.full((B,), t_now, dtype=torch.long),
        "edit_count": torch.zeros(B, dtype=torch.long),  # ignored extra key
    }


def model(cfg=TINY, seed=0) -> VectorNet:
    torch.manual_seed(seed)
    return VectorNet(cfg).eval()


def pad(obs: dict, agents=0, lanes=0, regions=0, points=0) -> dict:
    """``obs`` with empty slots / lanes / regions / lane points appended."""
    o = dict(obs)

    def grow(x, dim, k):
        shape = list(x.shape)
        shape[dim] = k
        return torch.cat([x, torch.zeros(shape, dtype=x.dtype)], dim)

    for key in ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type"):
        o[key] = grow(o[key], 1, agents)
    for key in ("lane_xy", "lane_valid", "lane_width"):
        o[key] = grow(o[key], 1, lanes)
    for key in ("lane_xy", "lane_valid"):
        o[key] = grow(o[key], 2, points)
    for key in ("region_box", "region_valid"):
        o[key] = grow(o[key], 1, regions)
    return o


def test_shapes_and_polylines():
    obs = scene()
    poly = scene_polylines(obs, TINY.polylines)
    assert poly.agents.vectors.shape == (2, 4, 12, FEATURES)
    assert poly.lanes.vectors.shape[:2] == (2, 3) and poly.regions.vectors.shape == (
        2,
        2,
        4,
        FEATURES,
    )
    # history only: no vector after t_now
    assert not poly.agents.valid[..., 6:].any()
    full = scene_polylines(obs, PolylineConfig(agent_window=AgentWindow.FULL))
    assert torch.equal(full.agents.valid, obs["agent_valid"])
    enc = model()(obs)
    assert enc.scene.shape == (2, 16) and enc.agents.shape == (2, 4, 16)
    assert enc.agent_valid.shape == (2, 4)


def test_av_frame_of_polylines():
    """The AV at t_now sits at the origin heading +x; its last vector ends there."""
    obs = scene()
    poly = scene_polylines(obs, PolylineConfig())
    end = poly.agents.vectors[:, 0, 5, 2:4]
    assert torch.allclose(end, torch.zeros_like(end), atol=1e-6)
    assert torch.allclose(poly.agents.vectors[:, 0, 5, 6], torch.ones(2))  # cos of relative yaw


def test_padding_changes_nothing():
    obs = scene()
    net = model()
    a = net(obs)
    b = net(pad(obs, agents=3, lanes=2, regions=2, points=4))
    assert torch.allclose(a.scene, b.scene, atol=1e-6, rtol=0)
    assert torch.allclose(a.agents, b.agents[:, :4], atol=1e-6, rtol=0)
    assert torch.equal(b.agents[:, 4:], torch.zeros_like(b.agents[:, 4:]))
    assert not b.agent_valid[:, 4:].any()


def test_empty_slot_in_the_middle_is_zero_and_ignored():
    obs = scene(N=5)
    obs["agent_valid"][:, 2] = False
    net = model()
    a = net(obs)
    assert torch.equal(a.agents[:, 2], torch.zeros_like(a.agents[:, 2]))
    keep = [0, 1, 3, 4]
    sub = {k: (v[:, keep] if k.startswith("agent_") else v) for k, v in obs.items()}
    b = net(sub)
    assert torch.allclose(a.agents[:, keep], b.agents, atol=1e-6, rtol=0)


def test_rotation_and_translation_change_no_embedding():
    obs = scene()
    net = model()
    a = net(obs)
    psi, shift = 1.1, torch.tensor([123.0, -45.0])
    c, s = math.cos(psi), math.sin(psi)
    rot = torch.tensor([[c, -s], [s, c]])
    o = dict(obs)
    o["agent_xy"] = obs["agent_xy"] @ rot.T + shift
    o["lane_xy"] = obs["lane_xy"] @ rot.T + shift
    o["agent_yaw"] = obs["agent_yaw"] + psi
    box = obs["region_box"].clone()
    box[..., :2] = box[..., :2] @ rot.T + shift
    box[..., 2] += psi
    o["region_box"] = box
    b = net(o)
    assert torch.allclose(a.scene, b.scene, atol=1e-5, rtol=0)
    assert torch.allclose(a.agents, b.agents, atol=1e-5, rtol=0)


def test_only_av_scene_is_finite():
    obs = scene(N=1, L=1, R=1)
    obs["lane_valid"][:] = False
    obs["region_valid"][:] = False
    enc = model()(obs)
    assert torch.isfinite(enc.scene).all() and torch.isfinite(enc.agents).all()
    assert enc.agent_valid.all()
    # no polyline at all: still finite (zeros)
    obs["agent_valid"][:] = False
    enc = model()(obs)
    assert torch.equal(enc.scene, torch.zeros_like(enc.scene))


def test_gradient_reaches_every_parameter():
    net = model().train()
    enc = net(scene())
    (enc.scene.square().sum() + enc.agents.square().sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_batch_rows_are_independent():
    obs = scene(B=3)
    net = model()
    a = net(obs)
    one = {k: v[1:2] for k, v in obs.items()}
    b = net(one)
    assert torch.allclose(a.agents[1:2], b.agents, atol=1e-6, rtol=0)


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="hidden"):
        VectorNetConfig(hidden=30, heads=4)
    with pytest.raises(ConfigError, match="subgraph_layers"):
        VectorNetConfig(subgraph_layers=0)
    with pytest.raises(ConfigError, match="lane_stride"):
        PolylineConfig(lane_stride=0)
    with pytest.raises(ConfigError, match="scale"):
        PolylineConfig(scale=-1.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_same_on_cuda():
    obs = scene()
    net = model()
    a = net(obs)
    b = net.cuda()({k: v.cuda() for k, v in obs.items()})
    assert torch.allclose(a.agents, b.agents.cpu(), atol=1e-4)


def test_padding_changes_nothing_in_inference_mode():
    """Under no_grad + eval (the attention fast path) too."""
    obs = scene()
    net = model()
    with torch.no_grad():
        a = net(obs)
        b = net(pad(obs, agents=2, lanes=1, regions=1))
    assert torch.allclose(a.agents, b.agents[:, :4], atol=1e-6, rtol=0)
    assert torch.allclose(a.scene, b.scene, atol=1e-6, rtol=0)
