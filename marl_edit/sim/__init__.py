"""Batched simulator: the bicycle model, controllers, IDM/MOBIL, collisions, rules, the planner
protocol, the steppable engine (``reset``/``reset_where``/``observe``/``step``) and ``rollout``."""

from marl_edit.sim.engine import SimConfig, SimState, StepInfo, observe, reset, reset_where, step
from marl_edit.sim.planner import ActionKind, Observation, Planner
from marl_edit.sim.rollout import Rollout, rollout

__all__ = [
    "ActionKind",
    "Observation",
    "Planner",
    "Rollout",
    "SimConfig",
    "SimState",
    "StepInfo",
    "observe",
    "reset",
    "reset_where",
    "rollout",
    "step",
]
