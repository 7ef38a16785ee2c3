"""Drivable area from the lanes' real extent: per-point (left, right) half-widths and open ends."""

from __future__ import annotations

import torch

from marl_edit.geometry import lanes as L
from marl_edit.geometry.boxes import box_corners
from marl_edit.scenario import Scenario
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road


def one_lane(xy, half=None, lane_open=None, width=4.0) -> L.LaneGeometry:
    xy = torch.tensor(xy, dtype=torch.float64)[None, None]
    valid = torch.ones(xy.shape[:3], dtype=torch.bool)
    w = torch.full((1, 1), width, dtype=torch.float64)
    h = None if half is None else torch.tensor(half, dtype=torch.float64)[None, None]
    o = None if lane_open is None else torch.tensor([[lane_open]])
    return L.LaneGeometry.from_lanes(xy, valid, w, h, o)


def on(geom, pts, margin=0.0):
    return L.on_road(geom, torch.tensor(pts, dtype=torch.float64)[None], margin)[0].tolist()


def test_narrowing_lane_follows_its_bounds():
    # 4 m wide at x = 0 and 10, narrowing linearly to 2 m at x = 20
    g = one_lane([[0, 0], [10, 0], [20, 0]], half=[[2, 2], [2, 2], [1, 1]])
    assert not g.uniform
    # at x = 15 the half-width is 1.5: lat 1.4 on, 1.6 off (both sides)
    assert on(g, [[15, 1.4], [15, 1.6], [15, -1.4], [15, -1.6], [5, 1.9]]) == [
        True,
        False,
        True,
        False,
        True,
    ]


def test_asymmetric_sides():
    # left (towards -lat = -y on a lane heading +x) 1 m, right (+y) 3 m
    g = one_lane([[0, 0], [10, 0]], half=[[1, 3], [1, 3]])
    assert on(g, [[5, -0.9], [5, -1.1], [5, 2.9], [5, 3.1]]) == [True, False, True, False]


def test_constant_half_widths_are_the_old_strip():
    g_old = one_lane([[0, 0], [10, 0], [20, 5]])
    g_new = one_lane([[0, 0], [10, 0], [20, 5]], half=[[2, 2]] * 3)
    assert g_old.uniform and g_new.uniform
    pts = torch.rand(1, 500, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    pts = pts * torch.tensor([30.0, 14.0], dtype=torch.float64) - torch.tensor([5.0, 5.0])
    old = L.on_road(g_old, pts, 0.3)
    assert torch.equal(old, L.on_road(g_new, pts, 0.3))
    # and the general path (non-uniform code) agrees on a uniform lane
    g_gen = one_lane([[0, 0], [10, 0], [20, 5]], half=[[2, 2], [2, 2], [2, 2.0 + 1e-12]])
    assert not g_gen.uniform
    assert torch.equal(old, L.on_road(g_gen, pts, 0.3))


def test_open_end_runs_on():
    closed = one_lane([[0, 0], [10, 0]], lane_open=[False, False])
    opened = one_lane([[0, 0], [10, 0]], lane_open=[True, True])
    pts = [[12, 0], [-3, 0], [10 + L.OPEN_END_RUNOUT + 0.5, 0], [12, 2.5]]
    assert on(closed, pts) == [False, False, False, False]
    assert on(opened, pts) == [True, True, False, False]


def test_straight_fast_path_matches_on_road_with_real_extent():
    g = one_lane([[0, 0], [30, 0]], half=[[1, 2], [2, 1]], lane_open=[False, True])
    gen = torch.Generator().manual_seed(1)
    box = torch.cat(
        [
            torch.rand(1, 300, 2, generator=gen, dtype=torch.float64) * 50 - 10,
            torch.rand(1, 300, 1, generator=gen, dtype=torch.float64) * 6.3,
            torch.full((1, 300, 2), 1.0, dtype=torch.float64),
        ],
        -1,
    )
    ref = ~L.on_road(g, box_corners(box).reshape(1, -1, 2), 0.5).view(1, 300, 4).all(-1)
    got = L.boxes_off_road(g, box, 0.5)
    assert torch.equal(got, ref)
    assert 0 < int(got.sum()) < 300


def test_scenario_default_and_replaced_lanes():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=10.0)], straight_road(2, width=3.0))
    assert torch.equal(sc.lane_half_width, torch.full((1, 2, 2, 2), 1.5))
    assert not sc.lane_open.any()
    # a new lane set (here 3 lanes) without its own extent gets its width's strips
    road = straight_road(3, width=5.0)
    sc3 = sc.replace(
        **{k: road[k].float() if road[k].is_floating_point() else road[k] for k in road}
    )
    assert sc3.lane_half_width.shape == (1, 3, 2, 2) and float(sc3.lane_half_width.max()) == 2.5
    assert sc3.lane_open.shape == (1, 3, 2)
    sc3.validate()
    stacked = Scenario.stack([sc, sc3])
    assert stacked.lane_half_width.shape == (2, 3, 2, 2)
    assert float(stacked.lane_half_width[0, 2].abs().sum()) == 0.0  # padding


def test_project_points_equals_project_and_project_many_bit_for_bit():
    # A bent two-segment lane and a straight one, padded: every point on every lane, read back
    # by LaneCoords.rows / .at, is what project_many / project give for the same lane and point.
    xy = torch.tensor(
        [[[[0.0, 0.0], [30.0, 0.0], [50.0, 12.0]], [[0.0, 4.0], [60.0, 4.0], [0.0, 0.0]]]]
    )
    valid = torch.tensor([[[True, True, True], [True, True, False]]])
    geom = L.LaneGeometry.from_lanes(xy, valid, torch.full((1, 2), 4.0))
    pts = torch.tensor([[[-3.0, 1.0], [29.0, 2.5], [45.0, 6.0], [70.0, -9.0], [31.0, 4.1]]])
    coords = L.project_points(geom, pts)
    lanes = torch.tensor([[0, 1, -1]])
    s, lat = L.project_many(geom, lanes, pts)
    rs, rlat = coords.rows(lanes)
    assert torch.equal(rs, s) and torch.equal(rlat, lat)
    index = torch.tensor([[0, 3, 4]])
    s1, lat1, _ = L.project(geom, lanes, pts.gather(1, index[..., None].expand(1, 3, 2)))
    as_, alat = coords.at(lanes, index)
    assert torch.equal(as_, s1) and torch.equal(alat, lat1)
    both = coords.cat(L.project_points(geom, pts[:, :2]))
    assert both.s.shape == (1, 2, 7) and torch.equal(both.s[..., 5:], coords.s[..., :2])
