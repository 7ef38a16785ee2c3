"""What each applied edit of a log did, in metres and m/s, measured on its replay (no drive).

For an agent edit: how far the agent's track moved (largest displacement over the window [m]),
its speed at t_now before and after and its lowest speed from t_now on [m/s], and where it
starts relative to the AV (ahead / right, in the AV's frame at t_now [m]); for an Undrivable
edit: the region's box (length x width [m]) and where it lies relative to the AV at t_now.
"""

from __future__ import annotations

import torch

from marl_edit.edits.base import Op, Reason
from marl_edit.edits.log import EditLog
from marl_edit.geometry import to_local
from marl_edit.scenario import Scenario

AGENT_FIELDS = ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type")
"""The fields of an agent slot that an edit may change."""
OP_NAMES = {int(o): o.name.lower() for o in Op}


def applied(log: EditLog) -> list[int]:
    """Indices of the records that changed the scene: accepted, not Terminate, not refused by
    the environment after the edit (``Reason.NO_SAFE_ANCHOR``), up to the first Terminate."""
    out = []
    for i, r in enumerate(log.records):
        if r.op == int(Op.TERMINATE):
            break
        if r.accepted and r.reason != int(Reason.NO_SAFE_ANCHOR):
            out.append(i)
    return out


def _rel(sc: Scenario, xy: torch.Tensor) -> tuple[float, float]:
    """``xy`` [2] in the AV's frame at t_now: (ahead, right) [m]."""
    t = sc.t_now
    av = sc.agent_xy[0, 0, t], sc.agent_yaw[0, 0, t]
    p = to_local(xy.to(av[0].dtype), av[0], av[1])
    return float(p[0]), float(p[1])


def _min_speed(sc: Scenario, j: int) -> float | None:
    """Agent j's lowest logged speed from t_now on [m/s] (None: never valid there)."""
    v, ok = sc.agent_speed[0, j, sc.t_now :], sc.agent_valid[0, j, sc.t_now :]
    return round(float(v[ok].min()), 2) if ok.any() else None


def effect(r, a: Scenario, b: Scenario) -> dict:
    """The effect of applied record ``r`` (module docstring): scene ``a`` before it, ``b``
    after it (B = 1 each)."""
    t = a.t_now
    e = {"op": OP_NAMES.get(r.op, str(r.op))}
    if r.op == int(Op.UNDRIVABLE):
        new = [k for k in range(b.region_box.shape[1]) if bool(b.region_valid[0, k])]
        old = a.region_box.shape[1]
        made = [k for k in new if k >= old or not bool(a.region_valid[0, k])]
        if made:
            k = made[-1]
            box = b.region_box[0, k]
            e |= {
                "region": k,
                "size_m": [round(float(box[3]), 2), round(float(box[4]), 2)],
                "at_m": [round(v, 1) for v in _rel(b, box[:2])],
            }
        return e
    j = r.slot if r.slot >= 0 else r.agent
    moved_xy = (b.agent_xy[0, j] - a.agent_xy[0, j]).norm(dim=-1)
    both = a.agent_valid[0, j] & b.agent_valid[0, j]
    return e | {
        "agent": j,
        "added": not bool(a.agent_valid[0, j].any()),
        "speed_now_mps": [
            round(float(a.agent_speed[0, j, t]), 2),
            round(float(b.agent_speed[0, j, t]), 2),
        ],
        "max_shift_m": round(float((moved_xy * both).max()), 2) if both.any() else None,
        "min_future_speed_mps": [
            _min_speed(a, j) if a.agent_valid[0, j].any() else None,
            _min_speed(b, j),
        ],
        "at_m": [round(v, 1) for v in _rel(b, b.agent_xy[0, j, t])],
        "changed": [
            f for f in AGENT_FIELDS if not torch.equal(getattr(a, f)[0, j], getattr(b, f)[0, j])
        ],
    }
