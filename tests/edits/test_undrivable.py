"""Undrivable on hand-built straight roads (and the trivial Terminate op)."""

from __future__ import annotations

import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits import terminate
from marl_edit.edits import undrivable as U
from marl_edit.edits.base import Reason
from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim import region_rules as R
from marl_edit.sim.collision import overlap_with
from marl_edit.sources.synthetic import AgentSpec, make_scenario

WIDTH = 4.0  # [m] lane i of straight_road at y = i * WIDTH
T_NOW, STEPS = 10, 41
CFG = U.UndrivableConfig()


def scene(agents=(), regions=(), slots: int = 3) -> Scenario:
    """AV in lane 1 at x = 0, 20 m/s; ``regions`` slots padded to ``slots``."""
    sc = make_scenario(
        [AgentSpec(0.0, WIDTH, speed=20.0), *agents],
        regions=list(regions),
        steps=STEPS,
        t_now=T_NOW,
    )
    return sc.pad(regions=slots)


def to_param(x: float, lo: float, hi: float) -> float:
    return 2 * (x - lo) / (hi - lo) - 1


def params(lon: float = 50.0, lat: float = 0.0, heading: float = 0.0, cfg=CFG) -> torch.Tensor:
    """One row of parameters with physical values. Shape: [1, 3]."""
    row = [
        to_param(lon, -cfg.max_behind, cfg.max_ahead),
        to_param(lat, -cfg.max_lat, cfg.max_lat),
        to_param(heading, -cfg.max_heading, cfg.max_heading),
    ]
    return torch.tensor([row], dtype=torch.float32)


def run(sc: Scenario, p: torch.Tensor, cfg=CFG):
    b = sc.batch_size
    p = p.expand(b, -1) if p.shape[0] == 1 else p
    zeros = torch.zeros(b, dtype=torch.long)
    res = U.apply(sc, zeros, p, cfg, seed=zeros)
    res.scenario.validate()
    assert res.agent.tolist() == [-1] * b
    return res


def same(a: Scenario, b: Scenario) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


def assert_rejected(sc: Scenario, p: torch.Tensor, reason: Reason) -> None:
    res = run(sc, p)
    assert res.reason.tolist() == [int(reason)] * sc.batch_size
    assert not bool(res.accepted.any())
    assert same(res.scenario, sc)


def test_contract_and_config():
    assert U.NUM_PARAMS == len(U.PARAM_NAMES) == 3
    assert (U.PARKED_CAR.length, U.PARKED_CAR.width) == (4.8, 1.9)
    assert U.CONSTRUCTION_ZONE.length > U.PARKED_CAR.length
    with pytest.raises(ConfigError, match="width"):
        U.UndrivableConfig(width=0.0)
    with pytest.raises(ConfigError, match="max_lat"):
        U.UndrivableConfig(max_lat=math.nan)
    for field, bad in (
        ("av_reaction_time", -1.0),
        ("max_heading_error", 0.0),
        ("shoulder_intrusion", math.nan),
        ("lane_centre_tolerance", math.inf),
        ("max_regions_per_scene", 1.5),
    ):
        with pytest.raises(ConfigError, match=f"UndrivableConfig.{field}"):
            U.UndrivableConfig(**{field: bad})
    with pytest.raises(ConfigError, match="reacting_traffic"):
        U.UndrivableConfig(reacting_traffic="yes")


@pytest.mark.parametrize("lat", [0.0, 4.0, -4.3])
def test_region_on_an_empty_stretch_lands_in_place(lat):
    sc = scene(regions=[(-50.0, 0.0, 0.0, 2.0, 2.0)])  # slot 0 taken, slots 1, 2 free
    res = run(sc, params(lon=50.0, lat=lat, heading=0.05))  # beyond the 38.6 m stopping path
    assert res.accepted.tolist() == [True] and res.reason.tolist() == [Reason.OK]
    out = res.scenario
    assert out.region_valid[0].tolist() == [True, True, False]
    assert out.region_box[0, 1].tolist() == pytest.approx(
        [50.0, WIDTH + lat, 0.05, 4.8, 1.9], abs=1e-5
    )
    assert torch.equal(out.region_box[0, [0, 2]], sc.region_box[0, [0, 2]])
    for k in FIELDS:
        if not k.startswith("region_"):
            assert torch.equal(getattr(out, k), getattr(sc, k)), k


