"""AV planners: the protocol and the built-in planners."""

from marl_edit.planners.base import ActionKind, Observation, Planner
from marl_edit.planners.idm import IDMPlanner

__all__ = ["ActionKind", "IDMPlanner", "Observation", "Planner"]
