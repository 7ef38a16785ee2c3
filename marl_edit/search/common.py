"""What every scenario-search method shares: the search contract, the adversarial objective, and
edits through the project's own operations so that every result is a replayable edit log.

The contract (:data:`Search`): a method gets B base scenarios with their lane geometry, a frozen
planner, the traffic mode, a budget of R planner rollouts *per base scenario* and a seed, and
returns a :class:`SearchResult`: one final scenario per base (its most adversarial find), the
edit log that turns the base into it (``marl_edit.edits.log.replay`` reproduces it bit for bit),
the planner's drive of it, and the rollouts it actually used (measured, never more than R).
Every candidate a method scores costs one closed-loop rollout of the planner
(:func:`drive`); a method may not look at the planner any other way (the STRIVE-style proxy is a
*differentiable copy* it optimises through, and its final check still costs a rollout).

Objective (:func:`closest_gap`): the smallest gap between the AV's box and another vehicle's box
over the drive, up to the AV's first collision: ``|c_av - c_i| - r_av - r_i`` with r the boxes'
bounding radii (a lower bound on the true box distance, 0 or less when they may touch), in m.
Lower is more adversarial; a method adds its own terms (a collision bonus, penalties).

Edits (:func:`perturb_agents`): the baselines move existing cars with the project's PerturbAgent
(:mod:`marl_edit.edits.perturb`: acceleration and steer offsets at 3 knots through the kinematic
bicycle, feasible by construction, checked on the road) so their finals pass the same sanity
checks as the editor's and replay from the log.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import torch

from marl_edit.config import ConfigError
from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.edits.apply import EditConfig, apply_edit
from marl_edit.edits.base import Op
from marl_edit.edits.log import EditLog, records_of
from marl_edit.errors import InputError
from marl_edit.geometry.boxes import bounding_radius
from marl_edit.geometry.lanes import LaneGeometry
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.planner import Planner
from marl_edit.sim.rollout import Rollout, rollout
from marl_edit.sim.traffic import TrafficMode

PERTURB_PARAMS = 6
"""PerturbAgent's parameters: accel offsets at 3 knots, then steer offsets at 3 knots."""


@dataclasses.dataclass(frozen=True)
class SearchResult:
    """What a search method returns for B base scenarios. Shapes [B] unless said."""

    final: Scenario
    """The most adversarial scenario found per base (the base itself if nothing was kept)."""
    logs: list[EditLog]
    """Per row, the edits from the base to ``final`` (``edits.log.replay`` gives ``final``)."""
    drive: Rollout
    """The planner's closed-loop drive of ``final`` (one of the rollouts counted)."""
    rollouts: torch.Tensor
    """Planner rollouts this row used (long), at most the budget."""
    objective: torch.Tensor
    """The method's objective of ``final`` (float64, lower = more adversarial)."""
    best_so_far: torch.Tensor
    """[B, R] bool: an at-fault collision found within the first r + 1 rollouts (the budget
    curve); columns past a row's ``rollouts`` repeat its last value."""


@dataclasses.dataclass(frozen=True)
class SearchProblem:
    """What every search method gets (the module docstring's contract)."""

    bases: Scenario
    """B base scenarios. Shape: [B, N, T, ...]."""
    geometry: LaneGeometry | None
    """Their lane segments (None: built from the scenarios by the edits)."""
    planner: Planner
    """The frozen planner under test."""
    budget: int
    """Planner rollouts per base scenario."""
    seed: int
    """Every random draw of the method."""
    traffic: TrafficMode
    """How the other agents drive in a rollout."""
    edits: EditConfig | None = None
    """The project EditConfig the method starts from (its logs replay with the method's own)."""
    base_ids: Sequence[str] | None = None
    """[B] the bases' names in the edit logs (None: the scenarios' ids, else row numbers)."""


Search = Callable[..., SearchResult]
"""``search(bases, geometry, planner, *, budget, seed, traffic, edits, base_ids) ->
SearchResult``; ``base_ids`` [B] names the bases in the edit logs."""


def check_budget(name: str, budget: int) -> None:
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise InputError(f"{name}: budget must be a whole number of rollouts >= 1, got {budget!r}")


def drive(scenario: Scenario, planner: Planner, traffic: TrafficMode) -> Rollout:
    """One closed-loop rollout of the planner per row (the unit every budget counts)."""
    return rollout(scenario, planner, traffic=traffic)


def vehicles_at_now(sc: Scenario) -> torch.Tensor:
    """[B, N] bool: vehicle slots other than the AV that are valid at t_now."""
    veh = sc.agent_type <= int(AgentType.MOTORCYCLE)
    ok = veh & sc.agent_valid[:, :, sc.t_now]
    ok[:, 0] = False
    return ok


def nearest_vehicles(sc: Scenario, k: int) -> torch.Tensor:
    """[B, k] long: the k vehicle slots nearest the AV at t_now (by centre distance, nearest
    first), -1 where a scene has fewer."""
    xy = sc.agent_xy[:, :, sc.t_now]
    d = (xy - xy[:, :1]).norm(dim=-1)
    d = torch.where(vehicles_at_now(sc), d, torch.full_like(d, float("inf")))
    k_eff = min(k, d.shape[1])
    dist, slot = d.topk(k_eff, dim=1, largest=False)
    slot = torch.where(torch.isfinite(dist), slot, torch.full_like(slot, -1))
    if k_eff < k:
        slot = torch.cat([slot, slot.new_full((slot.shape[0], k - k_eff), -1)], 1)
    return slot


