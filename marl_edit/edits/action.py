"""The editor's hybrid action: a meta-action, an agent pointer and continuous parameters.

The paper's discrete-continuous action, in two encodings of the same thing:

- flat ``[B, 2 + P]`` float (what rsl-rl stores): column 0 the meta-action index
  (:class:`~marl_edit.edits.base.Op`), column 1 the agent slot, columns 2.. the parameters in
  [-1, 1] (each operation reads its first ``NUM_PARAMS`` of them, the rest are ignored);
- a Gymnasium ``Dict(meta=Discrete(5), agent=Discrete(N), params=Box(-1, 1, (P,)))`` for the
  AEC env.

Decoding never raises: a non-integral, non-finite or out-of-range index decodes to -1, which the
dispatcher rejects (BAD_INDEX) without touching the scenario. The action mask (which meta-actions
and agent slots are valid now) is part of the observation: :func:`action_mask`.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import torch

from marl_edit.edits import add_agent, perturb, reconfigure, terminate, undrivable
from marl_edit.edits.base import AV, Op, occupied
from marl_edit.scenario import AgentType, Scenario

if TYPE_CHECKING:
    import gymnasium as gym

OP_MODULES = {
    Op.PERTURB: perturb,
    Op.ADD: add_agent,
    Op.RECONFIGURE: reconfigure,
    Op.UNDRIVABLE: undrivable,
    Op.TERMINATE: terminate,
}
"""The module implementing each operation (``apply``, ``NUM_PARAMS``, ``PARAM_NAMES``)."""
NUM_OPS = len(Op)
NUM_PARAMS = max(m.NUM_PARAMS for m in OP_MODULES.values())
"""P: the width of the shared parameter vector (the largest operation's)."""


@dataclasses.dataclass(frozen=True)
class HybridAction:
    """One decoded action per scenario. Shapes: meta [B], agent [B] (long, -1 = invalid),
    params [B, P] (float, as given: the operations check and reject bad numbers)."""

    meta: torch.Tensor
    agent: torch.Tensor
    params: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.meta.shape[0]


def _index(x: torch.Tensor, n: int) -> torch.Tensor:
    """Float column -> long index in [0, n), -1 where not finite, not integral or out of range."""
    ok = torch.isfinite(x) & (x == torch.round(x)) & (x >= 0) & (x < n)
    return torch.where(ok, torch.where(ok, x, 0).long(), torch.full_like(x, -1, dtype=torch.long))


def from_flat(flat: torch.Tensor, num_agents: int) -> HybridAction:
    """Decode ``[B, 2 + P]`` (see the module docstring). Shorter parameter columns are padded
    with 0, longer ones are cut to P."""
    if flat.dim() != 2 or flat.shape[1] < 2:
        raise ValueError(f"flat action must be [B, 2 + P], got shape {tuple(flat.shape)}")
    params = flat[:, 2 : 2 + NUM_PARAMS]
    if params.shape[1] < NUM_PARAMS:
        pad = torch.zeros(flat.shape[0], NUM_PARAMS - params.shape[1], dtype=flat.dtype)
        params = torch.cat([params, pad.to(flat.device)], 1)
    return HybridAction(_index(flat[:, 0], NUM_OPS), _index(flat[:, 1], num_agents), params)


def to_flat(action: HybridAction) -> torch.Tensor:
    """Encode as ``[B, 2 + P]`` float (invalid indices stay -1)."""
    p = action.params.to(torch.float32)
    return torch.cat([action.meta[:, None].to(p.dtype), action.agent[:, None].to(p.dtype), p], 1)


def gym_space(num_agents: int) -> gym.spaces.Dict:
    """The AEC env's action space for N agent slots (P = :data:`NUM_PARAMS`)."""
    import gymnasium as gym  # the AEC view's only: the editing core does without it

    return gym.spaces.Dict(
        {
            "meta": gym.spaces.Discrete(NUM_OPS),
            "agent": gym.spaces.Discrete(num_agents),
            "params": gym.spaces.Box(-1.0, 1.0, (NUM_PARAMS,), dtype=np.float32),
        }
    )


def from_dict(action: dict, num_agents: int) -> HybridAction:
    """Decode one Gymnasium Dict action (B = 1); missing or malformed entries decode to invalid
    (-1 indices, NaN parameters) rather than raising."""

    def scalar(key: str) -> float:
        try:
            return float(np.asarray(action.get(key), dtype=np.float64).reshape(()))
        except (TypeError, ValueError):
            return float("nan")

    try:
        raw = np.asarray(action.get("params"), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raw = np.full(NUM_PARAMS, np.nan)
    params = np.full(NUM_PARAMS, np.nan) if raw.size != NUM_PARAMS else raw
    flat = torch.tensor([[scalar("meta"), scalar("agent"), *params.tolist()]], dtype=torch.float64)
    out = from_flat(flat, num_agents)
    return dataclasses.replace(out, params=out.params.to(torch.float32))


def editable_agents(scenario: Scenario) -> torch.Tensor:
    """Slots PerturbAgent / Reconfigure may select: occupied, a vehicle, valid at t_now, not the
    AV. Shape: [B, N]."""
    ok = occupied(scenario) & AgentType.vehicle_mask(scenario.agent_type)
    ok = ok & scenario.agent_valid[:, :, scenario.t_now]
    ok[:, AV] = False
    return ok


def action_mask(
    scenario: Scenario, enabled: tuple[Op, ...] = tuple(Op)
) -> tuple[torch.Tensor, torch.Tensor]:
    """(meta mask [B, 5], agent mask [B, N]): the meta-actions that can succeed now (enabled,
    and for Perturb / Reconfigure an editable agent, for AddAgent a free agent slot, for
    Undrivable a free region slot; Terminate always) and the agent slots a pointer may name."""
    B = scenario.batch_size
    agents = editable_agents(scenario)
    taken = occupied(scenario).clone()
    taken[:, AV] = True
    on = torch.zeros(NUM_OPS, dtype=torch.bool, device=scenario.device)
    on[[int(o) for o in enabled]] = True
    meta = torch.stack(
        [
            agents.any(-1),
            ~taken.all(-1),
            agents.any(-1),
            ~scenario.region_valid.all(-1),
            torch.ones(B, dtype=torch.bool, device=scenario.device),
        ],
        -1,
    )
    meta = meta & on[None]
    meta[:, Op.TERMINATE] = True
    return meta, agents
