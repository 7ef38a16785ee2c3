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
        ],
        steps=3,
    )
    r = rules.offroad(sc)
    assert r.any[0].tolist() == [False, False, True, True]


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
            AgentSpec(0.0, 8.0, speed=30.0, accel=-12.0),
        ],
        steps=11,
    )
    r = rules.kinematic_infeasibility(sc)
    assert r.any[0].tolist() == [False, True, True]


def test_yaw_rate_and_steer_limits():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=10.0), AgentSpec(0.0, 4.0, speed=10.0)], steps=6)
    yaw = sc.agent_yaw.clone()
    yaw[0, 1, 3:] += 0.3  # 3 rad/s jump
    r = rules.kinematic_infeasibility(sc.replace(agent_yaw=yaw))
    assert r.any[0].tolist() == [False, True]
    # the wrap-around at +-pi is not a violation
    yaw = torch.full_like(sc.agent_yaw, math.pi - 0.001)
    yaw[..., 3:] = -math.pi + 0.001
    assert not rules.kinematic_infeasibility(sc.replace(agent_yaw=yaw)).any.any()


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
