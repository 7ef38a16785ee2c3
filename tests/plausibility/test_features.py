"""Agent-frame feature extraction: frame, lane resampling, neighbour selection, padding, mirror."""

import math

import torch

from marl_edit.plausibility.features import FeatureConfig, extract, mirror_y
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road
from marl_edit.testing.plausibility import transform

CFG = FeatureConfig(max_agents=3, max_lanes=3, lane_points=8, lane_back=10.0, lane_ahead=60.0)


def scene():
    agents = [
        AgentSpec(0.0, 0.0, speed=10.0),
        AgentSpec(50.0, 4.0, speed=10.0),  # target, lane 1
        AgentSpec(40.0, 8.0, speed=12.0),
        AgentSpec(300.0, 0.0, speed=12.0),  # beyond agent_radius
    ]
    return make_scenario(
        agents, straight_road(3, width=4.0), steps=61, t_now=10, dtype=torch.float64
    )


def test_agent_frame_future_and_history():
    f = extract(transform(scene(), 1.1, (30.0, -7.0)), 1, CFG)
    # constant 10 m/s along its heading: future x = 1, 2, ... m, y = 0; history behind it
    torch.testing.assert_close(f.future[0, :, 0], torch.arange(1, 51, dtype=torch.float64))
    assert f.future[0, :, 1].abs().max() < 1e-9
    torch.testing.assert_close(
        f.disp[0], torch.tensor([[1.0, 0.0]], dtype=torch.float64).expand(50, 2)
    )
    torch.testing.assert_close(f.last_disp[0], torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert f.hist_valid.all() and abs(f.hist[0, 0, 0].item() * 20.0 + 10.0) < 1e-9


def test_lane_resampling_on_a_straight_road():
    f = extract(scene(), 1, CFG)
    # lanes ordered by distance: own lane (lateral 0), then the two neighbours at y = -4 and +4
    xy = f.lanes[0, :, :, :2] * 20.0
    torch.testing.assert_close(xy[0, :, 1], torch.zeros(8, dtype=torch.float64), atol=1e-9, rtol=0)
    assert sorted(round(v) for v in xy[1:, 0, 1].tolist()) == [-4, 4]
    torch.testing.assert_close(xy[0, :, 0], torch.linspace(-10, 60, 8, dtype=torch.float64))
    torch.testing.assert_close(f.lanes[0, :, :, 2], torch.ones(3, 8, dtype=torch.float64))  # cos
    assert f.lanes_valid.all()


def test_lane_points_past_the_end_are_invalid():
    road = straight_road(1, length=130.0, start=0.0)  # lane from x = 0 to 130
    sc = make_scenario([AgentSpec(100.0, 0.0, speed=5.0)], road, steps=61, t_now=10)
    f = extract(sc, 0, FeatureConfig(max_lanes=2, lane_points=8, lane_back=10.0, lane_ahead=60.0))
    # x = 100 - 10 + 10 k: points beyond x = 130 (k >= 5, 130 itself included) are invalid
    assert f.lanes_valid[0, 0].tolist() == [True] * 5 + [False] * 3
    assert not f.lanes_valid[0, 1].any()  # only one lane: the second slot is padding


def test_neighbours_nearest_first_and_radius():
    f = extract(scene(), 1, CFG)
    ok = f.agents_valid.any(-1)[0]
    assert ok.tolist() == [True, True, False]  # agent 3 is 250 m away
    x = f.agents[0, :2, -1, 0] * 20.0  # at t_now
    assert [round(v) for v in x.tolist()] == [-10, -50]


def test_short_history_is_padded_invalid():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=10.0)], straight_road(1), steps=31, t_now=3)
    f = extract(sc, 0, CFG)
    assert f.hist_valid[0].tolist() == [False] * 7 + [True] * 4
    assert f.disp_valid[0].tolist() == [True] * 27 + [False] * 23


def test_mirror_flips_lateral_features():
    sc = make_scenario(
        [AgentSpec(0.0, 4.0, yaw=0.1, speed=10.0), AgentSpec(20.0, 8.0, speed=9.0)],
        straight_road(3),
        steps=61,
        t_now=10,
        dtype=torch.float64,
    )
    a, b = extract(sc, 0, CFG), extract(mirror_y(sc), 0, CFG)
    flip = torch.tensor([1.0, -1.0], dtype=torch.float64)
    torch.testing.assert_close(b.future, a.future * flip)
    torch.testing.assert_close(b.agents[..., :2], a.agents[..., :2] * flip)
    torch.testing.assert_close(b.agents[..., 3], -a.agents[..., 3])
    assert math.isclose(b.origin[0, 2].item(), -0.1)


def test_mirror_swaps_the_lanes_left_and_right_extents():
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0)])
    half = sc.lane_half_width.clone()
    half[..., 0] = 1.0  # narrower on the left
    m = mirror_y(sc.replace(lane_half_width=half))
    assert torch.equal(m.lane_half_width[..., 1], half[..., 0])
    assert torch.equal(m.lane_half_width[..., 0], half[..., 1])