def test_region_in_the_avs_stopping_distance_is_rejected():
    # AV at 20 m/s: 0.5 s of reaction (10 m) then 20^2 / (2 * 7) = 28.6 m of braking; its front
    # is 2.5 m ahead of its centre, the box's rear 2.4 m behind the box's centre
    sc = scene()
    assert_rejected(sc, params(lon=25.0), Reason.IN_STOPPING_DISTANCE)
    assert_rejected(sc, params(lon=41.1 + 2.2), Reason.IN_STOPPING_DISTANCE)  # rear edge 40.9
    assert run(sc, params(lon=41.1 + 2.6)).accepted.tolist() == [True]  # rear edge 41.3 m
    assert run(sc, params(lon=25.0, lat=WIDTH)).accepted.tolist() == [True]  # next lane
    assert run(sc, params(lon=-8.0, lat=WIDTH)).accepted.tolist() == [True]  # behind, beside
    assert_rejected(sc, params(lon=-8.0), Reason.DRIVEN_THROUGH)  # where it came from
    slow = make_scenario([AgentSpec(0.0, WIDTH, speed=5.0)], steps=STEPS, t_now=T_NOW)
    assert run(slow.pad(regions=3), params(lon=25.0)).accepted.tolist() == [True]  # 4.3 m
    off = U.UndrivableConfig(av_brake=0.0)
    assert run(sc, params(lon=25.0, cfg=off), off).accepted.tolist() == [True]


def test_the_stopping_path_follows_the_lane_and_a_lane_change_in_progress():
    """An AV 0.8 m right of its lane's centre, turned 0.03 rad towards the next lane: it is
    changing lanes. A box in that lane, 35 m ahead, is off its straight path (the only path
    checked before) but inside its stopping distance along the target lane: refused. So is a
    box in its own lane where the straight path, drifting right, passes beside it."""
    sc = make_scenario(
        [AgentSpec(0.0, WIDTH + 0.8, speed=20.0, yaw=0.03)], steps=STEPS, t_now=T_NOW
    )
    sc = sc.pad(regions=3)
    assert_rejected(sc, params(lon=35.0, lat=WIDTH - 0.8 + 0.8), Reason.IN_STOPPING_DISTANCE)
    assert_rejected(sc, params(lon=36.0, lat=-0.8 + 0.8 - 0.4), Reason.IN_STOPPING_DISTANCE)
    # the lane on its other side is not where it is going
    assert run(sc, params(lon=35.0, lat=-WIDTH)).accepted.tolist() == [True]
    # the straight path alone (today's check) missed the box in the target lane
    straight, valid = R.stopping_path(sc, L.LaneGeometry.from_scenario(sc), R.RegionRules())
    box = torch.tensor([[[35.0, 2 * WIDTH, 0.0, 4.8, 1.9]]], dtype=sc.dtype)
    assert not overlap_with(box, straight[:, :1], valid[:, :1]).any()


def test_region_on_the_av_is_rejected():
    sc = scene()
    assert_rejected(sc, params(lon=0.0), Reason.START_OVERLAP)
    assert_rejected(sc, params(lon=3.0, lat=1.0, heading=0.1), Reason.START_OVERLAP)


