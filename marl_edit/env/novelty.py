"""Credit for new kinds of failure: an archive of the failure clusters found so far.

During editor training every failure of a finishing episode gets a cluster key (:func:`keys`):
the failure-analysis clusters (:mod:`marl_edit.analysis.clusters`) without the counterfactual
signature, which would cost three more drives per failure: the mode, the fault, the kind of party
hit, where it was at t_now relative to the AV (ahead / beside / behind and its lane offset) and
the AV's speed band. The archive counts the failures of each key; the collision reward of a
failure whose key has been seen ``n`` times before is scaled by
``floor + (1 - floor) * decay ** n`` (``RewardConfig.novelty_decay``, ``novelty_floor``; decay
1 = off), so the editor earns most for kinds it has not found yet. Failures that finish in the same step are counted in row order.
"""

from __future__ import annotations

import torch

from marl_edit.geometry import to_local
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim.modes import Mode, classify

BESIDE_M = 5.0
"""Within this distance ahead or behind the AV at t_now a party is beside it [m]."""
LANE_M = 4.0
"""Lateral offset of one lane [m] (highway-env's lane width)."""
SPEED_BANDS = (10.0, 20.0, 30.0)
"""Edges of the AV's speed bands at t_now [m/s]."""


def speed_band(v: float) -> str:
    """The band of speed ``v`` [m/s]: ``0-10 m/s``, ..., ``>= 30 m/s``."""
    lo = 0.0
    for edge in SPEED_BANDS:
        if v < edge:
            return f"{lo:g}-{edge:g} m/s"
        lo = edge
    return f">= {lo:g} m/s"


def where_bin(ahead: float, right: float) -> str:
    """Where a party is relative to the AV: ``ahead`` / ``beside`` / ``behind`` (more than
    ``BESIDE_M`` ahead or behind, else beside) and its lane offset, the lateral offset over
    ``LANE_M`` rounded to a whole lane (-2..2: left to right)."""
    side = "ahead" if ahead > BESIDE_M else ("behind" if ahead < -BESIDE_M else "beside")
    lane = max(-2, min(2, round(right / LANE_M)))
    return f"{side}, lane {lane:+d}"


def keys(scenario: Scenario, drive) -> list[str | None]:
    """The cluster key of every row's failure (module docstring); None where the row did not
    collide on a valid drive."""
    m = classify(scenario, drive)
    B, t = scenario.batch_size, scenario.t_now
    rows = torch.arange(B)
    party = m.party.clamp(min=0)
    region = m.region
    first = scenario.agent_valid[rows, party, t:].long().argmax(-1) + t
    xy = torch.where(
        region[:, None],
        scenario.region_box[rows, party.clamp(max=scenario.region_box.shape[1] - 1), :2],
        scenario.agent_xy[rows, party, first],
    )
    rel = to_local(xy, scenario.agent_xy[:, 0, t], scenario.agent_yaw[:, 0, t])
    # one host copy per column, then the strings (host-side bookkeeping, as the edit logs)
    ok = (drive.collided & ~drive.invalid).tolist()
    fault = drive.collided_at_fault.tolist()
    kinds = scenario.agent_type[rows, party].tolist()
    modes, regions, rel = m.mode.tolist(), region.tolist(), rel.tolist()
    speeds = scenario.agent_speed[:, 0, t].tolist()
    return [
        "|".join(
            (
                Mode(modes[b]).label,
                "at fault" if fault[b] else "not at fault",
                "region" if regions[b] else AgentType(kinds[b]).name.lower(),
                where_bin(*rel[b]),
                speed_band(speeds[b]),
            )
        )
        if ok[b]
        else None
        for b in range(B)
    ]


class NoveltyArchive:
    """Counts of the failure keys found so far, and the credit of the next ones."""

    def __init__(self, decay: float, counts: dict[str, int] | None = None, floor: float = 0.0):
        self.decay = float(decay)
        self.floor = float(floor)
        self.counts: dict[str, int] = dict(counts or {})

    def credit(self, found: list[str | None]) -> list[float]:
        """The collision reward's factor of each failure (1 where the key is None: no
        failure), ``floor + (1 - floor) * decay ** n`` with n the times its key was found
        before; then counts them."""
        out = []
        for k in found:
            if k is None:
                out.append(1.0)
                continue
            n = self.counts.get(k, 0)
            out.append(self.floor + (1.0 - self.floor) * self.decay**n)
            self.counts[k] = n + 1
        return out

    @property
    def clusters(self) -> int:
        """Distinct failure keys found so far."""
        return len(self.counts)

    def state(self) -> dict:
        """Plain data for a checkpoint (``torch.load(weights_only=True)`` reads it back)."""
        return {"decay": self.decay, "floor": self.floor, "counts": dict(self.counts)}

    @staticmethod
    def from_state(state: dict) -> NoveltyArchive:
        return NoveltyArchive(state["decay"], state["counts"], state.get("floor", 0.0))
