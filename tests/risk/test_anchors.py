"""Anchors: grid anchors rolled out on the lane polylines, k-means prototypes, placement."""

from __future__ import annotations

import math

import pytest
import torch

from marl_edit.geometry import lanes as L
from marl_edit.risk import (
    GridAnchorConfig,
    Lateral,
    ego_futures,
    grid_anchors,
    kmeans,
    place_prototypes,
    virtual_lane_scenario,
)
from marl_edit.scenario import Scenario
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road

WIDTH = 4.0  # [m] lane width of straight_road


def names_index(anchors, name: str) -> int:
    return anchors.names.index(name)


def arc_road(radius: float = 150.0, n_lanes: int = 2, spacing: float = 1.0) -> dict:
    """Concentric arc lanes turning right (towards +y) from (0, 0) heading +x; lane 0 outermost
    on the driver's left, lane i at radius - i * WIDTH."""
    lanes, n_pts = [], int(0.5 * math.pi * radius / spacing) + 1
    for i in range(n_lanes):
        r = radius - i * WIDTH
        a = torch.linspace(0, 0.5 * math.pi, n_pts, dtype=torch.float64)
        # Centre of the turn at (0, radius); heading +x at a = 0, turning towards +y.
        lanes.append(torch.stack([r * torch.sin(a), radius - r * torch.cos(a)], -1))
    road = straight_road(n_lanes)
    road["lane_xy"] = torch.stack(lanes)[None]
    road["lane_valid"] = torch.ones(1, n_lanes, n_pts, dtype=torch.bool)
    return road


# ----------------------------------------------------------------------------- grid anchors
def test_grid_anchor_shapes_and_names():
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])
    a = grid_anchors(sc)
    assert a.state.shape == (1, 9, 51, 4)
    assert a.exists.shape == (1, 9) and bool(a.exists.all())
    assert a.names[0] == "keep:-4.0" and a.names[4] == "left:+0.0" and a.names[8] == "right:+2.0"
    assert a.horizon == 50 and a.num_anchors == 9 and a.dt == pytest.approx(0.1)
    start = sc.state_at(sc.t_now)[:, 0]
    assert torch.equal(a.state[:, :, 0], start[:, None].expand(1, 9, 4))
    assert a.boxes(sc.agent_size[:, 0]).shape == (1, 9, 51, 5)


def test_grid_anchors_follow_lanes_and_speed_profiles():
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])
    a = grid_anchors(sc, GridAnchorConfig(max_speed=25.0))
    st = a.state[0]
    y_end = {n: float(st[i, -1, 1]) for i, n in enumerate(a.names)}
    for acc in ("-4.0", "+0.0", "+2.0"):
        assert torch.allclose(st[names_index(a, f"keep:{acc}"), :, 1], torch.tensor(WIDTH))
        assert y_end[f"left:{acc}"] == pytest.approx(0.0, abs=0.1)  # lane_left (driver's left)
        assert y_end[f"right:{acc}"] == pytest.approx(2 * WIDTH, abs=0.1)
    k = torch.arange(51, dtype=torch.float32)
    brake = st[names_index(a, "keep:-4.0"), :, 3]
    assert torch.allclose(brake, (20.0 - 0.4 * k).clamp(min=0.0), atol=1e-4)
    hold = st[names_index(a, "keep:+0.0"), :, 3]
    assert torch.allclose(hold, torch.full_like(hold, 20.0))
    fast = st[names_index(a, "keep:+2.0"), :, 3]
    assert torch.allclose(fast, (20.0 + 0.2 * k).clamp(max=25.0), atol=1e-4)
    # Stopping keeps the car stopped (no reversing) and its position fixed.
    slow = grid_anchors(make_scenario([AgentSpec(0.0, WIDTH, speed=16.0)]))  # stops at k = 40
    st = slow.state[0, names_index(slow, "keep:-4.0")]
    assert bool((st[:, 3] >= 0).all()) and float(st[40, 3]) == pytest.approx(0.0, abs=1e-5)
    assert torch.allclose(st[41:, :2], st[40:41, :2].expand(10, 2))


