"""Common-sense rules for added agents, on hand-built micro-scenes."""

import math

import torch

from marl_edit.plausibility.rules import CommonSenseConfig, box_distance, check_added_agent
from marl_edit.scenario import Scenario
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road


def scene(added: AgentSpec, others=(AgentSpec(0.0, 0.0, speed=10.0),)) -> Scenario:
    """3 lanes of 4 m at y = 0, 4, 8; the added agent is the last one."""
    return make_scenario([*others, added], straight_road(3, width=4.0), steps=21, t_now=0)


def check(sc: Scenario, **kw):
    return check_added_agent(sc, sc.num_agents - 1, CommonSenseConfig(**kw))


def test_good_agent_passes():
    r = check(scene(AgentSpec(30.0, 4.2, yaw=0.05, speed=12.0)))
    assert r.ok.tolist() == [True]
    assert r.reasons() == [[]]
    assert abs(r.lateral.item() - 0.2) < 1e-5 and r.lane.item() == 1


def test_between_lanes_or_off_road():
    # y = 10.5 is 2.5 m right of lane 2's centre (half width 2 m): off every lane
    r = check(scene(AgentSpec(30.0, 10.5)))
    assert r.reasons() == [["on_lane"]]
    # right at the lane boundary counts as on the lane, just past it does not
    assert check(scene(AgentSpec(30.0, 2.0 - 1e-4))).ok.item()
    assert check(scene(AgentSpec(30.0, -2.01))).reasons() == [["on_lane"]]


def test_heading_bound():
    assert check(scene(AgentSpec(30.0, 4.0, yaw=math.radians(29.0)))).ok.item()
    assert check(scene(AgentSpec(30.0, 4.0, yaw=math.radians(31.0)))).reasons() == [["heading"]]
    # wrong-way driver
    assert "heading" in check(scene(AgentSpec(30.0, 4.0, yaw=math.pi))).reasons()[0]


def test_gap_between_boxes():
    # boxes 5 m long: centres 6.9 m apart along x -> 1.9 m bumper gap (< 2 m), 7.1 -> 2.1 m
    close = check(scene(AgentSpec(6.9, 0.0)))
    assert close.reasons() == [["gap"]] and abs(close.gap.item() - 1.9) < 1e-5
    assert check(scene(AgentSpec(7.1, 0.0))).ok.item()
    overlap = check(scene(AgentSpec(1.0, 0.5)))
    assert overlap.gap.item() == 0.0 and "gap" in overlap.reasons()[0]
    # a smaller bound lets the close one through
    assert check(scene(AgentSpec(6.9, 0.0)), min_gap=1.5).ok.item()


def test_batched_with_agent_index_tensor():
    a = scene(AgentSpec(30.0, 4.0), others=(AgentSpec(0.0, 0.0), AgentSpec(60.0, 8.0)))
    b = scene(AgentSpec(30.0, 4.0, yaw=math.pi), others=(AgentSpec(0.0, 0.0), AgentSpec(60.0, 8.0)))
    sc = Scenario.stack([a, b, a])
    r = check_added_agent(sc, torch.tensor([2, 2, 1]))
    assert r.ok.tolist() == [True, False, True]
    assert r.violations["heading"].tolist() == [False, True, False]
    assert r.ok.shape == (3,)


def test_box_distance_known_answers():
    a = torch.tensor([0.0, 0.0, 0.0, 4.0, 2.0])
    b = torch.tensor([10.0, 0.0, 0.0, 4.0, 2.0])  # 6 m gap along x
    assert abs(box_distance(a, b).item() - 6.0) < 1e-6
    c = torch.tensor([0.0, 5.0, math.pi / 2, 4.0, 2.0])  # rotated, 5 - 1 - 2 = 2 m gap along y
    assert abs(box_distance(a, c).item() - 2.0) < 1e-6
    d = torch.tensor([3.0, 2.0, 0.0, 4.0, 2.0])  # shares the edge piece y = 1, 1 <= x <= 2
    assert box_distance(a, d).item() == 0.0
    e = torch.tensor([5.0, 4.0, 0.0, 4.0, 2.0])  # diagonal: corner (2, 1) to corner (3, 3)
    assert abs(box_distance(a, e).item() - math.sqrt(5.0)) < 1e-6
