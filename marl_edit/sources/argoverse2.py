"""Argoverse 2 motion-forecasting loader (parquet tracks + JSON local map -> :class:`Scenario`).

Layout of one split (as published by Argoverse)::

    <split>/<scenario_id>/scenario_<scenario_id>.parquet      # one row per (track, timestep)
    <split>/<scenario_id>/log_map_archive_<scenario_id>.json  # local vector map

Only ``pyarrow`` and the standard library are used (not the ``av2`` package). Every column and
JSON key name the loader relies on is a constant below, so a schema change is a one-line fix.

Conversion rules:

- **Frame.** AV2 city coordinates are y-left; the project frame is y-right (see
  :mod:`marl_edit.scenario.scenario`), so on load y -> -y, yaw -> -yaw, velocity_y -> -velocity_y.
  Positions stay in (mirrored) city coordinates; nothing is re-centred. Lane left/right
  neighbours keep their meaning: the driver's left/right.
- **Agents.** Every track of the parquet (track fragments, unscored, scored, focal, AV). Agent 0
  is the AV track (``ego="av"``) or the focal track (``ego="focal"``); the others follow in
  order of distance to the ego at ``t_now`` (ties broken by track id), each measured at the
  track's valid step nearest to ``t_now``. ``max_agents`` keeps the ego plus the closest
  ``max_agents - 1``. A step is valid when the parquet holds a row for that (track, timestep):
  AV2's ``observed`` column only marks the history part of the scenario, so it is not a
  validity flag and future rows count as valid too (the test split simply has none).
- **State.** ``agent_speed = |(velocity_x, velocity_y)|``, ``agent_yaw = -heading``; boxes come
  from :data:`DEFAULT_SIZE` per ``object_type`` (AV2 publishes no box sizes).
- **Lanes.** ``VEHICLE`` and ``BUS`` lane segments are kept; ``BIKE`` lanes are dropped, and a
  reference to a dropped lane becomes -1 / is left out. The centreline is the mean of the left
  and right boundaries after both are resampled by arc length to the same number of points;
  the width is the mean distance between those point pairs; the speed limit is 0 (unknown).
  Lanes are ordered by lane id. ``drivable_areas`` and ``pedestrian_crossings`` have no field in
  :class:`Scenario` and are ignored; there are no undrivable regions (one invalid slot).
- **Time.** 110 steps at 10 Hz; ``t_now = 49`` (50 history steps) by default.

Every problem with the files raises :class:`Argoverse2Error` naming the file, the column or
field, and the offending value or track / lane id.
"""

from __future__ import annotations

import enum
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from marl_edit.scenario.scenario import AgentType, Scenario, ScenarioError

# ----------------------------------------------------------------------------- schema: files
MAX_ABS_VALUE = 1e8
"""Largest magnitude of a position [m], heading [rad] or velocity [m/s] in a track table; larger
values are corrupt and would overflow float32 downstream."""
SCENARIO_FILE = "scenario_{scenario_id}.parquet"
MAP_FILE = "log_map_archive_{scenario_id}.json"

# ----------------------------------------------------------------------------- schema: parquet
COL_OBSERVED = "observed"
COL_TRACK_ID = "track_id"
COL_OBJECT_TYPE = "object_type"
COL_OBJECT_CATEGORY = "object_category"
COL_TIMESTEP = "timestep"
COL_X = "position_x"
COL_Y = "position_y"
COL_HEADING = "heading"
COL_VX = "velocity_x"
COL_VY = "velocity_y"
COL_SCENARIO_ID = "scenario_id"
COL_FOCAL_TRACK_ID = "focal_track_id"
COL_CITY = "city"

REQUIRED_COLUMNS: dict[str, str] = {
    COL_TRACK_ID: "string",
    COL_OBJECT_TYPE: "string",
    COL_TIMESTEP: "integer",
    COL_X: "numeric",
    COL_Y: "numeric",
    COL_HEADING: "numeric",
    COL_VX: "numeric",
    COL_VY: "numeric",
    COL_SCENARIO_ID: "string",
    COL_FOCAL_TRACK_ID: "string",
}
"""Columns the loader reads -> the kind of Arrow type it accepts. Other columns (``observed``,
``object_category``, ``city``, timestamps) are not needed and not checked."""

