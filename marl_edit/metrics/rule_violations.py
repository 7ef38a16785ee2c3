"""Traffic-rule violation rate: the share of agents that break a rule at least once.

Rules (``marl_edit.sim.rules``): off-road (a box corner beyond the lane strips plus a tolerance),
overlap with another agent or an undrivable region at the first step, kinematic infeasibility
(named limits on acceleration, yaw rate, steering, speed) and driving against the lane direction.

    rate_r = #{agents violating r at some checked step} / #{agents with a checked step}
    rate_any = #{agents violating any rule} / #{agents with any checked step}
"""

from __future__ import annotations

import torch

from marl_edit.metrics.registry import register
from marl_edit.scenario import Scenario
from marl_edit.sim import lanes as L
from marl_edit.sim import rules

RULES = ("offroad", "initial_overlap", "infeasible", "wrong_way")


@register("rule_violations")
def rule_violations(scenario: Scenario, t_first: int | None = None) -> dict[str, torch.Tensor]:
    """Per-agent violation flags and checked masks, name -> (violated [B, N], checked [B, N]).

    ``t_first``: the step whose overlaps count as initial (default ``scenario.t_now``).
    """
    geom = L.LaneGeometry.from_scenario(scenario)
    results = {
        "offroad": rules.offroad(scenario, geom),
        "initial_overlap": rules.initial_overlap(scenario, t_first),
        "infeasible": rules.kinematic_infeasibility(scenario),
        "wrong_way": rules.wrong_way(scenario, geom),
    }
    out = {}
    for name, r in results.items():
        checked = r.checked if r.checked.dim() == 2 else r.checked.any(-1)
        out[name] = (r.any, checked)
    return out


@register("rule_violation_rate")
def rule_violation_rate(
    scenario: Scenario, t_first: int | None = None
) -> dict[str, tuple[float, int, int]]:
    """name -> (rate, violating agents, checked agents), plus ``any``."""
    flags = rule_violations(scenario, t_first)
    out = {}
    any_v = any_c = None
    for name, (v, c) in flags.items():
        n_c = int(c.sum())
        n_v = int((v & c).sum())
        out[name] = (n_v / n_c if n_c else float("nan"), n_v, n_c)
        any_v = (v & c) if any_v is None else any_v | (v & c)
        any_c = c if any_c is None else any_c | c
    n_c = int(any_c.sum())
    out["any"] = (int(any_v.sum()) / n_c if n_c else float("nan"), int(any_v.sum()), n_c)
    return out
