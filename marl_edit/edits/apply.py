"""One batched edit step: dispatch each scenario's decoded action to its operation.

Rows are grouped by meta-action (at most five groups, one host sync per step); each group runs
its operation on its own rows (operations are row-independent: a row's result does not depend
on the batch it runs in), and the results are scattered back. An invalid meta-action (-1) or a
disabled one is rejected (BAD_INDEX / DISABLED) with the row unchanged. An accepted edit of a
car whose track then runs through an undrivable region is refused (DRIVEN_THROUGH,
:func:`through_regions`), whichever operation made it.
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.edits import add_agent, perturb, reconfigure, terminate, undrivable
from marl_edit.edits.action import OP_MODULES, HybridAction
from marl_edit.edits.base import EditResult, Op, Reason, merge_rows, scatter_rows
from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import overlap_with


@dataclasses.dataclass(frozen=True)
class EditConfig:
    """Every operation's ranges and which operations the editor may use."""

    perturb: perturb.PerturbConfig = perturb.PerturbConfig()
    add: add_agent.AddAgentConfig = add_agent.AddAgentConfig()
    reconfigure: reconfigure.ReconfigureConfig = reconfigure.ReconfigureConfig()
    undrivable: undrivable.UndrivableConfig = undrivable.UndrivableConfig()
    enabled: tuple[Op, ...] = tuple(Op)
    """Operations the editor may use (Terminate is always allowed)."""

    def __post_init__(self):
        try:
            ops = tuple(Op(o) for o in self.enabled)
        except (ValueError, TypeError) as e:
            raise ValueError(f"EditConfig.enabled: {e}") from None
        object.__setattr__(self, "enabled", tuple(sorted(set(ops) | {Op.TERMINATE})))

    def of(self, op: Op):
        """The config of one operation."""
        return {
            Op.PERTURB: self.perturb,
            Op.ADD: self.add,
            Op.RECONFIGURE: self.reconfigure,
            Op.UNDRIVABLE: self.undrivable,
            Op.TERMINATE: terminate.TerminateConfig(),
        }[op]


def apply_edit(
    scenario: Scenario,
    action: HybridAction,
    cfg: EditConfig = EditConfig(),
    *,
    seed: torch.Tensor,
    geometry: L.LaneGeometry | None = None,
    model=None,
) -> EditResult:
    """Apply one decoded action per scenario. seed [B] long: each row's seed for this edit
    (derive it from the episode seed and the edit's index so that replays reproduce it)."""
    B, dev = scenario.batch_size, scenario.device
    meta = action.meta.to(dev)
    reason = torch.full((B,), int(Reason.BAD_INDEX), dtype=torch.long, device=dev)
    agent = torch.full((B,), -1, dtype=torch.long, device=dev)
    out = scenario
    enabled = torch.zeros(len(Op) + 1, dtype=torch.bool, device=dev)
    enabled[[int(o) for o in cfg.enabled]] = True
    known = meta >= 0
    off = known & ~enabled[meta.clamp(min=0)]
    reason = torch.where(off, torch.full_like(reason, int(Reason.DISABLED)), reason)
    run = known & ~off
    present = torch.unique(meta[run]).tolist()  # the one host sync
    for code in present:
        op = Op(code)
        rows = (meta == code).nonzero()[:, 0]
        mod = OP_MODULES[op]
        full = len(rows) == B
        sub = scenario if full else scenario.index(rows)
        geom = geometry if (full or geometry is None) else geometry.rows(rows)
        res = mod.apply(
            sub,
            action.agent.to(dev)[rows],
            action.params.to(dev)[rows, : mod.NUM_PARAMS],
            cfg.of(op),
            seed=seed.to(dev)[rows],
            geometry=geom,
            model=model,
        )
        out = res.scenario if full else scatter_rows(out, rows, res.scenario)
        reason = reason.index_copy(0, rows, res.reason)
        agent = agent.index_copy(0, rows, res.agent)
    # the Undrivable gate the other way round: no edited car drives through a region
    through = (reason == Reason.OK) & through_regions(out, agent, cfg.undrivable.reacting_traffic)
    if bool(through.any()):
        out = merge_rows(scenario, out, ~through)
        reason = torch.where(through, int(Reason.DRIVEN_THROUGH), reason)
        agent = torch.where(through, -1, agent)
    return EditResult(out, reason == Reason.OK, reason, agent)


def through_regions(sc: Scenario, agent: torch.Tensor, reacting: bool | None) -> torch.Tensor:
    """Rows whose agent slot ``agent`` [B] (-1: none) has its box on an undrivable region at a
    step that counts: every valid step, or, where the traffic reacts to regions (``reacting``),
    only its history (t <= t_now) if it drives at t_now (a reacting car brakes or pulls out;
    one entering later replays its log). A PerturbAgent, AddAgent or Reconfigure that sends a
    car through a parked car is refused with ``Reason.DRIVEN_THROUGH``, as an Undrivable box on
    a car's path is (:mod:`marl_edit.sim.region_rules`). Shape: [B] bool."""
    B, N, T = sc.agent_valid.shape
    if sc.region_valid.shape[1] == 0:
        return torch.zeros(B, dtype=torch.bool, device=sc.device)
    idx = agent.clamp(min=0)
    box = sc.agent_box.gather(1, idx[:, None, None, None].expand(B, 1, T, 5))[:, 0]  # [B, T, 5]
    valid = sc.agent_valid.gather(1, idx[:, None, None].expand(B, 1, T))[:, 0]  # [B, T]
    if reacting:
        history = torch.arange(T, device=sc.device) <= sc.t_now
        valid = valid & (history | ~valid[:, sc.t_now, None])
    hit = overlap_with(box, sc.region_box, sc.region_valid) & valid[..., None]
    return hit.flatten(1).any(-1) & (agent > 0)