AV_TRACK_ID = "AV"
"""``track_id`` of the autonomous vehicle's own track."""

NUM_STEPS = 110
"""Steps per scenario (11 s at 10 Hz)."""
NUM_HISTORY_STEPS = 50
"""Observed history steps (5 s)."""
T_NOW = NUM_HISTORY_STEPS - 1
"""Index of the last history step."""
AV2_DT = 0.1
"""Sampling period [s]."""

OBJECT_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.CAR,
    "bus": AgentType.BUS,
    "motorcyclist": AgentType.MOTORCYCLE,
    "cyclist": AgentType.BICYCLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "riderless_bicycle": AgentType.STATIC,
    "static": AgentType.STATIC,
    "construction": AgentType.STATIC,
    "background": AgentType.OTHER,
    "unknown": AgentType.OTHER,
}
"""AV2 ``object_type`` -> :class:`AgentType`."""

DEFAULT_SIZE: dict[str, tuple[float, float]] = {
    "vehicle": (4.5, 2.0),
    "bus": (12.0, 2.5),
    "motorcyclist": (2.2, 0.8),
    "cyclist": (2.0, 0.7),
    "pedestrian": (0.5, 0.5),
    "riderless_bicycle": (2.0, 0.7),
    "static": (1.0, 1.0),
    "construction": (1.0, 1.0),
    "background": (1.0, 1.0),
    "unknown": (1.0, 1.0),
}
"""Box (length, width) [m] per AV2 ``object_type``; AV2 publishes no sizes."""

# ----------------------------------------------------------------------------- schema: map JSON
KEY_LANE_SEGMENTS = "lane_segments"
KEY_LANE_ID = "id"
KEY_LANE_TYPE = "lane_type"
KEY_LEFT_BOUNDARY = "left_lane_boundary"
KEY_RIGHT_BOUNDARY = "right_lane_boundary"
KEY_LEFT_NEIGHBOR = "left_neighbor_id"
KEY_RIGHT_NEIGHBOR = "right_neighbor_id"
KEY_PREDECESSORS = "predecessors"
KEY_SUCCESSORS = "successors"
KEY_X = "x"
KEY_Y = "y"

REQUIRED_LANE_KEYS = (
    KEY_LANE_ID,
    KEY_LANE_TYPE,
    KEY_LEFT_BOUNDARY,
    KEY_RIGHT_BOUNDARY,
    KEY_LEFT_NEIGHBOR,
    KEY_RIGHT_NEIGHBOR,
    KEY_SUCCESSORS,
)
"""Lane-segment keys the loader reads (``predecessors`` is checked only when present)."""

LANE_TYPES = ("VEHICLE", "BIKE", "BUS")
"""Every ``lane_type`` AV2 uses."""
KEPT_LANE_TYPES = ("VEHICLE", "BUS")
"""Lane types turned into :class:`Scenario` lanes; ``BIKE`` lanes are dropped."""


class Argoverse2Error(ScenarioError):
    """An Argoverse 2 file is missing or malformed; the message names file, field and value."""


class Ego(str, enum.Enum):
    """Which track becomes agent 0."""

    AV = "av"
    """The autonomous vehicle (track id ``"AV"``)."""
    FOCAL = "focal"
    """The scenario's focal track (``focal_track_id``)."""


# ----------------------------------------------------------------------------- geometry
def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline to ``num`` points equally spaced in arc length.

    With cumulative arc length s_0 = 0, s_k = s_{k-1} + |p_k - p_{k-1}| and targets
    u_j = j / (num - 1) * s_K, each output is the linear interpolation
    q_j = p_k + (u_j - s_k) / (s_{k+1} - s_k) * (p_{k+1} - p_k) on the segment holding u_j.
    A polyline of zero length yields ``num`` copies of its first point.
    Shape: [K, 2] -> [num, 2].
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    u = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])], axis=-1)


