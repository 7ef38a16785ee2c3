"""Anchor trajectories of the AV: the M futures the risk model checks for safety.

Two families, as in the paper:

- **Grid anchors** (:mod:`marl_edit.risk.grid`): lane keep / change left / change right crossed
  with constant-acceleration speed profiles (brake, hold, accelerate by default: 3 x 3 = 9),
  rolled out with the kinematic bicycle along each scenario's lanes.
- **Clustered anchors** (:mod:`marl_edit.risk.kmeans` fits k-means prototypes of real AV futures
  in the AV's frame at ``t_now``; :mod:`marl_edit.risk.prototypes` stores them and places them
  back into each scenario's world frame).

This module holds what both share: the :class:`Anchors` batch and the AV's start state.

Frame: the project's (highway-env's), y to the driver's right, yaw from +x towards +y. The AV's
frame at ``t_now`` has x along the AV's heading and y to its right, obtained from the world frame
by the same rotation convention (p_ego = R(-yaw) (p - p_av)).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from marl_edit.errors import InputError
from marl_edit.scenario import Scenario

__all__ = ["Anchors", "av_start"]


@dataclasses.dataclass(frozen=True)
class Anchors:
    """M anchor trajectories of the AV in each of B scenarios. H = horizon steps."""

    state: torch.Tensor
    """AV states (x, y, yaw, speed) [m, m, rad, m/s]; step 0 = the AV at t_now.
    Shape: [B, M, H + 1, 4]."""
    exists: torch.Tensor
    """False for anchors that are not defined in that scenario (a lane change towards a missing
    neighbour lane). Shape: [B, M]."""
    names: tuple[str, ...]
    """Label of each anchor. Length M."""
    dt: float
    """Time step [s]."""
    target_lane: torch.Tensor | None = None
    """Lane followed at t_now (grid anchors): an index < L, or a virtual lane (>= L, see
    :func:`virtual_lane_scenario`); None for clustered anchors. Shape: [B, M]."""

    @property
    def valid(self) -> torch.Tensor:
        """Alias of :attr:`exists`. Shape: [B, M]."""
        return self.exists

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    @property
    def num_anchors(self) -> int:
        return self.state.shape[1]

    @property
    def horizon(self) -> int:
        return self.state.shape[2] - 1

    def boxes(self, size: torch.Tensor) -> torch.Tensor:
        """Oriented boxes (x, y, yaw, length, width) of the AV of size ``size`` [B, 2] [m].

        Shape: [B, M, H + 1, 5].
        """
        b, m, h1, _ = self.state.shape
        size = size.to(self.state)[:, None, None, :].expand(b, m, h1, 2)
        return torch.cat([self.state[..., :3], size], -1)

    def index(self, idx: Sequence[int] | torch.Tensor) -> Anchors:
        """Select scenarios along the batch axis."""
        sel = torch.as_tensor(idx, dtype=torch.long, device=self.state.device).reshape(-1)
        tl = None if self.target_lane is None else self.target_lane.index_select(0, sel)
        return dataclasses.replace(
            self,
            state=self.state.index_select(0, sel),
            exists=self.exists.index_select(0, sel),
            target_lane=tl,
        )


def av_start(sc: Scenario, caller: str) -> torch.Tensor:
    """The AV's state (x, y, yaw, speed) at t_now; every scenario's AV must be valid there. [B, 4]."""
    ok = sc.agent_valid[:, 0, sc.t_now]
    if not bool(ok.all()):
        bad = int((~ok).nonzero()[0, 0])
        raise InputError(
            f"{caller}: the AV (agent 0) is not valid at t_now={sc.t_now} in scenario {bad}"
        )
    return sc.state_at(sc.t_now)[:, 0]
