"""Anchor risk model: known answers on hand-built scenes, batching, exactness of the fast paths."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from marl_edit.geometry import lanes as L
from marl_edit.risk import AnchorRisk, RiskConfig, place_prototypes, reward
from marl_edit.risk import model as RM
from marl_edit.risk.anchors import Anchors
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import box_corners
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road

WIDTH = 4.0  # [m] lane width of straight_road; lane i at y = i * WIDTH, lane 0 leftmost
KEEP, LEFT, RIGHT = range(0, 3), range(3, 6), range(6, 9)  # default grid anchor indices


def empty_road() -> Scenario:
    return make_scenario([AgentSpec(0.0, WIDTH, speed=20.0)])


def stopped_ahead() -> Scenario:
    return make_scenario([AgentSpec(0.0, WIDTH, speed=20.0), AgentSpec(30.0, WIDTH)])


def blocked() -> Scenario:
    cars = [AgentSpec(30.0, i * WIDTH) for i in range(3)]
    return make_scenario([AgentSpec(0.0, WIDTH, speed=20.0), *cars])


def leftmost() -> Scenario:
    return make_scenario([AgentSpec(0.0, 0.0, speed=20.0)])


def region_ahead() -> Scenario:
    return make_scenario(
        [AgentSpec(0.0, WIDTH, speed=20.0)], regions=[(40.0, WIDTH, 0.0, 4.0, 3.0)]
    )


def scenes() -> list[Scenario]:
    return [empty_road(), stopped_ahead(), blocked(), leftmost(), region_ahead()]


def mask(*ranges) -> list[bool]:
    idx = {i for r in ranges for i in r}
    return [i in idx for i in range(9)]


# ------------------------------------------------------------------------------ known answers
def test_empty_road_all_safe():
    res = AnchorRisk()(empty_road())
    assert res.safe.tolist() == [[True] * 9]
    assert res.n_safe.tolist() == [9] and res.n_anchors.tolist() == [9]
    assert res.risk.tolist() == [0.0] and res.time_weighted_risk.tolist() == [0.0]
    assert res.solvable.tolist() == [True]
    assert res.first_unsafe_step.tolist() == [[-1] * 9]
    assert reward(res).tolist() == [0.0]
    assert torch.isinf(res.time_to_unsafe()).all()


@pytest.mark.parametrize("speed", [15.0, 20.0])
def test_stopped_car_ahead_blocks_lane_keeping(speed):
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=speed), AgentSpec(30.0, WIDTH)])
    res = AnchorRisk()(sc)
    assert res.safe[0].tolist() == mask(LEFT, RIGHT)
    assert res.hit_agent[0].tolist() == mask(KEEP)
    assert not bool(res.off_road.any()) and not bool(res.hit_region.any())
    assert res.n_safe.tolist() == [6]
    assert res.risk[0].item() == pytest.approx(1 / 3)
    assert res.solvable.tolist() == [True]
    first = res.first_unsafe_step[0]
    assert bool((first[list(KEEP)] >= 1).all()) and bool((first[3:] == -1).all())
    # Braking hits later than holding speed, which hits later than accelerating.
    assert first[0] > first[1] > first[2]
    # time_weighted_risk = (1 / 9) sum over the unsafe anchors of (1 - (k - 1) / H).
    expect = sum(1 - (int(k) - 1) / 50 for k in first[list(KEEP)]) / 9
    assert res.time_weighted_risk[0].item() == pytest.approx(expect, rel=1e-6)
    assert 0 < res.time_weighted_risk[0].item() < res.risk[0].item()
    assert res.time_to_unsafe()[0, 0].item() == pytest.approx(0.1 * int(first[0]))


def test_car_in_every_lane_is_unsolvable():
    res = AnchorRisk()(blocked())
    assert res.n_safe.tolist() == [0] and res.solvable.tolist() == [False]
    assert res.risk.tolist() == [1.0]
    assert reward(res).tolist() == [-1.0]
    assert reward(res, RiskConfig(unsolvable_penalty=-5.0)).tolist() == [-5.0]


def test_leftmost_lane_has_no_left_change():
    res = AnchorRisk()(leftmost())
    assert res.exists[0].tolist() == mask(KEEP, RIGHT)
    assert res.safe[0].tolist() == mask(KEEP, RIGHT)
    assert res.off_road[0].tolist() == mask(LEFT)  # the virtual lane lies off the road
    assert res.n_anchors.tolist() == [6] and res.n_safe.tolist() == [6]
    assert res.risk.tolist() == [0.0]


def test_undrivable_region_blocks_lane_keeping():
    res = AnchorRisk()(region_ahead())
    assert res.hit_region[0].tolist() == mask(KEEP)
    assert res.safe[0].tolist() == mask(LEFT, RIGHT)
    assert not bool(res.hit_agent.any())
    without = AnchorRisk(RiskConfig(check_regions=False))(region_ahead())
    assert without.n_safe.tolist() == [9]


def test_off_road_check_can_be_disabled():
    res = AnchorRisk(RiskConfig(check_road=False))(leftmost())
    assert not bool(res.off_road.any())
    assert res.safe[0].tolist() == mask(KEEP, RIGHT)  # non-existent anchors are never safe


def test_given_road_steps_give_the_same_result_and_a_wrong_shape_is_refused():
    """The off-road steps of the anchors depend on the lanes, anchors and AV only: computed once
    on the empty road, they serve the same road with cars and regions added."""
    from marl_edit.errors import InputError

    risk = AnchorRisk()
    base = leftmost()  # some anchors leave the road
    anchors = risk.anchors(base)
    road = risk.road_steps(base, anchors)
    assert road.dtype == torch.bool and bool(road.any())
    edited = make_scenario(
        [AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 0.0), AgentSpec(25.0, WIDTH)],
        regions=[(45.0, 2 * WIDTH, 0.0, 4.0, 3.0)],
    )
    for sc in (base, edited):
        a, b = risk(sc, anchors), risk(sc, anchors, road_step=road)
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, torch.Tensor):
                assert torch.equal(x, y), f.name
    with pytest.raises(InputError, match="road_step"):
        risk(base, anchors, road_step=road[:, :1])


def test_invalid_agent_steps_are_ignored():
    sc = stopped_ahead()
    gone = sc.agent_valid.clone()
    gone[:, 1, sc.t_now + 1 :] = False  # the stopped car is observed only at t_now
    res = AnchorRisk()(sc.replace(agent_valid=gone))
    assert res.n_safe.tolist() == [9]


def test_horizon_past_the_logged_window():
    # Only 10 future steps are logged: the car at 40 m is not reached within them (brake: 18 m,
    # hold: 20 m, accelerate: 21 m), and later steps have no agents to hit.
    sc = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0), AgentSpec(40.0, WIDTH)], steps=11)
    res = AnchorRisk()(sc)
    assert res.anchors.horizon == 50 and res.n_safe.tolist() == [9]
    near = make_scenario([AgentSpec(0.0, WIDTH, speed=20.0), AgentSpec(20.0, WIDTH)], steps=11)
    assert AnchorRisk()(near).safe[0].tolist() == mask(LEFT, RIGHT)


def test_clustered_anchors_are_checked():
    sc = stopped_ahead()
    t = torch.arange(1, 51, dtype=torch.float32) * 0.1
    straight = torch.stack([20 * t, torch.zeros_like(t)], -1)
    # Left: move over one lane width (-y) within 2 s, then straight on.
    shift = -WIDTH * (0.5 - 0.5 * torch.cos(math.pi * (t / 2).clamp(max=1)))
    swerve = torch.stack([20 * t, shift], -1)
    anchors = place_prototypes(torch.stack([straight, swerve]), sc)
    res = AnchorRisk()(sc, anchors)
    assert res.safe.tolist() == [[False, True]] and res.risk.tolist() == [0.5]
    assert res.anchors is anchors


# ------------------------------------------------------------------------------- batching
def test_batch_equals_one_by_one():
    singles = [AnchorRisk()(sc) for sc in scenes()]
    two_lane = make_scenario(
        [AgentSpec(0.0, 0.0, speed=18.0), AgentSpec(25.0, WIDTH, speed=5.0)], straight_road(2)
    )
    singles.append(AnchorRisk()(two_lane))
    batch = AnchorRisk()(Scenario.stack([*scenes(), two_lane]))  # pads agents, lanes, regions
    for i, one in enumerate(singles):
        for f in ("safe", "exists", "n_safe", "n_anchors", "first_unsafe_step", "solvable"):
            assert torch.equal(getattr(batch, f)[i], getattr(one, f)[0]), (i, f)
        assert batch.risk[i].item() == pytest.approx(one.risk[0].item())
        assert batch.time_weighted_risk[i].item() == pytest.approx(one.time_weighted_risk[0].item())
    assert batch.n_safe.tolist() == [9, 6, 0, 6, 6, 3]


def test_deterministic():
    sc = Scenario.stack(scenes())
    a, b = AnchorRisk()(sc), AnchorRisk()(sc)
    for f in dataclasses.fields(a):
        if f.name != "anchors":
            assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name
    assert torch.equal(a.anchors.state, b.anchors.state)


def test_float64():
    res = AnchorRisk()(Scenario.stack(scenes()).to(dtype=torch.float64))
    assert res.n_safe.tolist() == [9, 6, 0, 6, 6]
    assert res.risk.dtype == torch.float64


def test_config_checks():
    with pytest.raises(ValueError, match="window"):
        RiskConfig(window=0)
    with pytest.raises(ValueError, match="road_margin"):
        RiskConfig(road_margin=-1.0)
    sc = stopped_ahead()
    with pytest.raises(ValueError, match="anchor sets"):
        AnchorRisk()(Scenario.stack([sc, sc]), AnchorRisk().anchors(sc))


# ----------------------------------------------------------------- exactness of the fast paths
def random_traffic(batch: int = 6, n: int = 12, seed: int = 0) -> Scenario:
    """Dense random traffic on three lanes (many near misses), some agents missing at times."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(batch):
        specs = [AgentSpec(0.0, WIDTH * float(torch.randint(3, (1,), generator=g)), speed=20.0)]
        for _ in range(n - 1):
            r = torch.rand(5, generator=g).tolist()
            lane = int(torch.randint(3, (1,), generator=g))
            specs.append(
                AgentSpec(
                    x=-20 + 120 * r[0],
                    y=lane * WIDTH + (r[1] - 0.5),
                    yaw=0.1 * (r[2] - 0.5),
                    speed=25 * r[3],
                    accel=4 * (r[4] - 0.5),
                    length=4.0 + 8.0 * float(r[4] > 0.8),
                )
            )
        regions = [
            (60 + 30 * r, WIDTH * int(3 * r), 0.3, 5.0, 2.0)
            for r in torch.rand(2, generator=g).tolist()
        ]
        sc = make_scenario(specs, regions=regions, steps=61, t_now=10)
        valid = sc.agent_valid.clone()
        valid[:, 1:, 10 + int(torch.randint(1, 50, (1,), generator=g)) :] &= (
            torch.rand(1, n - 1, 1, generator=g) > 0.3
        )
        out.append(sc.replace(agent_valid=valid))
    return Scenario.stack(out)


