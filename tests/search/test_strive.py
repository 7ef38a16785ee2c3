"""The latent edit and the STRIVE-style search on the real 8-base highway-env pool with the IDM
planner: the edit's contract, budget accounting, replayable finals, determinism, the inner
optimisation, the gap it reaches, errors."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits import latent
from marl_edit.edits.base import Reason
from marl_edit.edits.log import EditLog, EditRecord, replay
from marl_edit.edits.reconfigure import default_model
from marl_edit.env.config import EnvConfig
from marl_edit.env.pool import load_pool
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.planners.plugin import CheckedPlanner
from marl_edit.search import common as C
from marl_edit.search import strive as S
from marl_edit.sim.traffic import TrafficMode
from marl_edit.testing.planners import NaNPlanner

REPLAY = TrafficMode.REPLAY
BUDGET = 8
AGENT_FIELDS = ("agent_xy", "agent_yaw", "agent_speed", "agent_valid")


@pytest.fixture(scope="module")
def bases():
    pool = load_pool(EnvConfig(pool="highway", pool_size=8))
    return pool.rows(torch.arange(pool.size))


@pytest.fixture(scope="module")
def planner():
    return IDMPlanner()


@pytest.fixture(scope="module")
def model():
    return default_model()


def run(bases, planner, budget=BUDGET, seed=0, **kw):
    sc, geom = bases
    return S.search_with_trace(
        sc, geom, planner, budget=budget, seed=seed, traffic=REPLAY, config=S.StriveConfig(**kw)
    )


@pytest.fixture(scope="module")
def default_run(bases, planner):
    return run(bases, planner)


# ----------------------------------------------------------------------------- latent edit
def test_latent_edit_at_the_prior_mean(bases, model):
    sc, _ = bases
    B, t0 = sc.batch_size, sc.t_now
    slot = C.nearest_vehicles(sc, 1)[:, 0]
    eps = torch.zeros(B, model.config.z_dim, dtype=torch.float64, requires_grad=True)
    res = latent.apply(sc, slot, eps, None, model)
    assert res.accepted.all() and torch.equal(res.agent, slot)
    ar = torch.arange(B)
    out = res.scenario
    for f in AGENT_FIELDS:  # history bit for bit, every other agent untouched
        new, old = getattr(out, f), getattr(sc, f)
        assert torch.equal(new[:, :, : t0 + 1].detach(), old[:, :, : t0 + 1]), f
        other = torch.arange(sc.num_agents)[None] != slot[:, None]
        assert torch.equal(new.detach()[other], old[other]), f
    fut = out.agent_xy[ar, slot, t0 + 1 :]
    assert torch.isfinite(fut).all() and out.agent_valid[ar, slot, t0 + 1 :].all()
    # plausible: continues from the last logged position, at highway speeds, no jump
    step = (fut[:, 1:] - fut[:, :-1]).norm(dim=-1) / sc.dt
    first = (fut[:, 0] - sc.agent_xy[ar, slot, t0]).norm(dim=-1) / sc.dt
    v0 = sc.agent_speed[ar, slot, t0]
    assert ((first - v0).abs() < 5.0).all() and (step > 5.0).all() and (step < 45.0).all()
    fut[:, -1].sum().backward()  # gradients flow to eps_z
    assert (eps.grad.abs().sum(1) > 0).all()


def test_latent_edit_rejects_bad_rows_unchanged(bases, model):
    sc, _ = bases
    sc = sc.index(torch.arange(4))
    slot = C.nearest_vehicles(sc, 1)[:, 0]
    eps = torch.zeros(4, model.config.z_dim, dtype=torch.float64)
    eps[1, 3] = float("nan")
    agent = slot.clone()
    agent[2], agent[3] = 0, 99
    res = latent.apply(sc, agent, eps, None, model)
    assert res.reason.tolist() == [
        Reason.OK,
        Reason.BAD_NUMBER,
        Reason.AV_SELECTED,
        Reason.BAD_INDEX,
    ]
    for k, v in sc.index(torch.arange(1, 4)).tensors().items():
        assert torch.equal(getattr(res.scenario.index(torch.arange(1, 4)), k), v), k


def test_latent_record_replays_through_json(bases, model):
    sc, _ = bases
    base = sc.index(3)
    slot = int(C.nearest_vehicles(base, 1)[0, 0])
    eps = torch.randn(1, model.config.z_dim, generator=torch.Generator().manual_seed(0)).double()
    res = latent.apply(base, torch.tensor([slot]), eps, None, model)
    rec = EditRecord(latent.LATENT_OP, slot, tuple(eps[0].tolist()), 0, True, 0, slot)
    log = EditLog.from_json(EditLog(base.scenario_id[0], (rec,)).to_json())
    assert json.loads(log.to_json())["edits"][0]["op_name"] == "LATENT"
    again = replay(base, log)
    for k, v in res.scenario.tensors().items():
        assert torch.equal(getattr(again, k), v), k


# ----------------------------------------------------------------------------- search
def test_rollouts_counted_exactly(bases, planner, default_run):
    full, _ = run(bases, planner, 3, stop_on_collision=False, inner_steps=5)
    assert full.rollouts.tolist() == [3] * 8 and full.best_so_far.shape == (8, 3)
    res, trace = default_run
    assert (res.rollouts <= BUDGET).all() and res.best_so_far.shape == (8, BUDGET)
    hit = res.drive.collided_at_fault & ~res.drive.invalid
    assert hit.any() and not hit.all()  # seed 0 finds at-fault collisions in some rows
    assert torch.equal(res.best_so_far[:, -1], hit)
    # a row stops right after its first at-fault collision; the others use the whole budget
    first = res.best_so_far.long().argmax(1)
    assert (res.rollouts[hit] == first[hit] + 1).all() and (res.rollouts[~hit] == BUDGET).all()
    ran = torch.arange(BUDGET)[None] < res.rollouts[:, None]
    assert torch.equal(~trace.gap.isnan(), ran)


def test_finals_replay_and_drive(bases, planner, default_run):
    res, _ = default_run
    sc, _ = bases
    cfg = S.search_edit_config(None, S.StriveConfig())
    slot = C.nearest_vehicles(sc, 1)[:, 0]
    for b in range(sc.batch_size):
        (rec,) = res.logs[b].records
        assert res.logs[b].base_id == sc.scenario_id[b]
        assert rec.op == latent.LATENT_OP and rec.agent == int(slot[b])
        again = replay(sc.index(b), res.logs[b], cfg)
        for k, v in res.final.index(b).tensors().items():
            assert torch.equal(getattr(again, k), v), k
    fresh = C.drive(res.final, planner, REPLAY)
    for f in dataclasses.fields(fresh):  # batch sizes differ: float32 rounding within 1e-4 m
        a, b = getattr(fresh, f.name), getattr(res.drive, f.name)
        if a.is_floating_point():
            torch.testing.assert_close(a, b, atol=1e-4, rtol=0, msg=f.name)
        else:
            assert torch.equal(a, b), f.name
    gap = C.closest_gap(fresh, res.final)
    torch.testing.assert_close(gap, res.objective, atol=1e-4, rtol=0)


def test_deterministic(bases, planner, default_run):
    res, trace = default_run
    again, trace2 = run(bases, planner)
    assert torch.equal(res.objective, again.objective)
    assert torch.equal(trace.gap.nan_to_num(-1), trace2.gap.nan_to_num(-1))
    assert [g.to_json() for g in res.logs] == [g.to_json() for g in again.logs]
    for k, v in res.final.tensors().items():
        assert torch.equal(getattr(again.final, k), v), k
    other, _ = run(bases, planner, seed=1)
    assert [g.to_json() for g in res.logs] != [g.to_json() for g in other.logs]


def test_inner_steps_lower_the_adversarial_loss(bases, planner, model):
    sc, geom = bases
    cfg = S.StriveConfig()
    slots = C.nearest_vehicles(sc, 1)
    eps = torch.zeros(8, 1, model.config.z_dim, dtype=torch.float64)
    edited, acc, _ = S.edit(sc, slots, eps, model, S.search_edit_config(None, cfg))
    out = C.drive(edited, planner, REPLAY)
    proxy = S.make_proxy(out, edited, 50, cfg.av_front_only)
    ctx = [latent.prepare(sc, slots[:, 0], model)]
    new, before, after = S.optimise(model, ctx, eps, slots, proxy, sc, geom, cfg)
    print("L_adv at eps = 0:", before["adv"].tolist(), "after:", after["adv"].tolist())
    assert acc.all() and torch.isfinite(new).all()
    assert (after["adv"] < before["adv"]).sum() >= 6
    assert (after["total"] < before["total"]).sum() >= 6


def test_gap_below_the_bases(bases, planner, default_run):
    sc, _ = bases
    res, trace = default_run
    base_gap = C.closest_gap(C.drive(sc, planner, REPLAY), sc)
    after = C.closest_gap(res.drive, res.final)
    print(
        f"mean closest gap: bases {base_gap.mean():.2f} m, "
        f"STRIVE budget {BUDGET} {after.mean():.2f} m"
    )
    print(
        "first-try feasible:",
        int(trace.feasible.sum()),
        "of",
        int((~trace.adv_before.isnan()).sum()),
    )
    assert after.mean() < base_gap.mean()
    assert res.objective.dtype == torch.float64 and torch.isfinite(res.objective).all()


def test_two_adversaries_replay(bases, planner):
    sc, _ = bases
    res, _ = run(bases, planner, 2, k_adversaries=2, inner_steps=5)
    slots = C.nearest_vehicles(sc, 2)
    for b in range(sc.batch_size):
        assert [r.agent for r in res.logs[b].records] == slots[b].tolist()
        again = replay(sc.index(b), res.logs[b])
        for k, v in res.final.index(b).tensors().items():
            assert torch.equal(getattr(again, k), v), k


def test_invalid_drives_are_never_hits(bases):
    res, trace = run(bases, CheckedPlanner(NaNPlanner(), "nan"), 3, inner_steps=3)
    assert res.drive.invalid.all() and not res.best_so_far.any()
    assert (res.objective == S.WORST_GAP).all() and res.rollouts.tolist() == [3] * 8
    assert torch.isfinite(trace.adv_after[:, :2]).all()


@pytest.mark.parametrize(
    "field, value",
    [
        ("k_adversaries", 0),
        ("inner_steps", -1),
        ("lr", 0.0),
        ("tau", float("nan")),
        ("w_prior", -1.0),
        ("margin", float("inf")),
        ("backtracks", 1.5),
        ("init_std", -0.1),
        ("stop_on_collision", 1),
        ("proxy", "planner"),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ConfigError, match=field):
        S.StriveConfig(**{field: value})


@pytest.mark.parametrize("budget", [0, -3, 2.5, True, None])
def test_bad_budget(bases, planner, budget):
    sc, geom = bases
    with pytest.raises(InputError, match="budget"):
        S.search(sc, geom, planner, budget=budget, seed=0, traffic=REPLAY)


def test_the_il_proxy_plans_like_the_model_and_reacts_to_the_others(bases):
    """il_av_poses: with the others on their logs, its first replan_every poses are the model's
    open-loop plan from the logged past (reference_trajectory); the AV's later poses depend on
    the others' poses (a gradient reaches them: the proxy reacts)."""
    from marl_edit.planners import imitation

    sc, _ = bases
    il = imitation.default().model
    t0, n = int(sc.t_now), 20
    logged = torch.cat([sc.agent_xy, sc.agent_yaw[..., None]], -1)[:, :, t0 + 1 : t0 + 1 + n]
    poses = logged.double().clone().requires_grad_(True)
    valid = sc.agent_valid[:, :, t0 + 1 : t0 + 1 + n].clone()
    valid[:, 0] = False
    av = S.il_av_poses(il, sc, poses, valid)
    assert av.shape == (sc.batch_size, n, 3) and torch.isfinite(av).all()
    ref, _ = imitation.reference_trajectory(il, sc)
    k = il.cfg.replan_every
    torch.testing.assert_close(av[:, :k, :2], ref[:, :k].double(), atol=1e-4, rtol=0)
    av[:, k : 2 * k, :2].sum().backward()  # the second plan, made at step k
    assert poses.grad[:, 1:, :k].abs().sum() > 0  # the others' first k steps move it
    assert poses.grad[:, :, k:].abs().sum() == 0  # a plan never sees a later step


