"""Forecasting head: metric code on hand-built numbers, targets, constant velocity, a fit."""

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.models import (
    ForecastConfig,
    Forecaster,
    VectorNetConfig,
    constant_velocity,
    displacement,
    future_targets,
    load_encoder,
    min_ade_fde,
    save_encoder,
    wta_loss,
)
from marl_edit.models.forecast import ModelFileError

TINY = VectorNetConfig(hidden=16, subgraph_layers=2, heads=2, ffn=32)


def straight_tracks(B=8, N=3, T=20, t_now=5, seed=0) -> dict:
    """Constant-velocity straight lines at random headings and speeds (no lanes, no regions)."""
    g = torch.Generator().manual_seed(seed)
    yaw = (torch.rand(B, N, 1, generator=g) * 2 - 1) * 3.0
    v = 2 + 15 * torch.rand(B, N, 1, generator=g)
    x0 = 30 * torch.randn(B, N, 2, generator=g)
    t = torch.arange(T, dtype=torch.float32) * 0.1
    d = torch.cat([torch.cos(yaw), torch.sin(yaw)], -1)  # [B, N, 2]
    xy = x0[:, :, None] + (v * t)[..., None] * d[:, :, None]
    return {
        "agent_xy": xy,
        "agent_yaw": yaw.expand(B, N, T).clone(),
        "agent_speed": v.expand(B, N, T).clone(),
        "agent_valid": torch.ones(B, N, T, dtype=torch.bool),
        "agent_size": torch.tensor([4.5, 1.8]).expand(B, N, 2).clone(),
        "agent_type": torch.zeros(B, N, dtype=torch.long),
        "lane_xy": torch.zeros(B, 1, 2, 2),
        "lane_valid": torch.zeros(B, 1, 2, dtype=torch.bool),
        "lane_width": torch.full((B, 1), 3.5),
        "region_box": torch.zeros(B, 1, 5),
        "region_valid": torch.zeros(B, 1, dtype=torch.bool),
        "t_now": torch.full((B,), t_now, dtype=torch.long),
    }


def test_min_ade_fde_of_a_known_mode_set():
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])  # [1, H=3, 2]
    modes = torch.stack(
        [
            gt[0] + torch.tensor([0.0, 1.0]),  # ADE 1, FDE 1
            gt[0] * 0.0,  # errors 1, 2, 3: ADE 2, FDE 3
            torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.5]]),  # ADE 1/6, FDE 0.5
        ]
    )[None]  # [1, K=3, H, 2]
    valid = torch.ones(1, 3, dtype=torch.bool)
    ade, fde = displacement(modes, gt, valid)
    assert torch.allclose(ade, torch.tensor([[1.0, 2.0, 0.5 / 3]]))
    assert torch.allclose(fde, torch.tensor([[1.0, 3.0, 0.5]]))
    made, mfde = min_ade_fde(modes, gt, valid)
    assert torch.allclose(made, torch.tensor([0.5 / 3])) and torch.allclose(
        mfde, torch.tensor([0.5])
    )
    # the last step invalid: ADE over the first two steps, FDE at step 2
    valid = torch.tensor([[True, True, False]])
    ade, fde = displacement(modes, gt, valid)
    assert torch.allclose(ade, torch.tensor([[1.0, 1.5, 0.0]]))
    assert torch.allclose(fde, torch.tensor([[1.0, 2.0, 0.0]]))


def test_wta_loss_picks_the_closest_mode():
    gt = torch.zeros(1, 4, 2)
    modes = torch.stack([torch.full((4, 2), 3.0), torch.full((4, 2), 0.1)])[None]
    logits = torch.zeros(1, 2)
    loss, parts = wta_loss(modes, logits, gt, torch.ones(1, 4, dtype=torch.bool))
    # huber(0.1) = 0.005 per coordinate, two coordinates; CE of uniform logits = log 2
    assert parts["reg"] == pytest.approx(0.01, rel=1e-4)
    assert parts["cls"] == pytest.approx(torch.log(torch.tensor(2.0)).item(), rel=1e-5)


