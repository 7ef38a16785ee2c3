"""Planners that misbehave on purpose, for the tests of the jobs and baselines that must survive
them."""

from __future__ import annotations

import math

from marl_edit.planners import IDMPlanner


class NaNPlanner:
    """The IDM planner with every action NaN (``CheckedPlanner`` flags each row invalid)."""

    def __init__(self):
        self.idm = IDMPlanner()
        self.action_kind = self.idm.action_kind

    def reset(self, *args, **kw):
        self.idm.reset(*args, **kw)

    def act(self, obs):
        return self.idm.act(obs) * math.nan
