"""Hand-built micro-scenes: straight multi-lane roads and agents on constant-acceleration tracks.

For tests, examples and known-answer checks (the risk model's "stopped car ahead" scene, say).
Lane ``i`` of :func:`straight_road` runs along +x at y = i * width, so in the project's y-right
frame lane i - 1 is the driver's left, as in highway-env's ``straight_road_network``.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from marl_edit.config.fields import check_int, check_number
from marl_edit.scenario import AgentType, Scenario


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """An agent moving straight with constant acceleration (stopping at speed 0)."""

    x: float
    y: float
    yaw: float = 0.0
    speed: float = 0.0
    accel: float = 0.0
    length: float = 5.0
    width: float = 2.0
    kind: AgentType = AgentType.CAR

    def __post_init__(self):
        for name in ("x", "y", "yaw", "speed", "accel"):
            check_number(f"AgentSpec.{name}", getattr(self, name))
        check_number("AgentSpec.length", self.length, low=0.0)
        check_number("AgentSpec.width", self.width, low=0.0)
        if not isinstance(self.kind, AgentType):
            raise ValueError(f"AgentSpec.kind must be an AgentType, got {self.kind!r}")


def straight_road(
    n_lanes: int = 3,
    length: float = 1000.0,
    width: float = 4.0,
    speed_limit: float = 30.0,
    start: float = -100.0,
) -> dict:
    """Map fields (B = 1) of ``n_lanes`` parallel straight lanes from x = start to start + length."""
    check_int("straight_road: n_lanes", n_lanes, 1)
    check_number("straight_road: length", length, low=0.0)
    check_number("straight_road: width", width, low=0.0)
    check_number("straight_road: speed_limit", speed_limit, low=0.0, strict=False)
    check_number("straight_road: start", start)
    xs = torch.tensor([start, start + length], dtype=torch.float64)
    lane_xy = torch.stack(
        [torch.stack([xs, torch.full_like(xs, i * width)], -1) for i in range(n_lanes)]
    )[None]
    idx = torch.arange(n_lanes)
    left = torch.where(idx > 0, idx - 1, torch.full_like(idx, -1))
    right = torch.where(idx < n_lanes - 1, idx + 1, torch.full_like(idx, -1))
    return {
        "lane_xy": lane_xy,
        "lane_valid": torch.ones(1, n_lanes, 2, dtype=torch.bool),
        "lane_width": torch.full((1, n_lanes), width, dtype=torch.float64),
        "lane_speed_limit": torch.full((1, n_lanes), speed_limit, dtype=torch.float64),
        "lane_left": left[None],
        "lane_right": right[None],
        "lane_succ": torch.full((1, n_lanes, 1), -1, dtype=torch.long),
    }


def make_scenario(
    agents: list[AgentSpec],
    road: dict | None = None,
    *,
    regions: list[tuple[float, float, float, float, float]] = (),
    steps: int = 51,
    t_now: int = 0,
    dt: float = 0.1,
    dtype: torch.dtype = torch.float32,
) -> Scenario:
    """One scenario (B = 1) with the given agents (agent 0 = AV) logged for ``steps`` steps.

    Track: v(t) = max(v0 + a t, 0), s(t) = integral of v, along the agent's heading, with
    t measured from ``t_now`` (history steps before it are extrapolated backwards).
    """
    check_int("make_scenario: steps", steps, 1)
    check_int("make_scenario: t_now", t_now, 0)
    if t_now >= steps:
        raise ValueError(f"make_scenario: t_now must be < steps = {steps}, got {t_now}")
    check_number("make_scenario: dt", dt, low=0.0)
    if not agents:
        raise ValueError("make_scenario: agents must hold at least one AgentSpec (the AV)")
    road = road if road is not None else straight_road()
    t = (torch.arange(steps, dtype=torch.float64) - t_now) * dt
    xy, yaw, speed, size, kinds = [], [], [], [], []
    for a in agents:
        if a.accel < 0 and a.speed > 0:
            t_stop = a.speed / -a.accel
            tt = torch.clamp(t, max=t_stop)
        else:
            tt = t
        v = a.speed + a.accel * tt
        s = a.speed * tt + 0.5 * a.accel * tt**2
        d = torch.tensor([math.cos(a.yaw), math.sin(a.yaw)], dtype=torch.float64)
        xy.append(torch.tensor([a.x, a.y], dtype=torch.float64) + s[:, None] * d)
        yaw.append(torch.full_like(t, a.yaw))
        speed.append(v)
        size.append([a.length, a.width])
        kinds.append(int(a.kind))
    n = len(agents)
    reg = torch.tensor(list(regions), dtype=torch.float64).reshape(-1, 5)
    region_valid = torch.ones(len(reg), dtype=torch.bool)
    if len(reg) == 0:
        reg, region_valid = torch.zeros(1, 5, dtype=torch.float64), torch.zeros(1, dtype=torch.bool)
    sc = Scenario(
        agent_xy=torch.stack(xy)[None],
        agent_yaw=torch.stack(yaw)[None],
        agent_speed=torch.stack(speed)[None],
        agent_valid=torch.ones(1, n, steps, dtype=torch.bool),
        agent_size=torch.tensor(size, dtype=torch.float64)[None],
        agent_type=torch.tensor(kinds, dtype=torch.long)[None],
        region_box=reg[None],
        region_valid=region_valid[None],
        dt=dt,
        t_now=t_now,
        **road,
    )
    return sc.to(dtype=dtype).validate()
