"""Corrupted scenarios for the entry-check fuzz tests.

:func:`ragged_batch` is a small valid batch with every kind of masked entry (padded agents,
lanes, polyline points and regions, agents that appear late or leave early). The ``with_*``
functions each return a copy with one corruption; the tables say where each corruption applies
and which field a check must then name.
"""

from __future__ import annotations

import torch

from marl_edit.scenario import Scenario
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road

MASKED_FLOAT_FIELDS = (
    "agent_xy",
    "agent_yaw",
    "agent_speed",
    "agent_size",
    "lane_xy",
    "lane_width",
    "lane_half_width",
    "lane_speed_limit",
    "region_box",
)
"""Float fields whose values must be finite where their masks (:func:`real_mask`) are True."""
POSITIVE_FIELDS = ("agent_size", "lane_width", "region_box")
"""Fields whose real entries must be > 0 (the region box's length and width only)."""
NON_NEGATIVE_FIELDS = ("lane_half_width",)
"""Fields whose real entries must be >= 0 (0 is allowed: a lane's boundary may touch its
centreline where two lanes merge)."""
INDEX_FIELDS = ("lane_left", "lane_right", "lane_succ")
"""Lane-index fields: -1 or a lane index."""


def real_mask(sc: Scenario, field: str) -> torch.Tensor:
    """Where ``field``'s values are real (its valid mask broadcast to the field's shape)."""
    exists = sc.agent_valid.any(-1)
    masks = {
        "agent_xy": sc.agent_valid[..., None].expand_as(sc.agent_xy),
        "agent_yaw": sc.agent_valid,
        "agent_speed": sc.agent_valid,
        "agent_size": exists[..., None].expand_as(sc.agent_size),
        "lane_xy": sc.lane_valid[..., None].expand_as(sc.lane_xy),
        "lane_width": sc.lane_valid.any(-1),
        "lane_half_width": sc.lane_valid[..., None].expand_as(sc.lane_half_width),
        "lane_speed_limit": sc.lane_valid.any(-1),
        "region_box": sc.region_valid[..., None].expand_as(sc.region_box),
    }
    return masks[field]


def positive_mask(sc: Scenario, field: str) -> torch.Tensor:
    """Where ``field`` must be > 0 (``POSITIVE_FIELDS``)."""
    mask = real_mask(sc, field).clone()
    if field == "region_box":
        mask[..., :3] = False
    return mask


def entries(mask: torch.Tensor) -> torch.Tensor:
    """Indices of the True entries of ``mask``. Shape: [K, mask.dim()]."""
    return mask.nonzero()


def pick_entry(mask: torch.Tensor, pick: int) -> tuple[int, ...]:
    """The index of True entry number ``pick`` (modulo their count) of ``mask``."""
    idx = entries(mask)
    return tuple(idx[pick % len(idx)].tolist())


def with_value(sc: Scenario, field: str, index: tuple[int, ...], value: float | int) -> Scenario:
    """A copy with ``field[index] = value``."""
    v = getattr(sc, field).clone()
    v[tuple(index)] = value
    return sc.replace(**{field: v})


def with_dtype(sc: Scenario, field: str) -> Scenario:
    """A copy with ``field`` of a wrong dtype kind (float -> long, bool -> float, long -> float)."""
    kind = FIELDS[field][0]
    v = getattr(sc, field)
    wrong = {"float": torch.long, "bool": torch.float32, "long": torch.float32}[kind]
    return sc.replace(**{field: v.to(wrong)})


def with_rank(sc: Scenario, field: str, extra: bool) -> Scenario:
    """A copy with ``field`` one axis longer (``extra``) or shorter (last two axes merged)."""
    v = getattr(sc, field)
    v = v[..., None] if extra else v.reshape(*v.shape[:-2], -1)
    return sc.replace(**{field: v})


def size_axes(field: str) -> tuple[int, ...]:
    """Axes of ``field`` whose size a check compares with an earlier field or a constant, so a
    size change there is reported at ``field`` itself (the first field with a letter sets it)."""
    seen: set[str] = {"2", "5"}
    for name, (_, letters) in FIELDS.items():
        if name == field:
            return tuple(i for i, letter in enumerate(letters) if letter in seen)
        seen.update(letters)
    raise KeyError(field)


def with_axis_size(sc: Scenario, field: str, axis: int) -> Scenario:
    """A copy with ``field``'s axis ``axis`` one entry longer (zeros appended)."""
    v = getattr(sc, field)
    shape = list(v.shape)
    shape[axis] = 1
    return sc.replace(**{field: torch.cat([v, v.new_zeros(shape)], axis)})


def _three_point_road(n_lanes: int) -> dict:
    """straight_road with a midpoint on every lane (P = 3), so other scenes get padded points."""
    road = straight_road(n_lanes)
    xy = road["lane_xy"]
    road["lane_xy"] = torch.cat([xy[:, :, :1], xy.mean(2, keepdim=True), xy[:, :, 1:]], 2)
    road["lane_valid"] = torch.ones(1, n_lanes, 3, dtype=torch.bool)
    return road


def ragged_batch(dtype: torch.dtype = torch.float32) -> Scenario:
    """Three scenes (T = 61, t_now = 10, 3 s history cut to 1 s) stacked with padding.

    0: 3 lanes, the AV and 3 cars; car 3 leaves after step 40, car 2 appears at step 4.
    1: 2 lanes, the AV and 1 car, a parked box (region) ahead in the other lane.
    2: 3 lanes of 3 points each, the AV and 2 cars.
    Every masked value is 0 (the batch passes ``validate``).
    """
    kw = {"steps": 61, "t_now": 10, "dtype": dtype}
    a = make_scenario(
        [
            AgentSpec(0.0, 4.0, speed=15.0),
            AgentSpec(40.0, 4.0, speed=10.0),
            AgentSpec(-20.0, 0.0, speed=18.0, accel=0.5),
            AgentSpec(10.0, 8.0, speed=14.0),
        ],
        straight_road(3),
        **kw,
    )
    valid = a.agent_valid.clone()
    valid[0, 3, 41:] = False
    valid[0, 2, :4] = False
    keep = valid[..., None]
    a = a.replace(
        agent_valid=valid,
        agent_xy=a.agent_xy * keep,
        agent_yaw=a.agent_yaw * valid,
        agent_speed=a.agent_speed * valid,
    )
    b = make_scenario(
        [AgentSpec(0.0, 4.0, speed=12.0), AgentSpec(-15.0, 0.0, speed=12.0)],
        straight_road(2),
        regions=[(120.0, 0.0, 0.0, 5.0, 2.0)],
        **kw,
    )
    c = make_scenario(
        [
            AgentSpec(0.0, 0.0, speed=20.0),
            AgentSpec(30.0, 0.0, speed=15.0),
            AgentSpec(5.0, 4.0, speed=20.0),
        ],
        _three_point_road(3),
        **kw,
    )
    return Scenario.stack([a, b, c]).validate()


def with_bad_lane_index(sc: Scenario, field: str, pick: int, offset: int) -> Scenario:
    """``sc`` with entry ``pick`` (modulo the size) of lane-index field ``field`` set out of range:
    ``L + offset`` for ``offset >= 0``, else ``offset - 1`` (below the -1 that means none)."""
    v = getattr(sc, field)
    loc = pick_entry(torch.ones_like(v, dtype=torch.bool), pick)
    bad = sc.num_lanes + offset if offset >= 0 else offset - 1
    return with_value(sc, field, loc, bad)