def test_prefilter_equals_dense():
    sc = random_traffic()
    for cfg in (RiskConfig(), RiskConfig(window=7), RiskConfig(window=1), RiskConfig(max_pairs=64)):
        fast = AnchorRisk(cfg)(sc)
        dense = AnchorRisk(dataclasses.replace(cfg, prefilter=False))(sc)
        for f in ("safe", "first_unsafe_step", "hit_agent", "hit_region", "off_road"):
            assert torch.equal(getattr(fast, f), getattr(dense, f)), (cfg, f)
    assert 0 < int(fast.n_safe.sum()) < 9 * sc.batch_size  # the scenes are neither trivial


def test_prefiltered_hits_equal_dense_hits_on_random_boxes():
    g = torch.Generator().manual_seed(1)
    b, m, k, h = 3, 5, 7, 23  # h not a multiple of the window
    ego = torch.cat(
        [
            torch.rand(b, m, h, 2, generator=g) * 20,
            torch.rand(b, m, h, 1, generator=g) * 6,
            1 + 4 * torch.rand(b, m, h, 2, generator=g),
        ],
        -1,
    )
    tgt = torch.cat(
        [
            torch.rand(b, k, h, 2, generator=g) * 20,
            torch.rand(b, k, h, 1, generator=g) * 6,
            1 + 4 * torch.rand(b, k, h, 2, generator=g),
        ],
        -1,
    )
    valid = torch.rand(b, k, h, generator=g) > 0.2
    dense = RM.dense_hits(ego, tgt, valid)
    assert 0 < int(dense.sum()) < dense.numel()
    for window in (1, 4, 5, 23, 30):
        assert torch.equal(RM.prefiltered_hits(ego, tgt, valid, window, max_pairs=100), dense)