def closest_gap(out: Rollout, sc: Scenario) -> torch.Tensor:
    """[B] float64: min over steps (up to the first collision) and other valid vehicles of
    ``|c_av - c_i| - r_av - r_i`` [m]; +inf where the AV never has a neighbour."""
    st, valid = out.agent_state.double(), out.agent_valid.clone()
    veh = sc.agent_type <= int(AgentType.MOTORCYCLE)
    valid &= veh[:, :, None]
    valid[:, 0] = False
    H1 = st.shape[2]
    steps = torch.arange(H1, device=st.device)
    # state k is after step k - 1; the first collision happened at step first_collision
    last = torch.where(out.first_collision >= 0, out.first_collision + 1, H1 - 1)
    valid &= (steps[None, :] <= last[:, None])[:, None, :]
    size = sc.agent_size.double()
    r = bounding_radius(size[..., 0], size[..., 1])  # [B, N]
    d = (st[..., :2] - st[:, :1, :, :2]).norm(dim=-1) - r[:, :1, None] - r[:, :, None]
    d = torch.where(valid, d, torch.full_like(d, float("inf")))
    return d.flatten(1).amin(1)


def perturb_edit_config(
    edits: EditConfig | None, max_steer_offset: float, max_accel_offset: float, where: str
) -> EditConfig:
    """``edits`` (None: ``EditConfig()``) with PerturbAgent's bounds replaced: the config a
    method perturbs with and its logs replay with. PERTURB must be enabled."""
    edits = EditConfig() if edits is None else edits
    if not isinstance(edits, EditConfig):
        raise ConfigError(f"{where}: edits must be an EditConfig or None, got {edits!r}")
    if Op.PERTURB not in edits.enabled:
        raise ConfigError(f"{where}: EditConfig.enabled must include PERTURB (it perturbs cars)")
    perturb = dataclasses.replace(
        edits.perturb, max_steer_offset=max_steer_offset, max_accel_offset=max_accel_offset
    )
    return dataclasses.replace(edits, perturb=perturb)


def perturb_agents(
    base: Scenario,
    geometry: LaneGeometry | None,
    slots: torch.Tensor,
    params: torch.Tensor,
    edits: EditConfig = EditConfig(),
) -> tuple[Scenario, list[list], torch.Tensor]:
    """Perturb agents ``slots`` [B, K] (-1: none) of ``base`` with PerturbAgent parameters
    ``params`` [B, K, 6] in [-1, 1], one edit after the other (agent j on the result of agent
    j - 1). Returns (scenarios, per-row EditRecord lists, accepted [B, K]). A rejected edit
    (a check failed, a slot -1) leaves its row as it was and is logged as rejected."""
    B, K = slots.shape
    if params.shape != (B, K, PERTURB_PARAMS):
        raise InputError(
            f"perturb_agents: params must be [{B}, {K}, {PERTURB_PARAMS}], got {tuple(params.shape)}"
        )
    if not torch.isfinite(params).all():
        raise InputError("perturb_agents: params hold NaN or inf")
    sc, records = base, [[] for _ in range(B)]
    accepted = torch.zeros(B, K, dtype=torch.bool, device=slots.device)
    meta = torch.full((B,), int(Op.PERTURB), dtype=torch.long, device=slots.device)
    seed = torch.zeros(B, dtype=torch.long, device=slots.device)  # PerturbAgent draws nothing
    for j in range(K):  # K edits (a few agents), each batched over all rows
        p = torch.zeros(B, NUM_PARAMS, dtype=torch.float32, device=slots.device)
        p[:, :PERTURB_PARAMS] = params[:, j].to(torch.float32).clamp(-1, 1)
        action = HybridAction(meta, slots[:, j], p)
        res = apply_edit(sc, action, edits, seed=seed, geometry=geometry)
        sc = res.scenario
        accepted[:, j] = res.accepted
        for b, rec in enumerate(records_of(action, seed, res)):
            records[b].append(rec)
    return sc, records, accepted


def best_so_far(hits: torch.Tensor) -> torch.Tensor:
    """[B, R] running OR of per-rollout at-fault hits [B, R] (bool)."""
    return hits.to(torch.long).cummax(dim=1).values.bool()


def worst_of_budget(fault: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """[B] long: per row, the try to keep of its R tries, the worst for the planner: the first
    at-fault collision, else the smallest gap (the first of equal ones).

    ``fault`` [B, R] bool: try r of row b had an at-fault collision; ``gap`` [B, R] float: its
    :func:`closest_gap` [m]. An inf gap (no neighbour: no contact information) ranks after every
    finite gap; a NaN gap (nothing measured) after inf, so it is never kept over a number, and
    a row of NaN only keeps try 0::

        pick_b = min {r : fault_br}                       if some try of row b is at fault
               = min argmin_r gap_br, NaN above +inf      else
    """
    if fault.dtype != torch.bool or fault.dim() != 2 or fault.shape[1] < 1:
        raise InputError(
            f"worst_of_budget: fault must be [B, R >= 1] bool, got {tuple(fault.shape)} "
            f"{fault.dtype}"
        )
    if gap.shape != fault.shape or not gap.is_floating_point():
        raise InputError(
            f"worst_of_budget: gap must be a float tensor shaped like fault "
            f"{tuple(fault.shape)}, got {tuple(gap.shape)} {gap.dtype}"
        )
    first_fault = fault.to(torch.long).argmax(1)  # argmax gives the first of equal maxima
    nan = gap.isnan()
    key = torch.where(nan, torch.full_like(gap, float("inf")), gap)
    least = (key == key.amin(1, keepdim=True)) & ~nan  # a NaN never ties a real inf
    smallest = torch.where(least.any(1), least.to(torch.long).argmax(1), 0)
    return torch.where(fault.any(1), first_fault, smallest)
