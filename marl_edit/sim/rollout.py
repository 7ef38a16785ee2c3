"""Closed-loop rollout of an AV planner in a batch of scenarios: a loop over
:func:`~marl_edit.sim.engine.step` that records every step.

See :mod:`marl_edit.sim.engine` for the semantics (replayed or IDM/MOBIL traffic, exact SAT
collisions, drivable area, a collided AV stops). No Python loop runs over scenarios.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import engine, idm
from marl_edit.sim.observation import KinematicsConfig
from marl_edit.sim.planner import Planner
from marl_edit.sim.traffic import TrafficMode


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Result of :func:`rollout`. H = horizon steps."""

    ego: torch.Tensor
    """AV states (x, y, yaw, speed), step 0 = t_now. Shape: [B, H + 1, 4]."""
    ego_action: torch.Tensor
    """Applied (accel, steer) per step. Shape: [B, H, 2]."""
    agent_state: torch.Tensor
    """All agents' states as simulated (AV at 0). Shape: [B, N, H + 1, 4]."""
    agent_valid: torch.Tensor
    """Shape: [B, N, H + 1]."""
    collision: torch.Tensor
    """AV overlaps an agent or region after step k (k = 0..H-1). Shape: [B, H]."""
    offroad: torch.Tensor
    """An AV box corner is outside the drivable area after step k. Shape: [B, H]."""
    off_map: torch.Tensor
    """The AV is outside the drivable area beyond an open end of the map after step k (the map
    stops, the road does not; not counted in ``offroad``). Shape: [B, H]."""
    first_collision: torch.Tensor
    """First step index with a collision, -1 if none. Shape: [B]."""
    collided_with: torch.Tensor
    """Agent index hit first (>= 1), or -(1 + r) for region r, 0 if none. Shape: [B]."""
    contact: torch.Tensor
    """The AV's side touched first (:class:`~marl_edit.sim.contact.Contact`). Shape: [B] (long)."""
    at_fault: torch.Tensor
    """The AV is at fault for its first collision (:mod:`marl_edit.sim.contact`). Shape: [B]."""
    invalid: torch.Tensor | None = None
    """The planner failed on this row at some step (a plug-in's exception, wrong shape or
    non-finite action: :class:`~marl_edit.planners.plugin.CheckedPlanner`, which drove on with
    a hard brake). Counted apart from collisions. Always False for a planner without such flags
    (the built-in ones). None at construction = all False. Shape: [B] (bool)."""

    def __post_init__(self):
        if self.invalid is None:
            invalid = torch.zeros_like(self.first_collision, dtype=torch.bool)
            object.__setattr__(self, "invalid", invalid)

    @property
    def collided(self) -> torch.Tensor:
        """Shape: [B]."""
        return self.first_collision >= 0

    @property
    def collided_at_fault(self) -> torch.Tensor:
        """Collided, and at fault. Shape: [B]."""
        return self.collided & self.at_fault

    @property
    def left_map(self) -> torch.Tensor:
        """The AV drove past an open end of the map at some step. Shape: [B]."""
        return self.off_map.any(-1)

    @property
    def went_offroad(self) -> torch.Tensor:
        """Shape: [B]."""
        return self.offroad.any(-1)


def rollout(
    scenario: Scenario,
    planner: Planner,
    horizon: int | None = None,
    *,
    traffic: TrafficMode | str = TrafficMode.REPLAY,
    reactive: bool | torch.Tensor = False,
    obs_config: KinematicsConfig = KinematicsConfig(),
    idm_params: idm.IDMParams = idm.IDMParams(),
    target_speeds: tuple[float, ...] = C.DEFAULT_TARGET_SPEEDS,
) -> Rollout:
    """Drive ``planner`` for ``horizon`` steps (default: to the end of the logged window).

    ``traffic``: how the other agents move (:class:`~marl_edit.sim.traffic.TrafficMode`);
    ``reactive``: True, or a Bool[B, N] mask, makes those non-AV agents IDM/MOBIL drivers.

    The loop runs under ``torch.inference_mode()`` (about 15 % faster on CPU than plain eager);
    the planner is called inside it, so a planner that must backpropagate does so elsewhere.
    The returned tensors are ordinary tensors (cloned out of inference mode).
    """
    config = engine.SimConfig(planner.action_kind, obs_config, idm_params, target_speeds)
    with torch.inference_mode():
        out = _rollout(scenario, planner, horizon, traffic, reactive, config)
    return Rollout(**{f.name: getattr(out, f.name).clone() for f in dataclasses.fields(out)})


def _rollout(scenario, planner, horizon, traffic, reactive, config) -> Rollout:
    state = engine.reset(scenario, config, traffic=traffic, reactive=reactive, horizon=horizon)
    planner.reset(state.scenario, state.geometry)
    ego, agents, valid = [state.agent_state[:, 0]], [state.agent_state], [state.agent_valid]
    actions, collisions, offroads, off_maps = [], [], [], []
    for _ in range(state.horizon):
        state, info = engine.step(state, planner.act(engine.observe(state)))
        ego.append(state.agent_state[:, 0])
        agents.append(state.agent_state)
        valid.append(state.agent_valid)
        actions.append(info.action)
        collisions.append(info.collision)
        offroads.append(info.offroad)
        off_maps.append(info.off_map)
    contact, at_fault = engine.contacts(state)
    return Rollout(
        ego=torch.stack(ego, 1),
        ego_action=torch.stack(actions, 1),
        agent_state=torch.stack(agents, 2),
        agent_valid=torch.stack(valid, 2),
        collision=torch.stack(collisions, 1),
        offroad=torch.stack(offroads, 1),
        off_map=torch.stack(off_maps, 1),
        first_collision=state.first_collision,
        collided_with=state.collided_with,
        contact=contact,
        at_fault=at_fault,
        invalid=planner_invalid(planner, state.first_collision),
    )


def planner_invalid(planner: Planner, like: torch.Tensor) -> torch.Tensor:
    """The planner's per-row failure flags after a drive: its ``invalid`` attribute where it
    keeps one (a Bool[B] tensor, as :class:`~marl_edit.planners.plugin.CheckedPlanner` does),
    else all False. ``like``: a [B] tensor giving the batch size and device. Shape: [B]."""
    flags = getattr(planner, "invalid", None)
    if isinstance(flags, torch.Tensor) and flags.shape == like.shape:
        return flags.to(device=like.device, dtype=torch.bool).clone()
    return torch.zeros_like(like, dtype=torch.bool)