def test_straight_road_fast_path_equals_on_road():
    sc = random_traffic(batch=3)
    anchors = AnchorRisk().anchors(sc)
    ego = anchors.boxes(sc.agent_size[:, 0])[:, :, 1:]
    g = torch.Generator().manual_seed(2)
    ego = ego + torch.cat(
        [torch.randn(*ego.shape[:3], 3, generator=g), torch.zeros(*ego.shape[:3], 2)], -1
    )
    geom = L.LaneGeometry.from_scenario(sc)
    b, m, h, _ = ego.shape
    for margin in (0.0, 0.5):
        ref = ~L.on_road(geom, box_corners(ego).reshape(b, -1, 2), margin).view(b, m, h, 4).all(-1)
        assert torch.equal(L.boxes_off_road(geom, ego, margin), ref)
        assert torch.equal(L.boxes_off_road(geom, ego, margin, max_pairs=2 * 4 * 9 * 51 * 4), ref)
    assert 0 < int(ref.sum()) < ref.numel()


def test_curved_road_uses_general_path():
    n_pts = 60
    a = torch.linspace(0, 1.5, n_pts, dtype=torch.float64)  # 150 m of a 100 m radius turn
    road = straight_road(1)
    road["lane_xy"] = torch.stack([100 * torch.sin(a), 100 - 100 * torch.cos(a)], -1)[None, None]
    road["lane_valid"] = torch.ones(1, 1, n_pts, dtype=torch.bool)
    a0 = 0.1  # the AV starts 10 m into the turn, on the centreline, along it
    av = AgentSpec(100 * math.sin(a0), 100 - 100 * math.cos(a0), yaw=a0, speed=15.0)
    sc = make_scenario([av], road)
    res = AnchorRisk()(sc)
    # One curved lane: keep-lane anchors stay on it; both changes head off the road.
    assert res.safe[0].tolist() == mask(KEEP)
    assert res.n_anchors.tolist() == [3] and res.risk.tolist() == [0.0]


def test_no_existing_anchor_counts_as_unsolvable():
    sc = empty_road()
    a = AnchorRisk().anchors(sc)
    none = Anchors(a.state, torch.zeros_like(a.exists), a.names, a.dt)
    res = AnchorRisk()(sc, none)
    assert res.n_anchors.tolist() == [0] and res.risk.tolist() == [1.0]
    assert res.solvable.tolist() == [False] and reward(res).tolist() == [-1.0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.gpu
def test_cuda_matches_cpu():
    sc = Scenario.stack([*scenes(), random_traffic()])
    cpu = AnchorRisk()(sc)
    gpu = AnchorRisk()(sc.to("cuda"))
    assert gpu.safe.device.type == "cuda"
    assert torch.equal(gpu.n_safe.cpu(), cpu.n_safe)
    assert torch.equal(gpu.safe.cpu(), cpu.safe)