def test_region_on_another_car_now_or_on_its_logged_path_is_rejected():
    """A car 20 m ahead in the next lane at 10 m/s: a box on it now is START_OVERLAP; a box
    where its log drives 2.5 s later is DRIVEN_THROUGH (a replayed car would pass through it),
    unless the traffic reacts to regions (replay-IDM, IDM), where its future is not its log."""
    sc = scene([AgentSpec(20.0, 2 * WIDTH, speed=10.0)])
    assert_rejected(sc, params(lon=20.0, lat=WIDTH), Reason.START_OVERLAP)
    assert_rejected(sc, params(lon=45.0, lat=WIDTH), Reason.DRIVEN_THROUGH)
    reacting = U.UndrivableConfig(reacting_traffic=True)
    assert run(sc, params(lon=45.0, lat=WIDTH), reacting).accepted.tolist() == [True]
    # its history counts whatever the traffic: it drove through x = 15 a half second ago
    assert run(sc, params(lon=14.0, lat=WIDTH), reacting).reason.tolist() == [Reason.DRIVEN_THROUGH]
    # the AV's own history counts too; its future is the planner's
    back = run(sc, params(lon=-9.0), reacting)
    assert back.reason.tolist() == [Reason.DRIVEN_THROUGH]  # it was at x = -10 half a second ago


def test_region_on_another_region_is_rejected():
    sc = scene(regions=[(60.0, WIDTH, 0.0, 4.8, 1.9)])
    assert_rejected(sc, params(lon=63.0), Reason.REGION_OVERLAP)
    assert run(sc, params(lon=66.0)).accepted.tolist() == [True]


def test_region_turned_from_its_lane_is_rejected():
    wide = U.UndrivableConfig(max_heading=0.3)
    sc = scene()
    res = run(sc, params(lon=50.0, heading=0.2, cfg=wide), wide)
    assert res.reason.tolist() == [Reason.MISALIGNED]
    assert run(sc, params(lon=50.0, heading=-0.09, cfg=wide), wide).accepted.tolist() == [True]


@pytest.mark.parametrize(
    "lat, ok",
    [
        (0.4, True),  # in its lane
        (0.7, False),  # off the centre
        (2.0, False),  # on the line between two lanes
        (WIDTH + 0.3, True),  # centred in the next lane
        (-WIDTH - 2.6, True),  # on the shoulder beyond lane 0, 0.35 m into it
        (-WIDTH - 1.6, False),  # 1.35 m into lane 0
        (WIDTH + 2.4, True),  # the shoulder beyond lane 2, 0.55 m into it
        (WIDTH + 1.5, False),  # 1.45 m into lane 2
    ],
)
def test_region_between_two_lanes_is_rejected(lat, ok):
    wide = U.UndrivableConfig(max_lat=12.0)
    res = run(scene(), params(lon=50.0, lat=lat, cfg=wide), wide)
    assert res.reason.tolist() == [Reason.OK if ok else Reason.BETWEEN_LANES]


def test_at_most_max_regions_per_scene():
    far = [(-60.0, 0.0, 0.0, 2.0, 2.0), (-80.0, 0.0, 0.0, 2.0, 2.0)]
    sc = scene(regions=far, slots=4)
    assert_rejected(sc, params(lon=50.0), Reason.TOO_MANY_REGIONS)
    three = U.UndrivableConfig(max_regions_per_scene=3)
    assert run(sc, params(lon=50.0), three).accepted.tolist() == [True]
    with pytest.raises(ConfigError, match="max_regions"):
        U.UndrivableConfig(max_regions_per_scene=0)


def test_construction_zone_preset():
    sc = scene([AgentSpec(20.0, 2 * WIDTH, speed=10.0)])
    cz = U.CONSTRUCTION_ZONE
    res = U.apply(
        sc,
        torch.zeros(1, dtype=torch.long),
        params(lon=26.0, lat=WIDTH, cfg=cz),
        cz,
        seed=torch.zeros(1),
    )
    assert res.reason.tolist() == [Reason.START_OVERLAP]  # 15 m long: reaches the car at 20 m
    res = U.apply(
        sc, torch.zeros(1, dtype=torch.long), params(lon=50.0, cfg=cz), cz, seed=torch.zeros(1)
    )
    assert res.accepted.tolist() == [True]
    assert res.scenario.region_box[0, 0, 3:].tolist() == pytest.approx([15.0, 3.0])


def test_no_free_slot():
    sc = scene(regions=[(-50.0, 0.0, 0.0, 2.0, 2.0)], slots=1)
    assert_rejected(sc, params(), Reason.NO_FREE_SLOT)