def lane_centreline(left: np.ndarray, right: np.ndarray, num: int) -> tuple[np.ndarray, float]:
    """Centreline c_j = (l_j + r_j) / 2 and width w = mean_j |l_j - r_j| of a lane.

    Both boundaries are first resampled to ``num`` points by arc length.
    Shapes: left [K, 2], right [M, 2] -> centreline [num, 2], width [m].
    """
    lq = resample_polyline(left, num)
    rq = resample_polyline(right, num)
    return 0.5 * (lq + rq), float(np.linalg.norm(lq - rq, axis=-1).mean())


def mirror_y(xy: np.ndarray) -> np.ndarray:
    """y-left -> y-right frame: (x, y) -> (x, -y). Shape: [..., 2]."""
    return xy * np.array([1.0, -1.0])


# ----------------------------------------------------------------------------- files
def scenario_paths(scenario_dir: str | os.PathLike) -> tuple[str, Path, Path]:
    """(scenario id, parquet path, map JSON path) of one scenario folder; the id is its name."""
    folder = Path(scenario_dir)
    if folder.is_file():
        raise Argoverse2Error(
            f"{folder}: is a file; expected a scenario folder holding "
            f"{SCENARIO_FILE.format(scenario_id='<id>')} and {MAP_FILE.format(scenario_id='<id>')}"
        )
    if not folder.is_dir():
        raise Argoverse2Error(f"{folder}: no such scenario folder")
    sid = folder.name
    parquet = folder / SCENARIO_FILE.format(scenario_id=sid)
    archive = folder / MAP_FILE.format(scenario_id=sid)
    for path in (parquet, archive):
        if not path.is_file():
            raise Argoverse2Error(f"{path}: missing file (expected in every AV2 scenario folder)")
    return sid, parquet, archive


# ----------------------------------------------------------------------------- tracks
@dataclass(frozen=True)
class _Tracks:
    """Tracks of one parquet, already in the project frame (float64 numpy)."""

    track_id: list[str]
    object_type: list[str]
    xy: np.ndarray  # [N, T, 2]
    yaw: np.ndarray  # [N, T]
    speed: np.ndarray  # [N, T]
    valid: np.ndarray  # [N, T] bool
    focal_track_id: str


def _column_kind_ok(kind: str, typ: pa.DataType) -> bool:
    if kind == "string":
        return pa.types.is_string(typ) or pa.types.is_large_string(typ)
    if kind == "integer":
        return pa.types.is_integer(typ)
    if kind == "numeric":
        return pa.types.is_integer(typ) or pa.types.is_floating(typ)
    raise AssertionError(kind)


