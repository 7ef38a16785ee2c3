"""The editing environment: its config, the scenario pool, the batched editing core and the one
driving core (:mod:`marl_edit.env.drive`) that the planner's views share.

from marl_edit.env import EditorCore, EditorVecEnv, EnvConfig
from marl_edit.planners import IDMPlanner
core = EditorCore(EnvConfig(pool="highway", num_envs=256), IDMPlanner())
obs = core.reset(seed=0)
out = core.step(action)          # action: edits.action.HybridAction with B rows
env = aec_env(EnvConfig(pool="highway"), IDMPlanner())   # PettingZoo AEC view, B = 1
env = EditorVecEnv(core=core)    # the rsl-rl view: flat actions, TensorDict observations
env = PlannerVecEnv(PlannerEnvConfig(EnvConfig(pool="highway")))  # the planner's rsl-rl view
d = decide(state, action, length, DriveRules())   # one decision of B drives (both views use it)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_WHERE = {
    "EditPlannerAEC": "aec",
    "PlannerPolicy": "aec",
    "aec_env": "aec",
    "EnvConfig": "config",
    "PoolKind": "config",
    "PoolSpec": "config",
    "RewardConfig": "config",
    "TERMS": "core",
    "EditorCore": "core",
    "StepResult": "core",
    "edit_seed": "core",
    "Decision": "drive",
    "DriveReward": "drive",
    "DriveRules": "drive",
    "DriveTraces": "drive",
    "decide": "drive",
    "PlannerEnvConfig": "planner_vec_env",
    "PlannerVecEnv": "planner_vec_env",
    "ScenarioBuffer": "planner_vec_env",
    "Pool": "pool",
    "load_pool": "pool",
    "OBS_GROUPS": "vec_env",
    "EditorVecEnv": "vec_env",
}
"""Each public name's submodule: imported on first use (PEP 562), so a job that needs the
editing core does not import the PettingZoo view (``aec``) or the planner's views."""


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_WHERE])


if TYPE_CHECKING:
    from marl_edit.env.aec import EditPlannerAEC, PlannerPolicy, aec_env
    from marl_edit.env.config import EnvConfig, PoolKind, PoolSpec, RewardConfig
    from marl_edit.env.core import TERMS, EditorCore, StepResult, edit_seed
    from marl_edit.env.drive import Decision, DriveReward, DriveRules, DriveTraces, decide
    from marl_edit.env.planner_vec_env import PlannerEnvConfig, PlannerVecEnv, ScenarioBuffer
    from marl_edit.env.pool import Pool, load_pool
    from marl_edit.env.vec_env import OBS_GROUPS, EditorVecEnv

__all__ = [
    "OBS_GROUPS",
    "TERMS",
    "Decision",
    "DriveReward",
    "DriveRules",
    "DriveTraces",
    "EditPlannerAEC",
    "EditorCore",
    "EditorVecEnv",
    "EnvConfig",
    "PlannerEnvConfig",
    "PlannerPolicy",
    "PlannerVecEnv",
    "Pool",
    "PoolKind",
    "PoolSpec",
    "RewardConfig",
    "ScenarioBuffer",
    "StepResult",
    "aec_env",
    "decide",
    "edit_seed",
    "load_pool",
]
