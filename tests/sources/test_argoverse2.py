"""Argoverse 2 loader on a hand-built micro-scene written in the public AV2 schema.

Scene (source frame, y-left), all lanes heading +x:
- lane 10: y in [-1.75, 1.75], x in [0, 50] (boundaries with different point counts);
- lane 20: its left neighbour, y in [1.75, 5.25], x in [0, 50];
- lane 30: successor of lane 10, x in [50, 100];
- lane 40: a BIKE lane on lane 10's right (dropped).
Tracks: "AV" on lane 10 at 10 m/s, focal "F" on lane 20, pedestrian "P" standing at (30, 8),
"M" a car that appears at timestep 60 on lane 30.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from marl_edit.errors import MarlEditError
from marl_edit.scenario import AgentType, Scenario, ScenarioError
from marl_edit.sources import argoverse2 as av2
from marl_edit.sources.argoverse2 import Argoverse2Error

SID = "0a1b2c3d-0000-4000-8000-000000000001"
HEADING_F = 0.2  # [rad] focal heading, source frame


def _pts(xs, y):
    return [{"x": float(x), "y": float(y), "z": 0.0} for x in xs]


def _lane(
    lid,
    lane_type,
    x0,
    x1,
    y_right,
    y_left,
    *,
    left=None,
    right=None,
    succ=(),
    pred=(),
    n_left=2,
    n_right=2,
):
    return {
        "id": lid,
        "is_intersection": False,
        "lane_type": lane_type,
        "left_lane_boundary": _pts(np.linspace(x0, x1, n_left), y_left),
        "right_lane_boundary": _pts(np.linspace(x0, x1, n_right), y_right),
        "left_lane_mark_type": "DASHED_WHITE",
        "right_lane_mark_type": "SOLID_WHITE",
        "left_neighbor_id": left,
        "right_neighbor_id": right,
        "predecessors": list(pred),
        "successors": list(succ),
    }


def make_map() -> dict:
    lanes = [
        _lane(10, "VEHICLE", 0, 50, -1.75, 1.75, left=20, right=40, succ=[30], n_left=3, n_right=6),
        _lane(20, "VEHICLE", 0, 50, 1.75, 5.25, right=10),
        _lane(30, "BUS", 50, 100, -1.75, 1.75, pred=[10]),
        _lane(40, "BIKE", 0, 50, -3.25, -1.75, left=10),
    ]
    return {
        "lane_segments": {str(ln["id"]): ln for ln in lanes},
        "drivable_areas": {"1": {"id": 1, "area_boundary": _pts([0, 100, 100, 0], -5.0)}},
        "pedestrian_crossings": {},
    }


def make_rows() -> dict[str, list]:
    rows: dict[str, list] = {
        k: []
        for k in (
            "observed",
            "track_id",
            "object_type",
            "object_category",
            "timestep",
            "position_x",
            "position_y",
            "heading",
            "velocity_x",
            "velocity_y",
            "scenario_id",
            "start_timestamp",
            "end_timestamp",
            "num_timestamps",
            "focal_track_id",
            "city",
        )
    }

    def add(track, otype, cat, t, x, y, heading, vx, vy):
        for k, v in zip(
            (
                "observed",
                "track_id",
                "object_type",
                "object_category",
                "timestep",
                "position_x",
                "position_y",
                "heading",
                "velocity_x",
                "velocity_y",
            ),
            (t < 50, track, otype, cat, t, x, y, heading, vx, vy),
            strict=True,
        ):
            rows[k].append(v)

    for t in range(110):
        add("AV", "vehicle", 1, t, 1.0 * t, 0.0, 0.0, 10.0, 0.0)
        c, s = math.cos(HEADING_F), math.sin(HEADING_F)
        add("F", "vehicle", 3, t, 5.0 + 0.8 * t, 3.5 + 0.1 * t, HEADING_F, 8 * c, 8 * s)
        add("P", "pedestrian", 2, t, 30.0, 8.0, 1.5, 0.0, 0.0)
        if t >= 60:
            add("M", "vehicle", 0, t, 60.0 + 0.5 * (t - 60), 0.0, 0.0, 5.0, 0.0)
    n = len(rows["track_id"])
    rows["scenario_id"] = [SID] * n
    rows["start_timestamp"] = [0] * n
    rows["end_timestamp"] = [10_900_000_000] * n
    rows["num_timestamps"] = [110] * n
    rows["focal_track_id"] = ["F"] * n
    rows["city"] = ["pittsburgh"] * n
    return rows


def write_scenario(root: Path, *, rows=None, lane_map=None, sid=SID, map_text=None) -> Path:
    folder = root / sid
    folder.mkdir(parents=True)
    rows = make_rows() if rows is None else rows
    if rows is not False:
        table = pa.table(rows) if isinstance(rows, dict) else rows
        pq.write_table(table, folder / f"scenario_{sid}.parquet")
    if map_text is not None:
        (folder / f"log_map_archive_{sid}.json").write_text(map_text)
    elif lane_map is not False:
        with open(folder / f"log_map_archive_{sid}.json", "w") as f:
            json.dump(make_map() if lane_map is None else lane_map, f)
    return folder


@pytest.fixture
def scene(tmp_path):
    return write_scenario(tmp_path)


# ----------------------------------------------------------------------------- happy path
def test_shapes_and_metadata(scene):
    s = av2.load(scene)
    assert s.batch_size == 1 and s.num_agents == 4 and s.num_steps == 110
    assert s.t_now == 49 and s.dt == pytest.approx(0.1) and s.scenario_id == (SID,)
    assert s.agent_xy.dtype == torch.float32 and s.agent_type.dtype == torch.long
    assert s.num_lanes == 3  # the BIKE lane is dropped
    assert s.region_valid.shape == (1, 1) and not s.region_valid.any()
    assert (s.lane_speed_limit == 0).all()
    s.validate()
    assert av2.load(scene, dtype=torch.float64).agent_xy.dtype == torch.float64


def test_agent_order_types_sizes_validity(scene):
    s = av2.load(scene)
    # At t_now = 49: AV at (49, 0); F at (44.2, 8.4) -> 9.7 m; P at (30, 8) -> 20.6 m;
    # M is first valid at t = 60, (60, 0) -> 11 m.
    xy0 = s.agent_xy[0, 0, 49]
    assert torch.allclose(xy0, torch.tensor([49.0, 0.0]))
    types = s.agent_type[0].tolist()
    assert types == [AgentType.CAR, AgentType.CAR, AgentType.CAR, AgentType.PEDESTRIAN]
    assert torch.allclose(s.agent_size[0, 0], torch.tensor([4.5, 2.0]))
    assert torch.allclose(s.agent_size[0, 3], torch.tensor([0.5, 0.5]))
    # Agent 2 is the mid-way track M: valid exactly from t = 60 on, zero-filled before.
    valid = s.agent_valid[0, 2]
    assert not valid[:60].any() and valid[60:].all()
    assert (s.agent_xy[0, 2, :60] == 0).all() and (s.agent_speed[0, 2, :60] == 0).all()
    assert torch.allclose(s.agent_xy[0, 2, 60], torch.tensor([60.0, 0.0]))
    # Future rows count as valid (observed only marks the history).
    assert s.agent_valid[0, :2].all()
    assert torch.allclose(s.agent_speed[0, 0], torch.full((110,), 10.0))
    assert torch.allclose(s.agent_speed[0, 1], torch.full((110,), 8.0))


def test_frame_is_mirrored(scene):
    s = av2.load(scene, ego="focal")
    # Focal: source y = 3.5 + 0.1 t, heading +0.2 -> y = -(3.5 + 0.1 t), yaw = -0.2.
    t = torch.arange(110, dtype=torch.float32)
    assert torch.allclose(s.agent_xy[0, 0, :, 1], -(3.5 + 0.1 * t), atol=1e-5)
    assert torch.allclose(s.agent_yaw[0, 0], torch.full((110,), -HEADING_F))
    # The velocity recovered from speed and yaw points along the mirrored path (dy/dt < 0).
    v = s.velocity[0, 0, 49]
    assert v[0] > 0 and v[1] < 0
    assert torch.allclose(v, 8 * torch.tensor([math.cos(HEADING_F), -math.sin(HEADING_F)]))


def test_lanes_centreline_width_and_graph(scene):
    s = av2.load(scene)
    # Sorted by id: 10 -> 0, 20 -> 1, 30 -> 2.
    pts = s.lane_valid[0].sum(-1).tolist()
    assert pts == [6, 2, 2]  # the larger boundary point count per lane
    c0 = s.lane_xy[0, 0, :6]
    assert torch.allclose(c0[:, 0], torch.linspace(0, 50, 6))
    assert torch.allclose(c0[:, 1], torch.zeros(6))
    assert torch.allclose(s.lane_xy[0, 1, :2, 1], torch.full((2,), -3.5))  # mirrored
    assert torch.allclose(s.lane_width[0], torch.full((3,), 3.5))
    assert (s.lane_xy[0, 1:, 2:] == 0).all()  # padding is zero-filled
    assert s.lane_left[0].tolist() == [1, -1, -1]
    assert s.lane_right[0].tolist() == [-1, 0, -1]  # 10's right neighbour is the dropped BIKE
    assert s.lane_succ[0].tolist() == [[2], [-1], [-1]]
    # Driver's left in the y-right frame is heading - 90 deg = (sin yaw, -cos yaw) = (0, -1):
    # the left neighbour must lie on that side of lane 10.
    offset = s.lane_xy[0, 1, 0] - s.lane_xy[0, 0, 0]
    assert float(offset @ torch.tensor([0.0, -1.0])) > 0


def test_lane_points_fixed(scene):
    s = av2.load(scene, lane_points=11)
    assert s.lane_valid[0].all() and s.lane_xy.shape == (1, 3, 11, 2)
    assert torch.allclose(s.lane_xy[0, 2, :, 0], torch.linspace(50, 100, 11))


def test_ego_focal(scene):
    s = av2.load(scene, ego="focal")
    assert torch.allclose(s.agent_xy[0, 0, 0], torch.tensor([5.0, -3.5]))
    # Others by distance to F at t_now = (44.2, -8.4): AV (49, 0) 9.7 m, P (30, -8) 14.2 m,
    # M (60, 0) 17.9 m.
    assert torch.allclose(s.agent_xy[0, 1, 49], torch.tensor([49.0, 0.0]))
    assert s.agent_type[0, 2] == AgentType.PEDESTRIAN
    assert not s.agent_valid[0, 3, :60].any()
    s.validate()


def test_max_agents(scene):
    s = av2.load(scene, max_agents=2)
    assert s.num_agents == 2
    assert torch.allclose(s.agent_xy[0, 1, 49], torch.tensor([44.2, -8.4]))  # F, the closest
    assert av2.load(scene, max_agents=1).num_agents == 1
    assert av2.load(scene, max_agents=50).num_agents == 4
    with pytest.raises(ValueError, match="max_agents"):
        av2.load(scene, max_agents=0)


def test_bad_arguments(scene):
    with pytest.raises(ValueError):
        av2.load(scene, ego="pedestrian")
    with pytest.raises(ValueError, match="t_now"):
        av2.load(scene, t_now=110)


def test_load_split_sorted_and_limit(tmp_path):
    for sid in ("c-scene", "a-scene", "b-scene"):
        rows = make_rows()
        rows["scenario_id"] = [sid] * len(rows["scenario_id"])
        write_scenario(tmp_path, rows=rows, sid=sid)
    (tmp_path / "README.txt").write_text("not a scenario")
    out = av2.load_split(tmp_path)
    assert [s.scenario_id for s in out] == [("a-scene",), ("b-scene",), ("c-scene",)]
    out = av2.load_split(tmp_path, limit=2, max_agents=3)
    assert len(out) == 2 and out[0].num_agents == 3
    batch = Scenario.stack(out)
    assert batch.batch_size == 2 and batch.scenario_id == ("a-scene", "b-scene")
    with pytest.raises(Argoverse2Error, match="no such split"):
        av2.load_split(tmp_path / "nope")


def test_dictionary_encoded_strings(tmp_path):
    rows = make_rows()
    table = pa.table(
        {
            k: pa.array(v).dictionary_encode() if isinstance(v[0], str) else v
            for k, v in rows.items()
        }
    )
    assert pa.types.is_dictionary(table.schema.field("track_id").type)
    s = av2.load(write_scenario(tmp_path, rows=table))
    assert s.num_agents == 4 and s.agent_type[0, 3] == AgentType.PEDESTRIAN


REAL_SPLIT = Path(
    os.environ.get(
        "MARL_EDIT_AV2_SPLIT", Path(__file__).parents[3] / "shared" / "data" / "argoverse2" / "val"
    )
)


@pytest.mark.skipif(
    not REAL_SPLIT.is_dir(), reason=f"no AV2 split at {REAL_SPLIT} (set MARL_EDIT_AV2_SPLIT)"
)
def test_real_split_loads():
    for s in av2.load_split(REAL_SPLIT, limit=3):
        assert s.num_steps == av2.NUM_STEPS and s.agent_valid[0, 0, s.t_now]


# ----------------------------------------------------------------------------- errors
def test_error_is_a_scenario_error():
    assert issubclass(Argoverse2Error, ScenarioError)


def test_missing_files(tmp_path):
    folder = write_scenario(tmp_path / "a", rows=False)
    with pytest.raises(Argoverse2Error, match=r"scenario_.*\.parquet: missing file"):
        av2.load(folder)
    folder = write_scenario(tmp_path / "b", lane_map=False)
    with pytest.raises(Argoverse2Error, match=r"log_map_archive_.*\.json: missing file"):
        av2.load(folder)
    with pytest.raises(Argoverse2Error, match="no such scenario folder"):
        av2.load(tmp_path / "c")


def test_missing_column(tmp_path):
    rows = make_rows()
    del rows["heading"]
    with pytest.raises(Argoverse2Error, match=r"\.parquet: missing column 'heading'"):
        av2.load(write_scenario(tmp_path, rows=rows))


def test_non_numeric_column(tmp_path):
    rows = make_rows()
    rows["position_x"] = [str(v) for v in rows["position_x"]]
    with pytest.raises(Argoverse2Error, match=r"\.parquet: column 'position_x' must be numeric"):
        av2.load(write_scenario(tmp_path, rows=rows))


def test_wrong_dtype_columns(tmp_path):
    rows = make_rows()
    rows["timestep"] = [float(t) for t in rows["timestep"]]
    with pytest.raises(Argoverse2Error, match="column 'timestep' must be integer.*double"):
        av2.load(write_scenario(tmp_path / "a", rows=rows))
    rows = make_rows()
    rows["track_id"] = list(range(len(rows["track_id"])))
    with pytest.raises(Argoverse2Error, match="column 'track_id' must be string"):
        av2.load(write_scenario(tmp_path / "b", rows=rows))


def test_bad_values_name_the_track(tmp_path):
    rows = make_rows()
    i = rows["track_id"].index("P")
    rows["position_y"][i] = float("nan")
    msg = "'position_y' has non-finite value nan for track 'P'"
    with pytest.raises(Argoverse2Error, match=msg):
        av2.load(write_scenario(tmp_path / "a", rows=rows))
    rows = make_rows()
    rows["timestep"][i] = 200
    with pytest.raises(Argoverse2Error, match="column 'timestep' has value 200 for track 'P'"):
        av2.load(write_scenario(tmp_path / "b", rows=rows))
    rows = make_rows()
    rows["object_type"][i] = "cyclist"
    with pytest.raises(Argoverse2Error, match="'object_type' changes along track 'P'"):
        av2.load(write_scenario(tmp_path / "c1", rows=rows))
    rows = make_rows()
    rows["object_type"] = [
        "spaceship" if t == "P" else o
        for t, o in zip(rows["track_id"], rows["object_type"], strict=True)
    ]
    with pytest.raises(Argoverse2Error, match="unknown value 'spaceship' for track 'P'"):
        av2.load(write_scenario(tmp_path / "c2", rows=rows))
    rows = make_rows()
    rows["timestep"][i] = 1  # P now has two rows at timestep 1
    with pytest.raises(Argoverse2Error, match="track 'P' has several rows at 'timestep' 1"):
        av2.load(write_scenario(tmp_path / "d", rows=rows))
    rows = make_rows()
    table = pa.table(rows)
    pos = table.column_names.index("heading")
    heading = pa.array([None] + rows["heading"][1:], type=pa.float64())
    table = table.set_column(pos, "heading", heading)
    with pytest.raises(Argoverse2Error, match="column 'heading' has a null value at row 0"):
        av2.load(write_scenario(tmp_path / "e", rows=table))


def test_ego_track_missing(tmp_path):
    rows = make_rows()
    keep = [i for i, t in enumerate(rows["track_id"]) if t != "AV"]
    rows = {k: [v[i] for i in keep] for k, v in rows.items()}
    folder = write_scenario(tmp_path / "a", rows=rows)
    with pytest.raises(Argoverse2Error, match="ego track 'AV' has no rows"):
        av2.load(folder)
    assert av2.load(folder, ego="focal").num_agents == 3
    # The mid-way track as focal is not valid at t_now.
    rows = make_rows()
    rows["focal_track_id"] = ["M"] * len(rows["focal_track_id"])
    with pytest.raises(Argoverse2Error, match="ego track 'M' has no row at t_now=49"):
        av2.load(write_scenario(tmp_path / "b", rows=rows), ego="focal")


def test_scenario_id_mismatch(tmp_path):
    rows = make_rows()
    rows["scenario_id"] = ["other"] * len(rows["scenario_id"])
    with pytest.raises(Argoverse2Error, match="column 'scenario_id' is 'other'"):
        av2.load(write_scenario(tmp_path, rows=rows))


def test_unreadable_parquet(tmp_path):
    folder = write_scenario(tmp_path)
    (folder / f"scenario_{SID}.parquet").write_bytes(b"not parquet")
    with pytest.raises(Argoverse2Error, match="not a readable parquet file"):
        av2.load(folder)


def test_unknown_lane_reference(tmp_path):
    lane_map = make_map()
    lane_map["lane_segments"]["10"]["successors"] = [30, 999]
    folder = write_scenario(tmp_path, lane_map=lane_map)
    with pytest.raises(
        Argoverse2Error,
        match=r"\.json: lane 10: field 'successors' refers to "
        r"unknown lane id 999",
    ):
        av2.load(folder)
    s = av2.load(folder, strict_lane_refs=False)  # lenient mode drops the dangling reference
    assert s.lane_succ[0, 0].tolist() == [2]
    lane_map = make_map()
    lane_map["lane_segments"]["20"]["right_neighbor_id"] = 77
    with pytest.raises(
        Argoverse2Error, match="lane 20: field 'right_neighbor_id' refers to unknown lane id 77"
    ):
        av2.load(write_scenario(tmp_path / "b", lane_map=lane_map))


def test_malformed_json(tmp_path):
    folder = write_scenario(tmp_path, map_text='{"lane_segments": {"10": ')
    with pytest.raises(Argoverse2Error, match=r"\.json: malformed JSON at line 1"):
        av2.load(folder)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m.pop("lane_segments"), "field 'lane_segments' must be an object"),
        (lambda m: m["lane_segments"]["10"].pop("successors"), "'10' has no field 'successors'"),
        (lambda m: m["lane_segments"]["10"].update(id=11), "field 'id' must be the integer 10"),
        (lambda m: m["lane_segments"]["10"].update(lane_type="TRAM"), "unknown value 'TRAM'"),
        (
            lambda m: m["lane_segments"]["10"].update(left_neighbor_id="20"),
            "lane 10: field 'left_neighbor_id' must be an integer or null",
        ),
        (
            lambda m: m["lane_segments"]["10"].update(successors=30),
            "lane 10: field 'successors' must be a list of integers",
        ),
        (
            lambda m: m["lane_segments"]["20"]["left_lane_boundary"][1].pop("y"),
            "lane 20: field 'left_lane_boundary' point 1 must have finite numbers",
        ),
        (
            lambda m: m["lane_segments"]["20"]["left_lane_boundary"][1].update(x="1.0"),
            "lane 20: field 'left_lane_boundary' point 1",
        ),
        (
            lambda m: m["lane_segments"]["20"].update(right_lane_boundary=[]),
            "lane 20: field 'right_lane_boundary' must be a list of >= 2 points",
        ),
        (
            lambda m: m["lane_segments"]["20"].update(
                right_lane_boundary=m["lane_segments"]["20"]["left_lane_boundary"]
            ),
            "lane 20: .* coincide",
        ),
    ],
)
def test_malformed_map_fields(tmp_path, edit, match):
    lane_map = make_map()
    edit(lane_map)
    with pytest.raises(Argoverse2Error, match=match):
        av2.load(write_scenario(tmp_path, lane_map=lane_map))


# ----------------------------------------------------------------------------- geometry
def test_resample_polyline_equal_arc_length():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])  # length 4
    out = av2.resample_polyline(pts, 5)
    assert np.allclose(out, [[0, 0], [1, 0], [1, 1], [1, 2], [1, 3]])
    assert np.allclose(av2.resample_polyline(np.zeros((3, 2)), 4), 0)


def test_lane_centreline_mixed_point_counts():
    left = np.array([[0.0, 2.0], [10.0, 2.0]])
    right = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])
    centre, width = av2.lane_centreline(left, right, 3)
    assert np.allclose(centre, [[0, 1], [5, 1], [10, 1]]) and width == pytest.approx(2.0)


# ----------------------------------------------------------------------------- careless inputs
def test_out_of_range_values_and_wrong_paths(tmp_path):
    rows = make_rows()
    rows["velocity_x"][rows["track_id"].index("F")] = 1e300
    with pytest.raises(Argoverse2Error, match="'velocity_x' has out-of-range value 1e\\+300"):
        av2.load(write_scenario(tmp_path / "a", rows=rows))
    scene = write_scenario(tmp_path / "b")
    parquet = scene / f"scenario_{SID}.parquet"
    with pytest.raises(Argoverse2Error, match=f"{parquet.name}: is a file; expected a scenario"):
        av2.load(parquet)
    with pytest.raises(Argoverse2Error, match="nowhere: no such scenario folder"):
        av2.load(tmp_path / "nowhere")
    empty = write_scenario(tmp_path / "c", rows=False)
    (empty / f"scenario_{SID}.parquet").write_bytes(b"")
    with pytest.raises(Argoverse2Error, match="not a readable parquet file"):
        av2.load(empty)
    assert issubclass(Argoverse2Error, MarlEditError)


def test_dataset_build_from_scenario_folders(tmp_path):
    """The dataset builder takes AV2 split folders or scenario folders; a folder source is
    hashed over its files, so an edited map is a cache miss."""
    from marl_edit.sources import dataset as D

    scene = write_scenario(tmp_path / "val")
    window = D.WindowConfig(history_steps=10, future_steps=20, stride=40)
    ds, hit = D.build(
        [tmp_path / "val"], tmp_path / "ds", split=D.Split.TRAIN, window=window, loader="argoverse2"
    )
    assert not hit and len(ds) > 0 and ds.manifest["sources"][0]["path"] == str(scene)
    ds2, hit = D.build(
        [scene], tmp_path / "ds", split=D.Split.TRAIN, window=window, loader="argoverse2"
    )
    assert hit and ds2.manifest == ds.manifest
    archive = scene / f"log_map_archive_{SID}.json"
    archive.write_text(archive.read_text() + " ")
    _, hit = D.build(
        [scene], tmp_path / "ds", split=D.Split.TRAIN, window=window, loader="argoverse2"
    )
    assert not hit
