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


class ConstantActionPlanner:
    """The same continuous action at every step: ``action`` (accel [m/s^2], steer [rad]) for
    every row, or one pair per row ([B, 2]); finite however large (``1e30``: the engine must
    clip it to highway-env's ranges and count it)."""

    def __init__(self, action):
        import torch

        self.action = torch.as_tensor(action, dtype=torch.float64)
        self.action_kind = IDMPlanner.action_kind

    def reset(self, *args, **kw):
        pass

    def act(self, obs):
        B = obs.ego.shape[0]
        return self.action.to(obs.ego.dtype).expand(B, 2).clone()


class ScriptedPlanner:
    """A fixed sequence of continuous actions: ``actions`` [H, 2] (accel [m/s^2], steer [rad]),
    the action of step k at ``obs.step == k`` (the last one after the script), for every row:
    a hand-built scene's AV that drives a known path (a lane change, a swerve)."""

    def __init__(self, actions):
        import torch

        self.actions = torch.as_tensor(actions, dtype=torch.float64).reshape(-1, 2)
        self.action_kind = IDMPlanner.action_kind

    def reset(self, *args, **kw):
        pass

    def act(self, obs):
        k = obs.step.clamp(max=self.actions.shape[0] - 1).to(self.actions.device)
        return self.actions[k].to(device=obs.ego.device, dtype=obs.ego.dtype)
