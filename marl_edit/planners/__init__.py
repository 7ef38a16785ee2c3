"""AV planners implementing the simulator's planner protocol (:mod:`marl_edit.sim.planner`)."""

from marl_edit.planners.idm import IDMPlanner
from marl_edit.planners.log_following import LogFollowingPlanner
from marl_edit.sim.planner import ActionKind, Observation, Planner

__all__ = ["ActionKind", "IDMPlanner", "LogFollowingPlanner", "Observation", "Planner"]