def read_tracks(path: Path, scenario_id: str) -> _Tracks:
    """Read and check the track table of one scenario parquet."""
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise Argoverse2Error(f"{path}: not a readable parquet file ({e})") from e
    cols: dict[str, np.ndarray] = {}
    for name, kind in REQUIRED_COLUMNS.items():
        if name not in table.column_names:
            raise Argoverse2Error(
                f"{path}: missing column '{name}' (has {sorted(table.column_names)})"
            )
        col = table.column(name)
        if pa.types.is_dictionary(col.type):  # categorical strings written by pandas
            col = col.cast(col.type.value_type)
        if not _column_kind_ok(kind, col.type):
            raise Argoverse2Error(
                f"{path}: column '{name}' must be {kind}, got Arrow type {col.type}"
            )
        if col.null_count:
            row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
            raise Argoverse2Error(f"{path}: column '{name}' has a null value at row {row}")
        cols[name] = col.to_numpy()
    if table.num_rows == 0:
        raise Argoverse2Error(f"{path}: the table has no rows")

    tid = cols[COL_TRACK_ID].astype(str)
    for name in (COL_SCENARIO_ID, COL_FOCAL_TRACK_ID):
        values = np.unique(cols[name].astype(str))
        if len(values) != 1:
            raise Argoverse2Error(
                f"{path}: column '{name}' must be constant, got {values.tolist()}"
            )
    if str(cols[COL_SCENARIO_ID][0]) != scenario_id:
        raise Argoverse2Error(
            f"{path}: column '{COL_SCENARIO_ID}' is {str(cols[COL_SCENARIO_ID][0])!r}, "
            f"but the folder is {scenario_id!r}"
        )
    focal = str(cols[COL_FOCAL_TRACK_ID][0])

    ts = cols[COL_TIMESTEP].astype(np.int64)
    bad = (ts < 0) | (ts >= NUM_STEPS)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise Argoverse2Error(
            f"{path}: column '{COL_TIMESTEP}' has value {int(ts[i])} for track {str(tid[i])!r}, "
            f"outside [0, {NUM_STEPS})"
        )
    for name in (COL_X, COL_Y, COL_HEADING, COL_VX, COL_VY):
        v = cols[name].astype(np.float64)
        bad = ~(np.abs(v) <= MAX_ABS_VALUE)  # also NaN and inf
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            what = "non-finite" if not np.isfinite(v[i]) else "out-of-range"
            raise Argoverse2Error(
                f"{path}: column '{name}' has {what} value {v[i]} for track {str(tid[i])!r} "
                f"at timestep {int(ts[i])}"
            )
        cols[name] = v

    ids, inv = np.unique(tid, return_inverse=True)
    n = len(ids)
    flat = inv * NUM_STEPS + ts
    uniq, counts = np.unique(flat, return_counts=True)
    if (counts > 1).any():
        k = int(uniq[np.flatnonzero(counts > 1)[0]])
        raise Argoverse2Error(
            f"{path}: track {str(ids[k // NUM_STEPS])!r} has several rows at "
            f"'{COL_TIMESTEP}' {k % NUM_STEPS}"
        )

    otype = cols[COL_OBJECT_TYPE].astype(str)
    object_type: list[str] = []
    for i in range(n):
        types = np.unique(otype[inv == i])
        if len(types) != 1:
            raise Argoverse2Error(
                f"{path}: column '{COL_OBJECT_TYPE}' changes along track {str(ids[i])!r}: "
                f"{types.tolist()}"
            )
        if types[0] not in OBJECT_TYPES:
            raise Argoverse2Error(
                f"{path}: column '{COL_OBJECT_TYPE}' has unknown value {str(types[0])!r} for track "
                f"{str(ids[i])!r} (known: {sorted(OBJECT_TYPES)})"
            )
        object_type.append(str(types[0]))

    xy = np.zeros((n, NUM_STEPS, 2))
    yaw = np.zeros((n, NUM_STEPS))
    speed = np.zeros((n, NUM_STEPS))
    valid = np.zeros((n, NUM_STEPS), dtype=bool)
    # Mirror y-left -> y-right: y -> -y, yaw -> -yaw, v_y -> -v_y (|v| is unchanged).
    xy[inv, ts] = mirror_y(np.stack([cols[COL_X], cols[COL_Y]], -1))
    yaw[inv, ts] = -cols[COL_HEADING]
    speed[inv, ts] = np.hypot(cols[COL_VX], -cols[COL_VY])
    valid[inv, ts] = True
    return _Tracks([str(i) for i in ids], object_type, xy, yaw, speed, valid, focal)


def _agent_order(tracks: _Tracks, ego: int, t_now: int, max_agents: int | None) -> list[int]:
    """Ego first, then the others by distance to the ego at ``t_now`` (ties by track id).

    Each other track is measured at its valid step nearest to ``t_now`` (earlier step on ties).
    """
    steps = np.arange(NUM_STEPS)
    rank = np.abs(steps - t_now) * 2 + (steps > t_now)  # |t - t_now|, earlier step first
    gap = np.where(tracks.valid, rank, np.iinfo(np.int64).max)
    nearest = gap.argmin(-1)  # [N]
    pos = tracks.xy[np.arange(len(nearest)), nearest]  # [N, 2]
    dist = np.linalg.norm(pos - tracks.xy[ego, t_now], axis=-1)
    others = sorted(
        (i for i in range(len(tracks.track_id)) if i != ego),
        key=lambda i: (float(dist[i]), tracks.track_id[i]),
    )
    order = [ego, *others]
    return order if max_agents is None else order[:max_agents]