def test_missing_neighbour_aims_off_the_road():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=20.0)])  # leftmost lane
    a = grid_anchors(sc)
    left = [i for i, n in enumerate(a.names) if n.startswith("left")]
    right = [i for i, n in enumerate(a.names) if n.startswith("right")]
    assert not bool(a.exists[0, left].any()) and bool(a.exists[0, right].all())
    # The virtual lane is one width further left (-y): the anchor heads off the road.
    assert float(a.state[0, left[1], -1, 1]) == pytest.approx(-WIDTH, abs=0.1)
    assert bool((a.target_lane[0, left] == sc.num_lanes + 0).all())


def test_virtual_lanes_are_shifted_copies():
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])
    v = virtual_lane_scenario(sc).validate()
    n = sc.num_lanes
    assert v.num_lanes == 3 * n
    assert torch.allclose(v.lane_xy[:, n : 2 * n, :, 1], sc.lane_xy[..., 1] - WIDTH)
    assert torch.allclose(v.lane_xy[:, 2 * n :, :, 1], sc.lane_xy[..., 1] + WIDTH)
    assert torch.equal(v.lane_xy[:, :n], sc.lane_xy)


def test_configurable_grid():
    cfg = GridAnchorConfig(
        lateral=(Lateral.KEEP, Lateral.RIGHT), accelerations=(-2.0, 0.0, 1.0, 3.0), horizon=20
    )
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=10.0)])
    a = grid_anchors(sc, cfg)
    assert a.state.shape == (1, 8, 21, 4) and len(a.names) == 8 == cfg.num_anchors
    with pytest.raises(ValueError, match="horizon"):
        GridAnchorConfig(horizon=0)
    with pytest.raises(ValueError, match="duplicates"):
        GridAnchorConfig(lateral=(Lateral.KEEP, Lateral.KEEP))


def test_keep_anchor_follows_curved_polyline():
    road = arc_road()
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=15.0)], road)
    a = grid_anchors(sc, GridAnchorConfig(accelerations=(0.0,)))
    geom = L.LaneGeometry.from_scenario(sc)
    keep = a.state[:, 0]  # [1, H + 1, 4]
    lane = torch.zeros(1, keep.shape[1], dtype=torch.long)
    _, lat, _ = L.project(geom, lane, keep[..., :2])
    assert float(lat.abs().max()) < 0.3  # stays on the lane's centreline while turning
    assert float(keep[0, -1, 2]) > 0.4  # and turns (75 m of a 150 m radius arc = 0.5 rad)
    # The right change ends near lane 1 (the inner lane).
    right = a.state[:, a.names.index("right:+0.0")]
    _, lat1, _ = L.project(geom, torch.ones_like(lane), right[..., :2])
    assert float(lat1[0, -1].abs()) < 0.3


def test_batched_grid_equals_one_by_one():
    scenes = [
        make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)]),
        make_scenario([AgentSpec(5.0, 0.0, speed=12.0), AgentSpec(30.0, 0.0)], straight_road(2)),
        make_scenario([AgentSpec(0.0, 0.0, speed=15.0)], arc_road()),
    ]
    batch = grid_anchors(Scenario.stack(scenes))
    for i, sc in enumerate(scenes):
        one = grid_anchors(sc)
        assert torch.allclose(batch.state[i], one.state[0], atol=1e-4)
        assert torch.equal(batch.exists[i], one.exists[0])


def test_av_must_be_valid_at_t_now():
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])
    valid = sc.agent_valid.clone()
    valid[:, 0, sc.t_now] = False
    with pytest.raises(ValueError, match="not valid at t_now"):
        grid_anchors(sc.replace(agent_valid=valid))
    with pytest.raises(ValueError, match="not valid at t_now"):
        place_prototypes(torch.zeros(1, 5, 2), sc.replace(agent_valid=valid))


def test_grid_deterministic():
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])
    assert torch.equal(grid_anchors(sc).state, grid_anchors(sc).state)