def test_no_lane():
    sc = scene()
    no_lanes = sc.replace(lane_valid=torch.zeros_like(sc.lane_valid))
    assert_rejected(no_lanes, params(), Reason.NO_LANE)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1.2])
@pytest.mark.parametrize("column", [0, 1, 2])
def test_bad_numbers(bad, column):
    sc = scene().index([0, 0])
    p = torch.cat([params(), params()])
    p[1, column] = bad
    res = run(sc, p)
    assert res.reason.tolist() == [Reason.OK, Reason.BAD_NUMBER]
    assert same(res.scenario.index(1), sc.index(1))
    assert bool(torch.isfinite(res.scenario.region_box).all())


def test_row_of_a_batch_equals_the_row_alone():
    scs = [
        scene(),
        scene([AgentSpec(20.0, WIDTH, speed=10.0)]),
        scene(regions=[(-50.0 - 5 * i, 0.0, 0.0, 2.0, 2.0) for i in range(3)]),  # full
        scene([AgentSpec(-20.0, 0.0, speed=25.0)], regions=[(80.0, 0.0, 0.0, 2.0, 2.0)]),
    ]
    batch = Scenario.stack(scs).index(torch.arange(40) % 4)
    g = torch.Generator().manual_seed(0)
    p = torch.rand(40, U.NUM_PARAMS, generator=g) * 2 - 1
    res, res2 = run(batch, p), run(batch, p)
    assert same(res.scenario, res2.scenario)
    assert {Reason.OK, Reason.NO_FREE_SLOT} <= set(res.reason.tolist())
    for b in range(40):
        alone = run(batch.index(b), p[b : b + 1])
        assert same(alone.scenario, res.scenario.index(b)), b
        assert alone.reason.item() == res.reason[b].item()


def test_terminate_returns_the_input():
    sc = scene().index([0, 0, 0])
    zeros = torch.zeros(3, dtype=torch.long)
    res = terminate.apply(sc, zeros, torch.zeros(3, terminate.NUM_PARAMS), seed=zeros)
    assert res.scenario is sc
    assert res.accepted.tolist() == [True] * 3
    assert res.reason.tolist() == [Reason.OK] * 3 and res.agent.tolist() == [-1] * 3
    assert terminate.NUM_PARAMS == len(terminate.PARAM_NAMES) == 0


def test_an_agent_edit_that_drives_a_car_through_a_region_is_refused():
    """The gate the other way round (``apply.through_regions``): a car added 20 m ahead of the
    AV in the next lane at 10 m/s reaches a parked box 50 m further on within the window: the
    edit is refused (DRIVEN_THROUGH) and the row is unchanged; the same car without the box, or
    where the traffic reacts to regions (it brakes), is accepted."""
    from marl_edit.edits import add_agent as A
    from marl_edit.edits.action import NUM_PARAMS, HybridAction
    from marl_edit.edits.apply import EditConfig, apply_edit
    from marl_edit.edits.base import Op

    def add(sc, cfg=EditConfig()):
        a = A.AddAgentConfig()
        p = torch.zeros(1, NUM_PARAMS)
        p[0, 0] = 0.4  # the lane to the AV's right (y = 8)
        p[0, 1] = 2 * (20.0 + a.max_behind) / (a.max_ahead + a.max_behind) - 1
        p[0, 4] = 2 * 10.0 / a.max_speed - 1
        act = HybridAction(torch.tensor([int(Op.ADD)]), torch.tensor([-1]), p)
        return apply_edit(sc, act, cfg, seed=torch.zeros(1, dtype=torch.long))

    clear = scene(slots=3).pad(agents=4)
    assert add(clear).accepted.tolist() == [True]
    boxed = scene(regions=[(48.0, 2 * WIDTH, 0.0, 4.8, 1.9)], slots=3).pad(agents=4)
    res = add(boxed)
    assert res.reason.tolist() == [Reason.DRIVEN_THROUGH] and res.agent.tolist() == [-1]
    assert same(res.scenario, boxed)
    reacting = EditConfig(undrivable=U.UndrivableConfig(reacting_traffic=True))
    assert add(boxed, reacting).accepted.tolist() == [True]
