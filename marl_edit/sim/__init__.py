"""Batched simulator: the bicycle model, controllers, IDM/MOBIL, collisions, rules, the planner
protocol, the steppable engine (``reset``/``reset_where``/``observe``/``step``) and ``rollout``."""

from marl_edit.sim.contact import Contact
from marl_edit.sim.engine import (
    SimConfig,
    SimState,
    StepInfo,
    contacts,
    observe,
    reset,
    reset_where,
    step,
)
from marl_edit.sim.planner import ActionKind, Observation, Planner
from marl_edit.sim.rollout import Rollout, rollout
from marl_edit.sim.traffic import TrafficMode

__all__ = [
    "ActionKind",
    "Contact",
    "TrafficMode",
    "contacts",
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
