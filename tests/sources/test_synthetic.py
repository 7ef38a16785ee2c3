"""Hand-built micro-scenes: known tracks and argument checks."""

import math

import pytest
import torch

from marl_edit.scenario import AgentType
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road


def test_constant_acceleration_track_stops_at_zero_speed():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=10.0, accel=-5.0)], steps=31, dtype=torch.float64)
    # v(t) = max(10 - 5 t, 0): stopped after 2 s, at s = 10 * 2 - 0.5 * 5 * 4 = 10 m
    assert sc.agent_speed[0, 0, 20].item() == pytest.approx(0.0)
    assert sc.agent_xy[0, 0, 30, 0].item() == pytest.approx(10.0)
    assert sc.agent_xy[0, 0, 10, 0].item() == pytest.approx(10 * 1 - 0.5 * 5 * 1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(x=math.nan, y=0.0), "AgentSpec.x must be a finite number, got nan"),
        (dict(x=0.0, y=math.inf), "AgentSpec.y must be a finite number, got inf"),
        (dict(x=0.0, y=0.0, speed=math.nan), "AgentSpec.speed must be a finite number"),
        (dict(x=0.0, y=0.0, length=0.0), "AgentSpec.length must be > 0, got 0.0"),
        (dict(x=0.0, y=0.0, width=-2.0), "AgentSpec.width must be > 0, got -2.0"),
        (dict(x=0.0, y=0.0, kind=0), "AgentSpec.kind must be an AgentType, got 0"),
    ],
)
def test_agent_spec_checks_its_fields(kwargs, message):
    with pytest.raises(ValueError) as info:
        AgentSpec(**kwargs)
    assert str(info.value).startswith(message), str(info.value)
    assert AgentSpec(0.0, 0.0, kind=AgentType.TRUCK).kind is AgentType.TRUCK


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: straight_road(0), "straight_road: n_lanes must be >= 1, got 0"),
        (lambda: straight_road(width=math.nan), "straight_road: width must be a finite number"),
        (lambda: straight_road(length=0.0), "straight_road: length must be > 0, got 0.0"),
        (lambda: make_scenario([AgentSpec(0, 0)], steps=0), "make_scenario: steps must be >= 1"),
        (
            lambda: make_scenario([AgentSpec(0, 0)], steps=5, t_now=5),
            "make_scenario: t_now must be < steps = 5, got 5",
        ),
        (lambda: make_scenario([AgentSpec(0, 0)], dt=0.0), "make_scenario: dt must be > 0"),
        (lambda: make_scenario([]), "make_scenario: agents must hold at least one AgentSpec"),
    ],
)
def test_scene_builders_check_their_arguments(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert str(info.value).startswith(message), str(info.value)
