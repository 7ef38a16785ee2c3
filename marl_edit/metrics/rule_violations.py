"""Traffic-rule violation rate: the share of agents that break a rule at least once.

Rules (``marl_edit.sim.rules``): off-road (a box corner beyond the lane strips plus a tolerance),
overlap with another agent or an undrivable region at the first step, kinematic infeasibility
(named limits on acceleration, yaw rate, steering, speed) and driving against the lane direction.

    rate_r = #{agents violating r at some checked step} / #{agents with a checked step}
    rate_any = #{agents violating any rule} / #{agents with any checked step}
"""

from __future__ import annotations

import dataclasses

from marl_edit.geometry import lanes as L
from marl_edit.metrics.registry import register
from marl_edit.scenario import Scenario
from marl_edit.sim import rules

RULES = ("offroad", "initial_overlap", "infeasible", "wrong_way")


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


def _results(scenario: Scenario, t_first: int | None) -> dict[str, rules.RuleResult]:
    geom = L.LaneGeometry.from_scenario(scenario)
    return {
        "offroad": rules.offroad(scenario, geom),
        "initial_overlap": rules.initial_overlap(scenario, t_first),
        "infeasible": rules.kinematic_infeasibility(scenario),
        "wrong_way": rules.wrong_way(scenario, geom),
    }


@register("rule_violations")
def rule_violations(scenario: Scenario, t_first: int | None = None) -> dict[str, tuple]:
    """Per-agent violation flags and checked masks, name -> (violated [B, N], checked [B, N]).

    ``t_first``: the step whose overlaps count as initial (default ``scenario.t_now``).
    """
    out = {}
    for name, r in _results(scenario, t_first).items():
        checked = r.checked if r.checked.dim() == 2 else r.checked.any(-1)
        out[name] = (r.any, checked)
    return out


@register("rule_violation_rate")
def rule_violation_rate(scenario: Scenario, t_first: int | None = None) -> dict[str, RuleRate]:
    """name -> :class:`RuleRate` (agent and step counts), plus ``any`` (agents only)."""
    out = {}
    any_v = any_c = None
    for name, r in _results(scenario, t_first).items():
        v_steps = r.violated & r.checked
        agent_c = r.checked if r.checked.dim() == 2 else r.checked.any(-1)
        agent_v = v_steps if v_steps.dim() == 2 else v_steps.any(-1)
        out[name] = RuleRate(
            int(agent_v.sum()), int(agent_c.sum()), int(v_steps.sum()), int(r.checked.sum())
        )
        any_v = agent_v if any_v is None else any_v | agent_v
        any_c = agent_c if any_c is None else any_c | agent_c
    out["any"] = RuleRate(int(any_v.sum()), int(any_c.sum()), 0, 0)
    return out
