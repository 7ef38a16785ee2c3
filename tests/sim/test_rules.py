"""Rule checks on hand-built scenes."""

import math

import torch

from marl_edit.scenario import AgentType
from marl_edit.sim import rules
from marl_edit.sources.synthetic import AgentSpec, make_scenario


def test_offroad_flags_only_boxes_past_the_edge():
    # three lanes at y = 0, 4, 8 with width 4: the road spans y in [-2, 10]
    sc = make_scenario(
        [
            AgentSpec(0.0, 4.0),
            AgentSpec(20.0, 8.9),
            AgentSpec(40.0, 9.1),
            AgentSpec(60.0, -1.0, yaw=0.3),
            AgentSpec(80.0, 9.7),
        ],
        steps=3,
    )
    exact = rules.offroad(sc, margin=0.0)
    assert exact.any[0].tolist() == [False, False, True, True, True]
    # the default tolerance (for noisy recorded lanes) forgives 0.1 m but not 0.7 m
    assert rules.offroad(sc).any[0].tolist() == [False, False, False, True, True]


def test_offroad_ignores_pedestrians_by_default():
    sc = make_scenario(
        [AgentSpec(0.0, 4.0), AgentSpec(0.0, 20.0, kind=AgentType.PEDESTRIAN)], steps=3
    )
    assert rules.offroad(sc).any[0].tolist() == [False, False]
    assert rules.offroad(sc, vehicles_only=False).any[0].tolist() == [False, True]


def test_kinematic_infeasibility_limits():
    sc = make_scenario(
        [
            AgentSpec(0.0, 0.0, speed=10.0, accel=3.0),
            AgentSpec(0.0, 4.0, speed=10.0, accel=8.0),
            AgentSpec(0.0, 8.0, speed=40.0, accel=-12.0),
        ],
        steps=31,
    )
    r = rules.kinematic_infeasibility(sc)
    assert r.checked.any(-1).all()  # 31 steps > the smoothing window
    assert r.any[0].tolist() == [False, True, True]


def _arc(speed: float, yaw_rate: float, steps: int = 41, yaw0: float = 0.0):
    """Positions of a constant-speed, constant-yaw-rate track (a circle arc)."""
    t = torch.arange(steps, dtype=torch.float64) * 0.1
    yaw = yaw0 + yaw_rate * t
    if yaw_rate == 0:
        xy = torch.stack([speed * t * math.cos(yaw0), speed * t * math.sin(yaw0)], -1)
    else:
        r = speed / yaw_rate
        xy = torch.stack(
            [r * (torch.sin(yaw) - math.sin(yaw0)), -r * (torch.cos(yaw) - math.cos(yaw0))], -1
        )
    return xy, yaw


def _track_scene(tracks):
    sc = make_scenario(
        [AgentSpec(0.0, 4.0 * i) for i in range(len(tracks))],
        steps=tracks[0][0].shape[0],
        dtype=torch.float64,
    )
    xy = torch.stack([t[0] for t in tracks])[None]
    yaw = torch.stack([t[1] for t in tracks])[None]
    return sc.replace(agent_xy=xy, agent_yaw=yaw, agent_speed=torch.full_like(yaw, 10.0))


def test_yaw_rate_and_steer_limits_from_positions():
    # 0.5 rad/s at 10 m/s is a normal curve; 2 rad/s at 10 m/s is beyond max_yaw_rate
    sc = _track_scene([_arc(10.0, 0.5), _arc(10.0, 2.0), _arc(10.0, 0.0, yaw0=math.pi)])
    r = rules.kinematic_infeasibility(sc)
    assert r.any[0].tolist() == [False, True, False]
    # heading west (yaw = +-pi) with the recorded yaw jumping across the wrap is not a violation
    xy, yaw = _arc(10.0, 0.0, yaw0=math.pi)
    yaw = torch.where(
        torch.arange(41) % 2 == 0,
        torch.full_like(yaw, math.pi - 1e-3),
        torch.full_like(yaw, -math.pi + 1e-3),
    )
    assert not rules.kinematic_infeasibility(_track_scene([(xy, yaw)])).any.any()


def test_wrong_way_on_a_one_way_road():
    east = _arc(10.0, 0.0)
    west_xy = torch.stack([100.0 - 10.0 * torch.arange(41) * 0.1, torch.full((41,), 4.0)], -1)
    sc = _track_scene([east, (west_xy + torch.tensor([0.0, 4.0]), torch.full((41,), math.pi))])
    r = rules.wrong_way(sc)
    assert r.any[0].tolist() == [False, True]


def test_initial_overlap_with_agent_and_region():
    sc = make_scenario(
        [AgentSpec(0.0, 0.0), AgentSpec(4.99, 0.0), AgentSpec(30.0, 4.0), AgentSpec(50.0, 8.0)],
        regions=[(51.0, 8.0, 0.0, 2.0, 2.0)],
        steps=3,
    )
    r = rules.initial_overlap(sc)
    assert r.any[0].tolist() == [True, True, False, True]
    sc2 = make_scenario([AgentSpec(0.0, 0.0), AgentSpec(5.01, 0.0)], steps=3)
    assert not rules.initial_overlap(sc2).any.any()