def test_the_il_proxy_search_counts_rollouts_and_replays(bases):
    sc, geom = bases
    from marl_edit.planners import imitation

    planner = imitation.default()
    cfg = S.StriveConfig(proxy="il", inner_steps=3)
    res = S.search(sc, geom, planner, budget=2, seed=0, traffic=REPLAY, config=cfg)
    assert 1 <= int(res.rollouts.max()) <= 2 and (res.rollouts >= 1).all()
    for b in range(sc.batch_size):
        again = replay(sc.index(b), res.logs[b])
        assert torch.equal(again.agent_xy, res.final.index(b).agent_xy)


def _dense_off_road(geom, xy):
    """The reference: the minimum over every lane with gradient through all of them."""
    from marl_edit.geometry import lanes as L

    s, lat, _ = L.project_all(geom, xy)
    e = (lat.abs() - (geom.width * 0.5)[..., None]).clamp(min=0)
    e = (
        e
        + (geom.reach[..., 0, None] - s).clamp(min=0)
        + (s - geom.reach[..., 1, None]).clamp(min=0)
    )
    e = torch.where(geom.lane_valid[..., None], e, torch.full_like(e, torch.inf))
    return e.amin(1)


@pytest.mark.parametrize("world", ["highway", "intersection"])
def test_off_road_distance_equals_the_minimum_over_every_lane(world):
    pool = load_pool(EnvConfig(pool=world, pool_size=4))
    sc, geom = pool.rows(torch.arange(pool.size))
    g = torch.Generator().manual_seed(0)
    centre = sc.agent_xy[:, :4, sc.t_now].double().reshape(sc.batch_size, -1, 2)
    xy = centre.repeat(1, 8, 1) + 12.0 * torch.randn(
        centre.shape[0], centre.shape[1] * 8, 2, generator=g, dtype=torch.float64
    )
    a = xy.clone().requires_grad_(True)
    b = xy.clone().requires_grad_(True)
    fast, dense = S.off_road_distance(geom, a), _dense_off_road(geom, b)
    assert (dense > 0).any() and (dense == 0).any()  # points on and off the road
    assert torch.equal(fast, dense)
    (fast.sum()).backward()
    (dense.sum()).backward()
    assert a.grad.abs().sum() > 0
    torch.testing.assert_close(a.grad, b.grad, rtol=0, atol=1e-12)
