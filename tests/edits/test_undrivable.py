"""Undrivable on hand-built straight roads (and the trivial Terminate op)."""

from __future__ import annotations

import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits import terminate
from marl_edit.edits import undrivable as U
from marl_edit.edits.base import Reason
from marl_edit.scenario import Scenario
from marl_edit.scenario.scenario import FIELDS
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


def params(lon: float = 40.0, lat: float = 0.0, heading: float = 0.0, cfg=CFG) -> torch.Tensor:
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


@pytest.mark.parametrize("lat", [0.0, 4.0, -3.0])
def test_region_on_an_empty_stretch_lands_in_place(lat):
    sc = scene(regions=[(-50.0, 0.0, 0.0, 2.0, 2.0)])  # slot 0 taken, slots 1, 2 free
    res = run(sc, params(lon=40.0, lat=lat, heading=0.2))  # beyond the 28.6 m stopping distance
    assert res.accepted.tolist() == [True] and res.reason.tolist() == [Reason.OK]
    out = res.scenario
    assert out.region_valid[0].tolist() == [True, True, False]
    assert out.region_box[0, 1].tolist() == pytest.approx(
        [40.0, WIDTH + lat, 0.2, 4.8, 1.9], abs=1e-5
    )
    assert torch.equal(out.region_box[0, [0, 2]], sc.region_box[0, [0, 2]])
    for k in FIELDS:
        if not k.startswith("region_"):
            assert torch.equal(getattr(out, k), getattr(sc, k)), k


def test_region_in_the_avs_stopping_distance_is_rejected():
    # AV at 20 m/s: it stops in 20^2 / (2 * 7) = 28.6 m; its front is 2.4 m ahead of its centre
    sc = scene()
    assert_rejected(sc, params(lon=25.0), Reason.IN_STOPPING_DISTANCE)
    assert_rejected(sc, params(lon=31.0 + 2.3), Reason.IN_STOPPING_DISTANCE)  # rear edge 30.9
    assert run(sc, params(lon=31.0 + 2.5)).accepted.tolist() == [True]  # rear edge 31.1 m
    assert run(sc, params(lon=25.0, lat=WIDTH)).accepted.tolist() == [True]  # next lane
    assert run(sc, params(lon=-8.0)).accepted.tolist() == [True]  # behind it
    slow = make_scenario([AgentSpec(0.0, WIDTH, speed=5.0)], steps=STEPS, t_now=T_NOW)
    assert run(slow.pad(regions=3), params(lon=25.0)).accepted.tolist() == [True]  # 1.8 m
    off = U.UndrivableConfig(av_brake=0.0)
    assert run(sc, params(lon=25.0, cfg=off), off).accepted.tolist() == [True]


def test_region_on_the_av_is_rejected():
    sc = scene()
    assert_rejected(sc, params(lon=0.0), Reason.START_OVERLAP)
    assert_rejected(sc, params(lon=3.0, lat=1.0, heading=0.3), Reason.START_OVERLAP)


def test_region_on_another_car_now_is_rejected_but_its_later_path_is_free():
    sc = scene([AgentSpec(20.0, 2 * WIDTH, speed=10.0)])
    assert_rejected(sc, params(lon=20.0, lat=WIDTH), Reason.START_OVERLAP)
    res = run(sc, params(lon=40.0, lat=WIDTH))  # where that car is 2 s later
    assert res.accepted.tolist() == [True]


def test_construction_zone_preset():
    sc = scene([AgentSpec(20.0, 2 * WIDTH, speed=10.0)])
    cz = U.CONSTRUCTION_ZONE
    res = U.apply(
        sc,
        torch.zeros(1, dtype=torch.long),
        params(lon=28.0, lat=WIDTH, cfg=cz),
        cz,
        seed=torch.zeros(1),
    )
    assert res.reason.tolist() == [Reason.START_OVERLAP]  # 15 m long: reaches the car at 20 m
    res = U.apply(
        sc, torch.zeros(1, dtype=torch.long), params(lon=40.0, cfg=cz), cz, seed=torch.zeros(1)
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
