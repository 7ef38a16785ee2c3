"""Rule-violation rates over agents."""

import math

from marl_edit.metrics import registry
from marl_edit.metrics.rule_violations import (
    REGION_RULES,
    RULES,
    rule_violation_rate,
    rule_violations,
)
from marl_edit.sources.synthetic import AgentSpec, make_scenario


def test_rates_count_agents_that_break_each_rule():
    agents = [
        AgentSpec(0.0, 4.0, speed=10.0),  # clean
        AgentSpec(30.0, 4.0, speed=10.0, accel=9.0),  # infeasible acceleration
        AgentSpec(60.0, 12.0, speed=10.0),  # off the 3-lane road (y in [-2, 10])
        AgentSpec(90.0, 0.0, speed=10.0),
        AgentSpec(93.0, 0.0, speed=10.0),  # overlap at t0
        AgentSpec(200.0, 8.0, yaw=math.pi, speed=10.0),  # against the lane direction
    ]
    sc = make_scenario(agents, steps=31)
    r = rule_violation_rate(sc, t_first=0)
    assert set(r) == set(RULES) | set(REGION_RULES) | {"any"}
    assert all(r[k].checked_agents == 0 for k in REGION_RULES)  # no region in the scene
    assert r["infeasible"].agents == 1
    assert r["offroad"].agents == 1 and r["offroad"].steps == 31  # off at every step
    assert r["offroad"].step_rate == 31 / (6 * 31)
    assert r["initial_overlap"].agents == 2
    assert r["wrong_way"].agents == 1
    assert (r["any"].agents, r["any"].checked_agents) == (5, 6)
    assert r["any"].agent_rate == 5 / 6
    assert registry.get("rule_violation_rate") is rule_violation_rate


def test_every_undrivable_gate_is_a_region_rule_of_the_metric():
    """Regions a method could place without the editor's gates: each breaks the rule of the
    gate that would have refused it, and ``any`` counts regions beside agents."""
    agents = [
        AgentSpec(0.0, 4.0, speed=20.0),  # the AV, lane y = 4
        AgentSpec(100.0, 0.0, speed=10.0),  # drives through x = 100..130 in lane y = 0
    ]
    regions = [
        (20.0, 4.0, 0.0, 4.8, 1.9),  # in the AV's stopping path (38.6 m at 20 m/s)
        (120.0, 0.0, 0.0, 4.8, 1.9),  # on the car's logged path
        (200.0, 6.0, 0.0, 4.8, 1.9),  # on the line between lanes y = 4 and y = 8
        (300.0, 8.0, 0.3, 4.8, 1.9),  # turned 0.3 rad from its lane
        (400.0, 4.0, 0.0, 4.8, 1.9),
        (402.0, 4.0, 0.0, 4.8, 1.9),  # overlaps the one before
    ]
    sc = make_scenario(agents, steps=31, regions=regions)
    flags = rule_violations(sc)
    assert flags["region_in_stopping_path"][0].tolist() == [[1, 0, 0, 0, 0, 0]]
    assert flags["region_driven_through"][0].tolist() == [[0, 1, 0, 0, 0, 0]]
    assert flags["region_between_lanes"][0].tolist() == [[0, 0, 1, 0, 0, 0]]
    assert flags["region_misaligned"][0].tolist() == [[0, 0, 0, 1, 0, 0]]
    assert flags["region_overlap"][0].tolist() == [[0, 0, 0, 0, 1, 1]]
    assert flags["region_too_many"][0].tolist() == [[0, 0, 1, 1, 1, 1]]  # 6 > 2 per scene
    # the car's future is not held against the box where traffic reacts to regions
    reacting = rule_violations(sc, reacts_to_regions=True)
    assert not reacting["region_driven_through"][0].any()
    r = rule_violation_rate(sc)
    assert r["region_overlap"].agents == 2 and r["region_overlap"].checked_agents == 6
    assert (r["any"].agents, r["any"].checked_agents) == (6, 2 + 6)  # every region, no agent
