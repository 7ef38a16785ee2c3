"""Rule-violation rates over agents."""

import math

from marl_edit.metrics import registry
from marl_edit.metrics.rule_violations import RULES, rule_violation_rate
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
    assert set(r) == set(RULES) | {"any"}
    assert r["infeasible"].agents == 1
    assert r["offroad"].agents == 1 and r["offroad"].steps == 31  # off at every step
    assert r["offroad"].step_rate == 31 / (6 * 31)
    assert r["initial_overlap"].agents == 2
    assert r["wrong_way"].agents == 1
    assert (r["any"].agents, r["any"].checked_agents) == (5, 6)
    assert r["any"].agent_rate == 5 / 6
    assert registry.get("rule_violation_rate") is rule_violation_rate
