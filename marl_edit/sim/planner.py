"""The planner protocol: what the simulator hands a planner each step and what it gets back.

The simulator owns this contract (as rsl-rl's ``VecEnv`` owns its own), so :mod:`marl_edit.sim`
imports nothing above it; planners implement it in :mod:`marl_edit.planners` or in user code.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import torch

from marl_edit.geometry.lanes import LaneCoords, LaneGeometry, project_points
from marl_edit.scenario import Scenario


class ActionKind(enum.Enum):
    """What ``Planner.act`` returns."""

    CONTINUOUS = "continuous"
    """Tensor[B, 2] float: (acceleration [m/s^2], steering angle [rad])."""
    META = "meta"
    """Tensor[B] long: highway-env meta-action indices (see ``sim.controllers.MetaAction``)."""


@dataclasses.dataclass(frozen=True)
class Observation:
    """One step of input to a planner, batched over B scenarios."""

    ego: torch.Tensor
    """AV state (x, y, yaw, speed). Shape: [B, 4]."""
    agent_state: torch.Tensor
    """All agents' current state, AV at index 0. Shape: [B, N, 4]."""
    agent_valid: torch.Tensor
    """Shape: [B, N]."""
    ego_lane: torch.Tensor
    """Index of the lane the AV is on. Shape: [B]."""
    step: torch.Tensor
    """Steps since each scenario was (re)set, 0 at its first step. Shape: [B] (long)."""
    scenario: Scenario
    """The scenarios being driven (static context, sizes, logged history)."""
    geometry: LaneGeometry
    """Precomputed lane segments of ``scenario``."""
    kinematics_fn: Callable[[], torch.Tensor] = dataclasses.field(
        repr=False, compare=False, default=None
    )
    """Computes :attr:`kinematics` on first use (planners that never read it pay nothing)."""
    common_step: int | None = None
    """``step`` as a Python int when every scenario shares it (no partial reset so far), else
    None: lets a planner make a periodic decision without reading the tensor back."""
    lane_coords: LaneCoords | None = None
    """Every agent's coordinates on every lane, then every region centre's (s, lat each
    [B, L, N + R] [m]): the step's one projection, which the built-in planners read instead of
    projecting again (:func:`~marl_edit.geometry.lanes.project_points`). None where the
    observation was built by hand: :meth:`coords` computes it then."""
    decides: bool | None = None
    """:attr:`SimState.decides <marl_edit.sim.engine.SimState.decides>` (the compiled path's
    host hint that some scenario may take a periodic decision this step), None: unknown."""

    def coords(self) -> LaneCoords:
        """:attr:`lane_coords`, computed from ``agent_state`` and the regions where not given."""
        if self.lane_coords is not None:
            return self.lane_coords
        xy = torch.cat([self.agent_state[..., :2], self.scenario.region_box[..., :2]], 1)
        return project_points(self.geometry, xy.to(self.agent_state.dtype))

    def steps_where(self, period: int) -> tuple[torch.Tensor | None, bool]:
        """Which scenarios are at a multiple of ``period`` steps: (mask [B] or None, any).

        With a common step the answer needs no host sync: (None, True) when it is such a step
        (every scenario is), (None, False) when not. Otherwise the mask and ``bool(mask.any())``.
        """
        if self.common_step is not None:
            return None, self.common_step % period == 0
        mask = self.step % period == 0
        return mask, bool(mask.any())

    @functools.cached_property
    def kinematics(self) -> torch.Tensor:
        """highway-env ``Kinematics`` observation of the AV. Shape: [B, V, F]."""
        if self.kinematics_fn is None:
            raise ValueError("Observation.kinematics: no kinematics_fn was given")
        return self.kinematics_fn()


@runtime_checkable
class Planner(Protocol):
    """An AV planner, batched over B scenarios.

    ``reset(scenario, geometry, mask)`` is called when scenarios start: for the whole batch with
    ``mask=None``, or for the rows where ``mask [B]`` is True after ``sim.reset_where`` replaced
    them (``scenario`` then holds the new rows; a planner must reset exactly those rows of any
    state it keeps and leave the others untouched). ``act`` is then called once per 0.1 s step.

    A planner may also keep ``invalid``, a Bool[B] tensor of the rows on which it failed since
    its last reset (:class:`marl_edit.planners.plugin.CheckedPlanner` does, for user plug-ins):
    :func:`~marl_edit.sim.rollout.rollout` reports it as ``Rollout.invalid``.
    """

    action_kind: ActionKind

    def reset(
        self, scenario: Scenario, geometry: LaneGeometry, mask: torch.Tensor | None = None
    ) -> None: ...

    def act(self, obs: Observation) -> torch.Tensor: ...
