"""What every edit operation shares: the reason codes, the result type, slot masks, row merging.

An operation takes a batch of scenarios (fixed padding: N agent slots, R region slots) and one
decoded action per scenario, and returns an :class:`EditResult`: the edited scenarios, which
rows were accepted and why not. A rejected row is the input row unchanged, bit for bit
(:func:`merge_rows`); an operation never raises on a bad action (NaN, inf, an empty slot, the
AV): it rejects that row with its :class:`Reason`.
"""

from __future__ import annotations

import dataclasses
import enum

import torch

from marl_edit.scenario import Scenario
from marl_edit.scenario.scenario import FIELDS

AV = 0
"""The AV's agent slot; it is never edited."""


class Op(enum.IntEnum):
    """The editor's meta-actions, in the order of the hybrid action's discrete head."""

    PERTURB = 0
    ADD = 1
    RECONFIGURE = 2
    UNDRIVABLE = 3
    TERMINATE = 4


class Reason(enum.IntEnum):
    """Why an edit of one scenario was accepted or rejected (``EditResult.reason``)."""

    OK = 0
    DISABLED = 1
    """The operation is switched off in the config (or masked out)."""
    BAD_NUMBER = 2
    """A parameter is NaN, +-inf or outside [-1, 1] by more than rounding."""
    BAD_INDEX = 3
    """The agent pointer is not a slot index (negative, >= N)."""
    AV_SELECTED = 4
    """The pointer names the AV (slot 0), which is never edited."""
    EMPTY_SLOT = 5
    """The pointer names an empty agent slot."""
    NO_FREE_SLOT = 6
    """AddAgent / Undrivable: every agent / region slot is taken."""
    NO_LANE = 7
    """The requested lane (relative to the AV's) does not exist."""
    START_OVERLAP = 8
    """The new box overlaps another agent, the AV or a region at t_now."""
    OFF_ROAD = 9
    """The new box is off the drivable area at t_now."""
    KINEMATIC_LIMIT = 10
    """The resulting trajectory breaks a kinematic limit of ``sim.rules``."""
    NOT_VEHICLE = 11
    """The selected agent is not a vehicle (a pedestrian, a static object)."""
    TERMINATED = 12
    """The episode already ended; nothing is edited."""
    IN_STOPPING_DISTANCE = 13
    """Undrivable: the box lies in the AV's path nearer than it can stop (braking at
    ``UndrivableConfig.av_brake`` from its speed at t_now): a crash nobody could avoid."""
    NO_SAFE_ANCHOR = 14
    """The edited scenario leaves the AV no safe anchor where it had one (the environment's
    ``EnvConfig.keep_solvable`` rule, checked after the edit with the risk model): every
    scenario the editor makes keeps a known escape, so every failure it finds was avoidable."""
    REGION_OVERLAP = 15
    """Undrivable: the box overlaps another undrivable region."""
    DRIVEN_THROUGH = 16
    """Undrivable: another agent's logged box passes through the box (its history; its future
    unless the closed loop's traffic reacts to regions): nobody drives through a parked car."""
    MISALIGNED = 17
    """Undrivable: the box is turned from the lane it stands on by more than
    ``UndrivableConfig.max_heading_error`` (parked cars and construction boxes follow the road)."""
    BETWEEN_LANES = 18
    """Undrivable: the box is neither centred in a lane nor on the shoulder beyond an outermost
    lane (it straddles the line between two lanes, or stands off the map)."""
    TOO_MANY_REGIONS = 19
    """Undrivable: the scene holds ``UndrivableConfig.max_regions_per_scene`` regions already."""


@dataclasses.dataclass(frozen=True)
class EditResult:
    """Outcome of one batched edit. Shapes: [B]."""

    scenario: Scenario
    """Edited scenarios; a rejected row equals its input row exactly."""
    accepted: torch.Tensor
    """bool [B]."""
    reason: torch.Tensor
    """long [B] :class:`Reason` codes (OK where accepted)."""
    agent: torch.Tensor
    """long [B]: the agent slot edited or filled, -1 where none (Undrivable, Terminate, rejected)."""


