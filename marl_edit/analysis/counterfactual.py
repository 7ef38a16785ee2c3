"""Counterfactual drives of a failure: does it still fail without the party hit, with a planner
that brakes harder, with its lane changes forbidden?

- ``without_party``: the party hit removed from the scene (its agent slot or region made
  invalid), the same planner: a failure that needs that party loses it;
- ``harder_braking``: the planner's braking scaled by :data:`BRAKE_FACTOR` (a continuous
  action's negative acceleration, then clipped to the vehicle's bound as every action is):
  a failure that stronger braking avoids;
- ``lane_keeping``: the planner's steering replaced by highway-env's lateral controller on the
  AV's current lane (continuous actions), or its lane-change meta-actions by IDLE: a failure
  that the AV's own lane change causes.

Each is one drive of the final scene (:func:`~marl_edit.analysis.failures.analyze_batch` drives
every failure's at once); a wrapper that does not apply (harder braking with meta-actions) gives
None. "Still fails" is a collision with the same fault as the original.
"""

from __future__ import annotations

import torch

from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim.planner import ActionKind

BRAKE_FACTOR = 2.0
"""How much harder the braking of ``harder_braking`` is."""


class _Wrapped:
    def __init__(self, planner):
        self.inner = planner
        self.action_kind = planner.action_kind

    def reset(self, *args, **kw):
        return self.inner.reset(*args, **kw)

    def __getattr__(self, name):  # invalid flags, time limits: the wrapped planner's
        if name == "inner":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)


class HarderBraking(_Wrapped):
    """``planner`` with its braking (negative accelerations) scaled by ``factor``."""

    def __init__(self, planner, factor: float = BRAKE_FACTOR):
        super().__init__(planner)
        self.factor = factor

    def act(self, obs):
        a = self.inner.act(obs)
        acc = torch.where(a[:, 0] < 0, a[:, 0] * self.factor, a[:, 0])
        return torch.stack([acc, a[:, 1]], -1)


class LaneKeeping(_Wrapped):
    """``planner`` kept in its lane: its steering replaced by the lane controller on the AV's
    current lane, or its lane-change meta-actions by IDLE."""

    def act(self, obs):
        a = self.inner.act(obs)
        if self.action_kind is ActionKind.META:
            change = (a == int(C.MetaAction.LANE_LEFT)) | (a == int(C.MetaAction.LANE_RIGHT))
            return torch.where(change, torch.full_like(a, int(C.MetaAction.IDLE)), a)
        steer = C.steering_control(obs.geometry, obs.ego_lane[:, None], obs.ego[:, None])[:, 0]
        return torch.stack([a[:, 0], steer.to(a.dtype)], -1)


def without_party(scene: Scenario, party: int, region: bool) -> Scenario:
    """``scene`` (B = 1) with agent ``party`` or region ``party`` removed (made invalid)."""
    if region:
        valid = scene.region_valid.clone()
        valid[0, party] = False
        return scene.replace(region_valid=valid)
    valid = scene.agent_valid.clone()
    valid[0, party] = False
    return scene.replace(agent_valid=valid)