def test_constant_velocity_is_exact_on_straight_tracks():
    obs = straight_tracks()
    cfg = ForecastConfig(horizon=10, min_future=5)
    tg = future_targets(obs, cfg)
    assert tg.target.all()
    ade, fde = min_ade_fde(tg.cv[:, :, None], tg.xy, tg.valid)
    assert ade.max() < 1e-4 and fde.max() < 1e-4
    # agent frame: the future runs along +x
    assert torch.allclose(tg.xy[..., 1], torch.zeros_like(tg.xy[..., 1]), atol=1e-4)


def test_constant_velocity_falls_back_to_speed_and_heading():
    obs = straight_tracks(B=1, N=1)
    obs["agent_valid"][:, :, 4] = False  # the step before now
    cv = constant_velocity(obs, 3)
    v = obs["agent_speed"][0, 0, 0]
    assert torch.allclose(cv[0, 0, :, 0], v * torch.tensor([0.1, 0.2, 0.3]))


def test_targets_need_enough_future():
    obs = straight_tracks(B=1, N=3, T=20, t_now=5)
    obs["agent_valid"][0, 1, 10:] = False  # 4 future steps left
    obs["agent_valid"][0, 2, 5] = False  # not valid now
    tg = future_targets(obs, ForecastConfig(horizon=10, min_future=5))
    assert tg.target.tolist() == [[True, False, False]]
    assert not tg.valid[0, 1:].any()


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="min_future"):
        ForecastConfig(horizon=10, min_future=20)
    with pytest.raises(ConfigError, match="modes"):
        ForecastConfig(modes=0)


def test_head_learns_straight_tracks():
    """A tiny model, a few hundred steps, predicting positions from scratch (no residual)."""
    torch.manual_seed(0)
    cfg = ForecastConfig(modes=2, horizon=10, min_future=5, hidden=32, residual=False)
    model = Forecaster(TINY, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    batches = [straight_tracks(B=16, seed=s) for s in range(4)]
    targets = [future_targets(b, cfg) for b in batches]
    for step in range(300):
        loss, _ = model.loss(batches[step % 4], targets[step % 4])
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = straight_tracks(B=16, seed=99)
    tg = future_targets(test, cfg)
    with torch.no_grad():
        modes, _ = model(test)
    ade, fde = min_ade_fde(modes[tg.target], tg.xy[tg.target], tg.valid[tg.target])
    # untrained scale: the mean displacement of the future is ~ v * 0.55 s ~ 5 m
    assert ade.mean() < 0.6, ade.mean()


def test_encoder_file_round_trip(tmp_path):
    torch.manual_seed(0)
    model = Forecaster(TINY, ForecastConfig(horizon=5, min_future=2))
    path = save_encoder(model.encoder, tmp_path / "enc.pt", meta={"note": "test"})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "marl_edit.vectornet_encoder" and raw["meta"] == {"note": "test"}
    enc = load_encoder(path).eval()
    assert enc.cfg == TINY
    obs = straight_tracks(B=2)
    model.encoder.eval()
    assert torch.equal(enc(obs).agents, model.encoder(obs).agents)
    (tmp_path / "bad.pt").write_bytes(b"nope")
    with pytest.raises(ModelFileError, match="bad.pt"):
        load_encoder(tmp_path / "bad.pt")


def test_no_target_gives_a_zero_loss():
    obs = straight_tracks(B=1, N=2, T=8, t_now=5)  # 2 future steps < min_future
    torch.manual_seed(0)
    model = Forecaster(TINY, ForecastConfig(horizon=5, min_future=3))
    loss, parts = model.loss(obs)
    assert float(loss.detach()) == 0.0 and parts == {"reg": 0.0, "cls": 0.0}
    loss.backward()
