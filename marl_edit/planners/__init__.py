"""AV planners implementing the simulator's planner protocol (:mod:`marl_edit.sim.planner`).

``load(spec)`` (:mod:`marl_edit.planners.loader`) gives a planner for a spec string: ``idm``,
``log``, ``package.module:ClassName`` or ``path/to/file.py:ClassName`` (a plug-in,
:mod:`marl_edit.planners.plugin`: its failures make invalid drives, a call past its time limit
raises :class:`PlannerTimeoutError`).
"""

from marl_edit.planners.containment import DEFAULT_TIME_LIMIT_S, PlannerTimeoutError
from marl_edit.planners.idm import IDMPlanner
from marl_edit.planners.loader import SPEC_HELP, PlannerSpecError, load, resolve
from marl_edit.planners.log_following import LogFollowingPlanner
from marl_edit.planners.plugin import CheckedPlanner
from marl_edit.sim.planner import ActionKind, Observation, Planner

__all__ = [
    "DEFAULT_TIME_LIMIT_S",
    "SPEC_HELP",
    "ActionKind",
    "CheckedPlanner",
    "IDMPlanner",
    "LogFollowingPlanner",
    "Observation",
    "Planner",
    "PlannerSpecError",
    "PlannerTimeoutError",
    "load",
    "resolve",
]
