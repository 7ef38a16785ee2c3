"""Traffic-rule violation rate: the share of agents (and undrivable regions) that break a rule.

Agent rules (``marl_edit.sim.rules``): off-road (a box corner beyond the lane strips plus a
tolerance), overlap with another agent or an undrivable region at the first step, kinematic
infeasibility (named limits on acceleration, yaw rate, steering, speed) and driving against the
lane direction. Region rules (``marl_edit.sim.region_rules``, the gates of the Undrivable edit,
so a method that places boxes is judged by the rules the editor is held to): ``region_overlap``,
``region_driven_through``, ``region_misaligned``, ``region_between_lanes``,
``region_in_stopping_path``, ``region_too_many``.

    rate_r = #{agents violating r at some checked step} / #{agents with a checked step}
    rate_region_r = #{regions violating r} / #{valid regions}
    rate_any = #{agents and regions violating any rule} / #{agents checked + valid regions}
"""

from __future__ import annotations

import dataclasses

from marl_edit.geometry import lanes as L
from marl_edit.metrics.registry import register
from marl_edit.scenario import Scenario
from marl_edit.sim import region_rules, rules

RULES = ("offroad", "initial_overlap", "infeasible", "wrong_way")
"""The agent rules."""
REGION_RULES = tuple(f"region_{r}" for r in region_rules.RULES)
"""The region rules (one check per valid region)."""


@dataclasses.dataclass(frozen=True)
class RuleRate:
    """Violation counts of one rule over a batch."""

    agents: int
    """Agents that violate the rule at some checked step."""
    checked_agents: int
    steps: int
    """Checked agent-steps that violate it (initial overlap: agents at the first step)."""
    checked_steps: int

    @property
    def agent_rate(self) -> float:
        return self.agents / self.checked_agents if self.checked_agents else float("nan")

    @property
    def step_rate(self) -> float:
        return self.steps / self.checked_steps if self.checked_steps else float("nan")

    def __add__(self, other: RuleRate) -> RuleRate:
        return RuleRate(
            *(
                a + b
                for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other), strict=True)
            )
        )


def _results(
    scenario: Scenario,
    t_first: int | None,
    regions: region_rules.RegionRules,
    reacts_to_regions: bool,
) -> dict[str, rules.RuleResult]:
    geom = L.LaneGeometry.from_scenario(scenario)
    out = {
        "offroad": rules.offroad(scenario, geom),
        "initial_overlap": rules.initial_overlap(scenario, t_first),
        "infeasible": rules.kinematic_infeasibility(scenario),
        "wrong_way": rules.wrong_way(scenario, geom),
    }
    reacts = scenario.agent_valid[:, :, scenario.t_now] if reacts_to_regions else None
    checked = scenario.region_valid
    for name, v in region_rules.check_regions(scenario, geom, regions, reacts=reacts).items():
        out[f"region_{name}"] = rules.RuleResult(v, checked)
    return out


@register("rule_violations")
def rule_violations(
    scenario: Scenario,
    t_first: int | None = None,
    regions: region_rules.RegionRules = region_rules.RegionRules(),
    reacts_to_regions: bool = False,
) -> dict[str, tuple]:
    """Violation flags and checked masks, name -> (violated, checked): [B, N] per agent for the
    agent rules, [B, R] per region slot for the region rules.

    ``t_first``: the step whose overlaps count as initial (default ``scenario.t_now``).
    ``regions``: the region rules' limits; ``reacts_to_regions``: the closed loop's traffic
    reacts to regions (the agents driving at t_now are not held to their logged futures).
    """
    out = {}
    for name, r in _results(scenario, t_first, regions, reacts_to_regions).items():
        checked = r.checked if r.checked.dim() == 2 else r.checked.any(-1)
        out[name] = (r.any, checked)
    return out


@register("rule_violation_rate")
def rule_violation_rate(
    scenario: Scenario,
    t_first: int | None = None,
    regions: region_rules.RegionRules = region_rules.RegionRules(),
    reacts_to_regions: bool = False,
) -> dict[str, RuleRate]:
    """name -> :class:`RuleRate` (agent and step counts; a region rule counts each valid region
    once as an "agent" and a "step"), plus ``any`` over agents and regions (module docstring).
    Arguments as :func:`rule_violations`."""
    out = {}
    any_v = any_c = None
    region_any_v = region_any_c = None
    for name, r in _results(scenario, t_first, regions, reacts_to_regions).items():
        v_steps = r.violated & r.checked
        agent_c = r.checked if r.checked.dim() == 2 else r.checked.any(-1)
        agent_v = v_steps if v_steps.dim() == 2 else v_steps.any(-1)
        out[name] = RuleRate(
            int(agent_v.sum()), int(agent_c.sum()), int(v_steps.sum()), int(r.checked.sum())
        )
        if name in REGION_RULES:
            region_any_v = agent_v if region_any_v is None else region_any_v | agent_v
            region_any_c = agent_c if region_any_c is None else region_any_c | agent_c
        else:
            any_v = agent_v if any_v is None else any_v | agent_v
            any_c = agent_c if any_c is None else any_c | agent_c
    out["any"] = RuleRate(
        int(any_v.sum()) + int(region_any_v.sum()),
        int(any_c.sum()) + int(region_any_c.sum()),
        0,
        0,
    )
    return out