# --------------------------------------------------------------------------- clustered anchors
def families(n_per: int = 40, h: int = 30, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Three well-separated families of ego-frame futures: straight, curve left, curve right,
    with random speed (15-20 m/s) and small noise. Returns (futures [S, H, 3], family [S])."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, h + 1, dtype=torch.float64) * 0.1
    out, fam = [], []
    for f, curv in enumerate((0.0, -0.03, 0.03)):  # yaw rate sign: left is -y in y-right frame
        v = 15.0 + 5.0 * torch.rand(n_per, 1, generator=g, dtype=torch.float64)
        yaw = curv * v * t  # [n, H]
        s = v * t
        x = s * torch.cos(yaw)
        y = s * torch.sin(yaw) + 0.05 * torch.randn(n_per, h, generator=g, dtype=torch.float64)
        out.append(torch.stack([x, y, yaw], -1))
        fam += [f] * n_per
    return torch.cat(out).float(), torch.tensor(fam)


def test_kmeans_recovers_three_families():
    fut, fam = families()
    res = kmeans(fut, 3, seed=0)
    assert res.centers.shape == (3, 30, 3)
    for f in range(3):
        labels = res.labels[fam == f]
        assert bool((labels == labels[0]).all())  # each family is one cluster
    assert len(set(int(res.labels[fam == f][0]) for f in range(3))) == 3
    assert sorted(res.counts.tolist()) == [40, 40, 40]
    # The prototypes end left, straight and right (y < 0 is the driver's left).
    ends = sorted(float(c[-1, 1]) for c in res.centers)
    assert ends[0] < -5 and abs(ends[1]) < 0.5 and ends[2] > 5


def test_kmeans_seeded_and_generator():
    fut, _ = families(seed=1)
    a = kmeans(fut, 9, generator=torch.Generator().manual_seed(3))
    b = kmeans(fut, 9, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.centers, b.centers) and torch.equal(a.labels, b.labels)
    assert a.centers.shape == (9, 30, 3) and int(a.counts.sum()) == 120
    assert bool((a.counts > 0).all())
    with pytest.raises(ValueError, match="at least"):
        kmeans(fut[:5], 9)
    with pytest.raises(ValueError, match="shape"):
        kmeans(fut[..., 0], 3)


def test_kmeans_valid_mask_and_xy_only():
    fut, fam = families()
    valid = fam != 2
    res = kmeans(fut[..., :2], 2, valid=valid)
    assert res.centers.shape == (2, 30, 2) and int(res.counts.sum()) == int(valid.sum())


def test_ego_futures_and_placement_round_trip():
    yaw = 0.3
    av = AgentSpec(3.0, 4.0, yaw=yaw, speed=12.0, accel=1.0)
    sc = make_scenario([av], steps=61, t_now=10, dtype=torch.float64)
    fut, valid = ego_futures(sc, 50)
    assert fut.shape == (1, 50, 3) and bool(valid.all())
    # In the AV's frame the track is straight ahead.
    assert torch.allclose(fut[0, :, 1], torch.zeros(50, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(fut[0, :, 2], torch.zeros(50, dtype=torch.float64), atol=1e-9)
    for proto in (fut[0, :, :2], fut[0]):  # heading from the path, and from the yaw channel
        a = place_prototypes(proto[None], sc)
        assert a.state.shape == (1, 1, 51, 4)
        logged = sc.agent_xy[0, 0, 10:61]
        assert torch.allclose(a.state[0, 0, :, :2], logged, atol=1e-9)
        assert torch.allclose(a.state[0, 0, :, 2], torch.full((51,), yaw, dtype=torch.float64))
        # Speeds from displacements: the mean speed over each step.
        v_mid = 0.5 * (sc.agent_speed[0, 0, 10:60] + sc.agent_speed[0, 0, 11:61])
        assert torch.allclose(a.state[0, 0, 1:, 3], v_mid, atol=1e-6)
    with pytest.raises(ValueError, match="past the last step"):
        ego_futures(sc, 51)


def test_place_prototypes_holds_heading_when_stopped():
    sc = make_scenario([AgentSpec(0.0, 4.0, yaw=0.5, speed=0.0)])
    proto = torch.zeros(2, 10, 2)
    proto[1, :5, 0] = torch.arange(1, 6) * 1.0  # moves 5 m, then stays
    proto[1, 5:, 0] = 5.0
    a = place_prototypes(proto, sc, names=("stay", "go"))
    assert torch.allclose(a.state[0, :, :, 2], torch.full((2, 11), 0.5))
    assert a.names == ("stay", "go") and bool(a.exists.all())
    with pytest.raises(ValueError, match="names"):
        place_prototypes(proto, sc, names=("one",))
