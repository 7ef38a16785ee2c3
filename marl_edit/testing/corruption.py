"""Corrupted scenarios and corrupted files for the entry-check fuzz tests.

:func:`ragged_batch` is a small valid batch with every kind of masked entry (padded agents,
lanes, polyline points and regions, agents that appear late or leave early). The ``with_*``
functions each return a copy with one corruption; the tables say where each corruption applies
and which field a check must then name.

Files (``tests/test_hostile_inputs.py``): :data:`BYTE_CORRUPTIONS` damage any file's bytes
(truncated, emptied, random, a NUL inside, a foreign header); :func:`with_entry` puts one bad
value into a copy of nested plain data (a checkpoint, a JSON document) at a dotted key, the
values of :data:`BAD_VALUES` (NaN, inf, a string, a list, a huge or negative number) among
them; :func:`first_float_key` finds the tensor to spoil; :func:`safetensors_with` rewrites one
tensor of a safetensors file keeping its metadata.
"""

from __future__ import annotations

import copy
import json
import random
from collections.abc import Callable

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


# ----------------------------------------------------------------------------- files
def truncated(data: bytes) -> bytes:
    """The first half of ``data`` (an interrupted copy)."""
    return data[: len(data) // 2]


def emptied(data: bytes) -> bytes:
    """No bytes at all (a file created, never written)."""
    return b""


def random_bytes(data: bytes, seed: int = 0) -> bytes:
    """As many seeded random bytes as ``data`` has (at least 64): not any format."""
    return random.Random(seed).randbytes(max(len(data), 64))


def nul_inside(data: bytes) -> bytes:
    """``data`` with a NUL byte in its middle (a binary file, a UTF-16 text)."""
    mid = len(data) // 2
    return data[:mid] + b"\x00" + data[mid:]


def png_header(data: bytes) -> bytes:
    """A PNG's first bytes, then ``data``: a picture given where a project file belongs."""
    return b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + data


BYTE_CORRUPTIONS: dict[str, Callable[[bytes], bytes]] = {
    "truncated": truncated,
    "empty": emptied,
    "random": random_bytes,
    "nul": nul_inside,
    "png": png_header,
}
"""Name -> a damage to a file's bytes; every project file must refuse each in one line."""

BAD_VALUES: dict[str, object] = {
    "nan": float("nan"),
    "inf": float("inf"),
    "string": "abc",
    "list": [1, 2],
    "none": None,
    "huge": 10**30,
    "negative": -1,
}
"""Name -> a value put where a number, a mapping or a tensor belongs."""


def with_entry(data, key: str | tuple, value):
    """A deep copy of nested dicts / lists ``data`` with entry ``key`` set to ``value``: a dotted
    string (list indices and int dict keys as digits) or a tuple of keys (for keys with dots: a
    state dict's); a key that is not there is added."""
    out = copy.deepcopy(data)
    *path, last = key.split(".") if isinstance(key, str) else key

    def at(cur, part):  # a list index, or a dict key (an int key given as digits too)
        if isinstance(cur, list):
            return int(part)
        return int(part) if part not in cur and str(part).isdigit() and int(part) in cur else part

    cur = out
    for part in path:
        cur = cur[at(cur, part)]
    cur[at(cur, last)] = value
    return out


def first_float_key(tensors: dict) -> str:
    """The first key of ``tensors`` whose value is a floating-point tensor."""
    return next(k for k, v in tensors.items() if torch.is_tensor(v) and v.is_floating_point())


def scaled_floats(tensors: dict, factor: float, skip: tuple[str, ...] = ()) -> dict:
    """A copy of state dict ``tensors`` with every float tensor times ``factor`` (huge weights:
    finite in the file, overflowing in a forward pass), keys containing a ``skip`` word kept."""
    return {
        k: v * factor if v.is_floating_point() and not any(w in k for w in skip) else v
        for k, v in tensors.items()
    }


def safetensors_with(data: bytes, key: str, tensor: torch.Tensor | None) -> bytes:
    """The safetensors file ``data`` with tensor ``key`` replaced by ``tensor`` (None: removed),
    its metadata kept (so the file still passes its header check)."""
    from safetensors.torch import load, save

    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8 : 8 + n]).get("__metadata__")
    tensors = load(data)
    if tensor is None:
        tensors.pop(key)
    else:
        tensors[key] = tensor
    return save(tensors, meta)