# ----------------------------------------------------------------------------- map
@dataclass(frozen=True)
class _Lanes:
    """Kept lanes of one map archive, in the project frame (float64 numpy)."""

    lane_id: list[int]
    centre: list[np.ndarray]  # each [P_l, 2]
    width: list[float]
    left: list[int]  # lane index or -1
    right: list[int]
    succ: list[list[int]]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _boundary(path: Path, lane: int, key: str, value) -> np.ndarray:
    """A boundary polyline as [K, 2] (source frame), checked."""
    if not isinstance(value, list) or len(value) < 2:
        raise Argoverse2Error(
            f"{path}: lane {lane}: field '{key}' must be a list of >= 2 points, got {value!r:.80}"
        )
    out = np.empty((len(value), 2))
    for k, p in enumerate(value):
        if not isinstance(p, dict) or not all(_is_number(p.get(c)) for c in (KEY_X, KEY_Y)):
            raise Argoverse2Error(
                f"{path}: lane {lane}: field '{key}' point {k} must have finite numbers "
                f"'{KEY_X}' and '{KEY_Y}', got {p!r:.80}"
            )
        out[k] = (p[KEY_X], p[KEY_Y])
    return out


def read_lanes(path: Path, *, lane_points: int | None, strict_lane_refs: bool) -> _Lanes:
    """Read and check the lane segments of one map archive."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise Argoverse2Error(
            f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}"
        ) from e
    except (UnicodeDecodeError, OSError) as e:
        raise Argoverse2Error(f"{path}: cannot read map JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get(KEY_LANE_SEGMENTS), dict):
        got = type(data.get(KEY_LANE_SEGMENTS) if isinstance(data, dict) else data).__name__
        raise Argoverse2Error(f"{path}: field '{KEY_LANE_SEGMENTS}' must be an object, got {got}")

    raw: dict[int, dict] = {}
    for key, seg in data[KEY_LANE_SEGMENTS].items():
        if not isinstance(seg, dict):
            raise Argoverse2Error(
                f"{path}: lane segment {key!r} must be an object, got {seg!r:.80}"
            )
        for k in REQUIRED_LANE_KEYS:
            if k not in seg:
                raise Argoverse2Error(f"{path}: lane segment {key!r} has no field '{k}'")
        lid = seg[KEY_LANE_ID]
        if not _is_int(lid) or str(lid) != str(key):
            raise Argoverse2Error(
                f"{path}: lane segment {key!r}: field '{KEY_LANE_ID}' must be the integer {key}, "
                f"got {lid!r}"
            )
        if seg[KEY_LANE_TYPE] not in LANE_TYPES:
            raise Argoverse2Error(
                f"{path}: lane {lid}: field '{KEY_LANE_TYPE}' has unknown value "
                f"{seg[KEY_LANE_TYPE]!r} (known: {list(LANE_TYPES)})"
            )
        for k in (KEY_LEFT_NEIGHBOR, KEY_RIGHT_NEIGHBOR):
            if seg[k] is not None and not _is_int(seg[k]):
                raise Argoverse2Error(
                    f"{path}: lane {lid}: field '{k}' must be an integer or null, got {seg[k]!r}"
                )
        for k in (KEY_SUCCESSORS, KEY_PREDECESSORS):
            refs = seg.get(k, [])
            if not isinstance(refs, list) or not all(_is_int(r) for r in refs):
                raise Argoverse2Error(
                    f"{path}: lane {lid}: field '{k}' must be a list of integers, got {refs!r:.80}"
                )
        raw[lid] = seg

    def resolve(lid: int, key: str, ref: int) -> int | None:
        """Lane id -> kept-lane index; None for a dropped lane (or a dangling one, if lenient)."""
        if ref not in raw:
            if strict_lane_refs:
                raise Argoverse2Error(
                    f"{path}: lane {lid}: field '{key}' refers to unknown lane id {ref}"
                )
            return None
        return index.get(ref)

    kept = sorted(lid for lid, seg in raw.items() if seg[KEY_LANE_TYPE] in KEPT_LANE_TYPES)
    index = {lid: i for i, lid in enumerate(kept)}
    lanes = _Lanes([], [], [], [], [], [])
    for lid, seg in raw.items():  # check references of dropped lanes too
        for k in (KEY_SUCCESSORS, KEY_PREDECESSORS):
            for ref in seg.get(k, []):
                resolve(lid, k, ref)
        for k in (KEY_LEFT_NEIGHBOR, KEY_RIGHT_NEIGHBOR):
            if seg[k] is not None:
                resolve(lid, k, seg[k])
    for lid in kept:
        seg = raw[lid]
        left = _boundary(path, lid, KEY_LEFT_BOUNDARY, seg[KEY_LEFT_BOUNDARY])
        right = _boundary(path, lid, KEY_RIGHT_BOUNDARY, seg[KEY_RIGHT_BOUNDARY])
        num = lane_points if lane_points is not None else max(len(left), len(right))
        centre, width = lane_centreline(left, right, num)
        if not width > 0.0:
            raise Argoverse2Error(
                f"{path}: lane {lid}: fields '{KEY_LEFT_BOUNDARY}' and '{KEY_RIGHT_BOUNDARY}' "
                f"coincide (width {width})"
            )
        neighbours = []
        for k in (KEY_LEFT_NEIGHBOR, KEY_RIGHT_NEIGHBOR):
            j = resolve(lid, k, seg[k]) if seg[k] is not None else None
            neighbours.append(-1 if j is None else j)
        succ = [resolve(lid, KEY_SUCCESSORS, r) for r in seg[KEY_SUCCESSORS]]
        lanes.lane_id.append(lid)
        # Mirroring y keeps the driver's left boundary/neighbour on the driver's left.
        lanes.centre.append(mirror_y(centre))
        lanes.width.append(width)
        lanes.left.append(neighbours[0])
        lanes.right.append(neighbours[1])
        lanes.succ.append([j for j in succ if j is not None])
    return lanes


# ----------------------------------------------------------------------------- public API
def load(
    scenario_dir: str | os.PathLike,
    *,
    ego: Ego | str = Ego.AV,
    dtype: torch.dtype = torch.float32,
    max_agents: int | None = None,
    t_now: int = T_NOW,
    lane_points: int | None = None,
    strict_lane_refs: bool = True,
) -> Scenario:
    """Load one AV2 scenario folder as a :class:`Scenario` with B = 1.

    Args:
        scenario_dir: ``<split>/<scenario_id>`` holding the parquet and the map JSON.
        ego: ``"av"`` puts the AV track at index 0, ``"focal"`` the focal track.
        dtype: float dtype of the float fields.
        max_agents: keep the ego plus the ``max_agents - 1`` tracks closest to it at ``t_now``;
            None keeps every track.
        t_now: index of "now" (default 49: 50 history steps). The ego must be valid there.
        lane_points: points per lane centreline; None uses, per lane, the larger point count
            of its two boundaries (rows are padded to the longest lane, see ``lane_valid``).
        strict_lane_refs: a neighbour / successor / predecessor id absent from the archive
            raises :class:`Argoverse2Error`; False drops such references instead.

    Shapes: N = tracks kept, T = 110, L = kept lanes (at least one padded slot), R = 1 (empty).
    """
    ego = Ego(ego)
    if max_agents is not None and (not _is_int(max_agents) or max_agents < 1):
        raise ValueError(f"max_agents must be a positive int or None, got {max_agents!r}")
    if not _is_int(t_now) or not 0 <= t_now < NUM_STEPS:
        raise ValueError(f"t_now must be an int in [0, {NUM_STEPS}), got {t_now!r}")
    if lane_points is not None and (not _is_int(lane_points) or lane_points < 2):
        raise ValueError(f"lane_points must be an int >= 2 or None, got {lane_points!r}")

    sid, parquet, archive = scenario_paths(scenario_dir)
    tracks = read_tracks(parquet, sid)
    ego_id = AV_TRACK_ID if ego is Ego.AV else tracks.focal_track_id
    if ego_id not in tracks.track_id:
        col = COL_TRACK_ID if ego is Ego.AV else COL_FOCAL_TRACK_ID
        raise Argoverse2Error(f"{parquet}: column '{col}': ego track {ego_id!r} has no rows")
    ego_idx = tracks.track_id.index(ego_id)
    if not tracks.valid[ego_idx, t_now]:
        raise Argoverse2Error(
            f"{parquet}: column '{COL_TIMESTEP}': ego track {ego_id!r} has no row at t_now={t_now}"
        )
    order = _agent_order(tracks, ego_idx, t_now, max_agents)
    lanes = read_lanes(archive, lane_points=lane_points, strict_lane_refs=strict_lane_refs)

    def f(a) -> torch.Tensor:
        return torch.as_tensor(np.asarray(a), dtype=dtype)

    types = [tracks.object_type[i] for i in order]
    agents = {
        "agent_xy": f(tracks.xy[order])[None],
        "agent_yaw": f(tracks.yaw[order])[None],
        "agent_speed": f(tracks.speed[order])[None],
        "agent_valid": torch.as_tensor(tracks.valid[order])[None],
        "agent_size": f([DEFAULT_SIZE[t] for t in types])[None],
        "agent_type": torch.tensor([[int(OBJECT_TYPES[t]) for t in types]], dtype=torch.long),
    }

    num_lanes = max(1, len(lanes.lane_id))
    num_points = max([2, *(len(c) for c in lanes.centre)])
    num_succ = max([1, *(len(s) for s in lanes.succ)])
    lane_xy = np.zeros((num_lanes, num_points, 2))
    lane_valid = np.zeros((num_lanes, num_points), dtype=bool)
    lane_width = np.zeros(num_lanes)
    lane_left = np.full(num_lanes, -1, dtype=np.int64)
    lane_right = np.full(num_lanes, -1, dtype=np.int64)
    lane_succ = np.full((num_lanes, num_succ), -1, dtype=np.int64)
    for i, centre in enumerate(lanes.centre):
        lane_xy[i, : len(centre)] = centre
        lane_valid[i, : len(centre)] = True
        lane_width[i] = lanes.width[i]
        lane_left[i] = lanes.left[i]
        lane_right[i] = lanes.right[i]
        lane_succ[i, : len(lanes.succ[i])] = lanes.succ[i]
    scenario = Scenario(
        **agents,
        lane_xy=f(lane_xy)[None],
        lane_valid=torch.as_tensor(lane_valid)[None],
        lane_width=f(lane_width)[None],
        lane_speed_limit=torch.zeros(1, num_lanes, dtype=dtype),
        lane_left=torch.as_tensor(lane_left)[None],
        lane_right=torch.as_tensor(lane_right)[None],
        lane_succ=torch.as_tensor(lane_succ)[None],
        region_box=torch.zeros(1, 1, 5, dtype=dtype),
        region_valid=torch.zeros(1, 1, dtype=torch.bool),
        dt=AV2_DT,
        t_now=t_now,
        scenario_id=(sid,),
    )
    try:
        return scenario.validate(source=str(scenario_dir))
    except Argoverse2Error:
        raise
    except ScenarioError as e:
        raise Argoverse2Error(str(e)) from e


def load_split(
    split_dir: str | os.PathLike,
    *,
    limit: int | None = None,
    ego: Ego | str = Ego.AV,
    dtype: torch.dtype = torch.float32,
    max_agents: int | None = None,
    t_now: int = T_NOW,
    lane_points: int | None = None,
    strict_lane_refs: bool = True,
) -> list[Scenario]:
    """Load the scenario folders of a split, sorted by name (the first ``limit`` of them).

    Each entry has B = 1; ``Scenario.stack`` batches them. Keywords are those of :func:`load`.
    """
    split = Path(split_dir)
    if not split.is_dir():
        raise Argoverse2Error(f"{split}: no such split folder")
    if limit is not None and (not _is_int(limit) or limit < 0):
        raise ValueError(f"limit must be a non-negative int or None, got {limit!r}")
    folders = sorted(p for p in split.iterdir() if p.is_dir())
    if not folders:
        raise Argoverse2Error(f"{split}: no scenario folders (expected <split>/<scenario_id>/)")
    folders = folders if limit is None else folders[:limit]
    return [
        load(
            p,
            ego=ego,
            dtype=dtype,
            max_agents=max_agents,
            t_now=t_now,
            lane_points=lane_points,
            strict_lane_refs=strict_lane_refs,
        )
        for p in folders
    ]