def to_range(p: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Linear map of p in [-1, 1] onto [lo, hi]: x = lo + (p + 1) / 2 (hi - lo)."""
    return lo + (p + 1) * (0.5 * (hi - lo))


def knot_weights(steps: int, knots: int, dtype, device) -> torch.Tensor:
    """Linear-interpolation weights of ``knots`` evenly spaced knots at ``steps`` control steps:
    w[k, j] = max(0, 1 - |u_k (K - 1) - j|), u_k = k / (F - 1) (u = 0 if F = 1). [F, K]."""
    u = torch.arange(steps, dtype=dtype, device=device) / max(steps - 1, 1)
    j = torch.arange(knots, dtype=dtype, device=device)
    return (1 - (u[:, None] * (knots - 1) - j[None]).abs()).clamp(min=0)


def code(fail: torch.Tensor, reason: Reason) -> torch.Tensor:
    """``reason`` where ``fail`` [B], OK elsewhere (long [B])."""
    return torch.where(fail, int(reason), int(Reason.OK)).long()


def occupied(scenario: Scenario) -> torch.Tensor:
    """Agent slots holding an agent (valid at some step). Shape: [B, N]."""
    return scenario.agent_valid.any(-1)


def first_free_slot(valid: torch.Tensor) -> torch.Tensor:
    """Lowest index whose slot is free (``valid`` False), -1 where none. valid [B, K] -> [B]."""
    free = ~valid
    idx = torch.where(free, torch.arange(valid.shape[-1], device=valid.device), valid.shape[-1])
    first = idx.min(-1).values
    return torch.where(first < valid.shape[-1], first, torch.full_like(first, -1))


def finite_params(params: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    """Rows whose parameters are all finite and within [-1 - tol, 1 + tol]. [B, P] -> [B]."""
    ok = torch.isfinite(params) & (params.abs() <= 1 + tol)
    return ok.all(-1) if params.shape[-1] else torch.ones(params.shape[0], dtype=torch.bool)


def check_pointer(scenario: Scenario, agent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reason code of an agent pointer per row (OK, BAD_INDEX, AV_SELECTED, EMPTY_SLOT) and the
    pointer clamped into [0, N) for safe gathers. agent [B] long -> (reason [B], index [B])."""
    n = scenario.num_agents
    bad = (agent < 0) | (agent >= n)
    idx = agent.clamp(0, n - 1)
    present = occupied(scenario).gather(1, idx[:, None])[:, 0]
    reason = torch.full_like(agent, Reason.OK)
    reason = torch.where(~present, torch.full_like(reason, Reason.EMPTY_SLOT), reason)
    reason = torch.where(idx == AV, torch.full_like(reason, Reason.AV_SELECTED), reason)
    reason = torch.where(bad, torch.full_like(reason, Reason.BAD_INDEX), reason)
    return reason, idx


def first_reason(*reasons: torch.Tensor) -> torch.Tensor:
    """Per row, the first non-OK code of the checks in order (OK if all pass). Each [B]."""
    out = reasons[-1]
    for r in reversed(reasons[:-1]):
        out = torch.where(r != Reason.OK, r, out)
    return out


def merge_rows(original: Scenario, edited: Scenario, take: torch.Tensor) -> Scenario:
    """Row b of ``edited`` where ``take[b]``, else row b of ``original`` (every field, exactly).

    Both must have the same shapes (fixed padding). take [B] bool.
    """
    out = {}
    for name in FIELDS:
        a, b = getattr(original, name), getattr(edited, name)
        m = take.view(-1, *([1] * (a.dim() - 1)))
        out[name] = torch.where(m, b, a)
    return original.replace(**out)


def result(
    original: Scenario, edited: Scenario, reason: torch.Tensor, agent: torch.Tensor
) -> EditResult:
    """The :class:`EditResult` of rows accepted where ``reason == OK``; ``agent`` [B] is the
    slot edited where accepted (set to -1 elsewhere)."""
    ok = reason == Reason.OK
    return EditResult(
        merge_rows(original, edited, ok),
        ok,
        reason,
        torch.where(ok, agent, torch.full_like(agent, -1)),
    )


def scatter_rows(full: Scenario, rows: torch.Tensor, part: Scenario) -> Scenario:
    """``full`` with rows ``rows`` [K] replaced by the K rows of ``part`` (same padding)."""
    out = {}
    for name in FIELDS:
        v = getattr(full, name).clone()
        v[rows] = getattr(part, name).to(v.dtype)
        out[name] = v
    return full.replace(**out)
