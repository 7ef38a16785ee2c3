"""Closed-loop rollout of an AV planner in a batch of scenarios: a loop over
:func:`~marl_edit.sim.engine.step` that records every step.

See :mod:`marl_edit.sim.engine` for the semantics (replayed or IDM/MOBIL traffic, exact SAT
collisions, drivable area, a collided AV stops). No Python loop runs over scenarios.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from marl_edit.scenario import Scenario
from marl_edit.sim import compiled, engine, idm
from marl_edit.sim import controllers as C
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
    action_clipped: torch.Tensor | None = None
    """The AV's continuous action at step k was outside the vehicle bounds (accel +-6 m/s^2,
    steer +-pi/3 rad) and was clipped (``engine.StepInfo.clipped``; never after its first
    collision).
    None at construction = all False. Shape: [B, H] (bool)."""

    def __post_init__(self):
        if self.invalid is None:
            invalid = torch.zeros_like(self.first_collision, dtype=torch.bool)
            object.__setattr__(self, "invalid", invalid)
        if self.action_clipped is None:
            clipped = torch.zeros_like(self.collision, dtype=torch.bool)
            object.__setattr__(self, "action_clipped", clipped)

    @property
    def collided(self) -> torch.Tensor:
        """Shape: [B]."""
        return self.first_collision >= 0

    @property
    def clipped_actions(self) -> torch.Tensor:
        """Steps of each drive whose action was clipped. Shape: [B] (long)."""
        return self.action_clipped.sum(-1)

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
    compile: str | bool | None = None,
) -> Rollout:
    """Drive ``planner`` for ``horizon`` steps (default: to the end of the logged window).

    ``traffic``: how the other agents move (:class:`~marl_edit.sim.traffic.TrafficMode`);
    ``reactive``: True, or a Bool[B, N] mask, makes those non-AV agents IDM/MOBIL drivers.

    The loop runs under ``torch.inference_mode()`` (about 15 % faster on CPU than plain eager);
    the planner is called inside it, so a planner that must backpropagate does so elsewhere.
    The returned tensors are ordinary tensors (cloned out of inference mode).

    ``compile``: run the steps compiled (``"on"`` / ``"off"`` / ``"auto"``, a bool; None =
    ``"auto"``: see :func:`marl_edit.sim.compiled.resolve`): the whole closed loop as one graph
    for a compilable planner (the IDM planner), ``engine.step`` alone for any other.
    """
    config = engine.SimConfig(
        planner.action_kind, obs_config, idm_params, target_speeds, compile=compiled.mode(compile)
    )
    with torch.inference_mode():
        out = _rollout(scenario, planner, horizon, traffic, reactive, config)
    return Rollout(**{f.name: getattr(out, f.name).clone() for f in dataclasses.fields(out)})


def _rollout(scenario, planner, horizon, traffic, reactive, config) -> Rollout:
    use = compiled.resolve(config.compile, scenario.agent_xy.device)
    rows = scenario.batch_size
    if use and isinstance(planner, compiled.CompilablePlanner):
        scenario, rows = compiled.pad_for_graph(scenario)
        if isinstance(reactive, torch.Tensor) and reactive.shape[0] < scenario.batch_size:
            reactive = reactive[[i % rows for i in range(scenario.batch_size)]]
    state = engine.reset(scenario, config, traffic=traffic, reactive=reactive, horizon=horizon)
    aligned = state.common_step
    if use:
        state = compiled.prepare(state)
    planner.reset(state.scenario, state.geometry)
    advance = compiled.stepper(planner, use, state.agent_state.device, aligned)
    agents, valid, steps = [state.agent_state], [state.agent_valid], []
    for _ in range(state.horizon):
        state, info = advance(state)
        agents.append(state.agent_state)
        valid.append(state.agent_valid)
        steps.append(info)
    invalid = planner_invalid(planner, state.first_collision)[:rows]
    return stack_rollout(agents, valid, steps, state, rows=slice(0, rows), invalid=invalid)


def stack_rollout(
    agent_state: Sequence[torch.Tensor],
    agent_valid: Sequence[torch.Tensor],
    steps: Sequence[engine.StepInfo],
    end: engine.SimState,
    *,
    rows: slice = slice(None),
    contacts: tuple[torch.Tensor, torch.Tensor] | None = None,
    invalid: torch.Tensor | None = None,
) -> Rollout:
    """The :class:`Rollout` of a drive from its per-step records (what :func:`rollout` returns,
    for any drive that is stepped by hand).

    ``agent_state`` / ``agent_valid``: the H + 1 states from the start, [B, N, 4] / [B, N] each;
    ``steps``: the H :class:`~marl_edit.sim.engine.StepInfo` of its ``engine.step`` calls (H may
    be 0: empty [B, 0, ...] step fields); ``end``: the engine state after the last step (first
    collision, party hit). ``rows``: the batch rows to keep (e.g. ``slice(b, b + 1)``: one
    drive of a batch); ``contacts``: ``engine.contacts(end)`` where already computed (full
    batch); ``invalid``: the planner's failure flags of the kept rows (None: all False).
    """
    contact, at_fault = contacts if contacts is not None else engine.contacts(end)
    states = torch.stack([s[rows] for s in agent_state], 2)
    b = states.shape[0]

    def seq(name: str, empty: torch.Tensor) -> torch.Tensor:
        return torch.stack([getattr(i, name)[rows] for i in steps], 1) if steps else empty

    flags = torch.zeros(b, 0, dtype=torch.bool)
    return Rollout(
        ego=states[:, 0],
        ego_action=seq("action", torch.zeros(b, 0, 2)),
        agent_state=states,
        agent_valid=torch.stack([v[rows] for v in agent_valid], 2),
        collision=seq("collision", flags),
        offroad=seq("offroad", flags),
        off_map=seq("off_map", flags),
        action_clipped=seq("clipped", flags),
        first_collision=end.first_collision[rows],
        collided_with=end.collided_with[rows],
        contact=contact[rows],
        at_fault=at_fault[rows],
        invalid=invalid,
    )


def planner_invalid(planner: Planner, like: torch.Tensor) -> torch.Tensor:
    """The planner's per-row failure flags after a drive: its ``invalid`` attribute where it
    keeps one (a Bool[B] tensor, as :class:`~marl_edit.planners.plugin.CheckedPlanner` does),
    else all False. ``like``: a [B] tensor giving the batch size and device. Shape: [B]."""
    flags = getattr(planner, "invalid", None)
    if isinstance(flags, torch.Tensor) and flags.shape == like.shape:
        return flags.to(device=like.device, dtype=torch.bool).clone()
    return torch.zeros_like(like, dtype=torch.bool)
