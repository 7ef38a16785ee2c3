"""AdvSim on the real 8-base highway-env pool with the IDM planner: budget accounting, replayable
finals, determinism, the penalties, AdvSim against uniform random search, NaN safety, errors."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits.log import replay
from marl_edit.env.config import EnvConfig
from marl_edit.env.pool import load_pool
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.planners.plugin import CheckedPlanner
from marl_edit.search import advsim as A
from marl_edit.search import common as C
from marl_edit.sim.traffic import TrafficMode
from marl_edit.testing.planners import NaNPlanner

REPLAY = TrafficMode.REPLAY


@pytest.fixture(scope="module")
def bases():
    pool = load_pool(EnvConfig(pool="highway", pool_size=8))
    return pool.rows(torch.arange(pool.size))


@pytest.fixture(scope="module")
def planner():
    return IDMPlanner()


def run(bases, planner, budget, seed=0, **kw):
    sc, geom = bases
    return A.search_with_trace(
        sc, geom, planner, budget=budget, seed=seed, traffic=REPLAY, config=A.AdvSimConfig(**kw)
    )


@pytest.fixture(scope="module")
def default_run(bases, planner):
    return run(bases, planner, 16)


def test_rollouts_counted_exactly(bases, planner):
    full, _ = run(bases, planner, 10, population=4, stop_on_collision=False)
    assert full.rollouts.tolist() == [8] * 8  # floor(10 / 4) generations of 4
    assert full.best_so_far.shape == (8, 10)
    small, trace = run(bases, planner, 3, stop_on_collision=False)  # P = min(8, 3)
    assert small.rollouts.tolist() == [3] * 8 and trace.shape == (8, 1)
    stop, _ = run(bases, planner, 24, seed=2, population=4)
    assert ((stop.rollouts <= 24) & (stop.rollouts % 4 == 0)).all()
    hit = stop.drive.collided_at_fault
    assert hit.any()  # seed 2 finds collisions: those rows stop early, the others run on
    assert (stop.rollouts[~hit] == 24).all()
    # rows stop after the generation of their first hit; the budget curve agrees with the final
    assert torch.equal(stop.best_so_far[:, -1], hit)
    first = stop.best_so_far.long().argmax(1)
    assert (stop.rollouts[hit] == (first[hit] // 4 + 1) * 4).all()


def test_finals_replay_and_drive(bases, planner, default_run):
    res, _ = default_run
    sc, _ = bases
    cfg = A.search_edit_config(None, A.AdvSimConfig())
    assert cfg.perturb.max_steer_offset == 0.02 and cfg.perturb.max_accel_offset == 3.0
    for b in range(sc.batch_size):
        assert res.logs[b].base_id == sc.scenario_id[b] and len(res.logs[b].records) == 2
        again = replay(sc.index(b), res.logs[b], cfg)
        for k, v in res.final.index(b).tensors().items():
            assert torch.equal(getattr(again, k), v), k
    fresh = C.drive(res.final, planner, REPLAY)
    # The planner's float32 rounding depends on the batch size (the drive was one of B x P rows):
    # the same drive to 1e-4 m, the same outcome (the project's rollout batching tolerance).
    for f in dataclasses.fields(fresh):
        a, b = getattr(fresh, f.name), getattr(res.drive, f.name)
        if a.is_floating_point():
            torch.testing.assert_close(a, b, atol=1e-4, rtol=0, msg=f.name)
        else:
            assert torch.equal(a, b), f.name
    assert res.objective.dtype == torch.float64 and torch.isfinite(res.objective).all()


def test_deterministic(bases, planner, default_run):
    res, trace = default_run
    again, trace2 = run(bases, planner, 16)
    assert torch.equal(trace, trace2) and torch.equal(res.objective, again.objective)
    assert [g.to_json() for g in res.logs] == [g.to_json() for g in again.logs]
    for k, v in res.final.tensors().items():
        assert torch.equal(getattr(again.final, k), v), k
    assert torch.equal(res.drive.agent_state, again.drive.agent_state)
    other, _ = run(bases, planner, 16, seed=1)
    assert not torch.equal(res.objective, other.objective)


def overlapping_finals(res, bases, planner, k=2):
    """Rows whose final has a perturbed (accepted) actor overlapping another non-AV agent."""
    sc, _ = bases
    accepted = torch.tensor([[r.accepted for r in g.records] for g in res.logs])
    out = C.drive(res.final, planner, REPLAY)
    return int((A.actor_overlaps(out, res.final, C.nearest_vehicles(sc, k), accepted) > 0).sum())


def test_actor_collision_term(bases, planner):
    """Full-throttle actors rear-end their leaders (replay traffic): each overlap costs
    w_actor_collision, nothing else changes."""
    sc, geom = bases
    rep = torch.arange(sc.batch_size).repeat_interleave(8)
    g = torch.Generator().manual_seed(0)
    params = torch.rand(len(rep), 2, C.PERTURB_PARAMS, generator=g) * 2 - 1
    params[:, :, :3] = 1.0  # the acceleration knots
    slots, base = C.nearest_vehicles(sc, 2)[rep], sc.index(rep)
    edits = A.search_edit_config(None, A.AdvSimConfig())
    cand, _, acc = C.perturb_agents(base, geom.rows(rep), slots, params, edits)
    out = C.drive(cand, planner, REPLAY)
    n = A.actor_overlaps(out, cand, slots, acc)
    assert (n > 0).sum() >= 3
    costs = [
        A.candidate_cost(out, cand, base, slots, acc, A.AdvSimConfig(w_actor_collision=w))[0]
        for w in (0.0, 5.0)
    ]
    torch.testing.assert_close(costs[1] - costs[0], 5.0 * n.double(), atol=1e-9, rtol=0)


def test_penalties_act(bases, planner):
    free, _ = run(bases, planner, 32, w_actor_collision=0.0, w_rejected=0.0, w_deviation=0.0)
    strict, trace = run(bases, planner, 32, w_actor_collision=100.0, w_rejected=100.0)
    n_free, n_strict = (overlapping_finals(r, bases, planner) for r in (free, strict))
    assert n_strict == 0 and n_strict <= n_free

    def rejected(res):
        return sum(not r.accepted for g in res.logs for r in g.records)

    print(f"rejected edits in the finals: {rejected(free)} free, {rejected(strict)} penalised")
    assert rejected(strict) < rejected(free)
    # elitism: the best cost of a row never rises from one generation to the next
    assert (trace[:, 1:] <= trace[:, :-1]).all()
    hit = strict.drive.collided_at_fault
    assert torch.equal(strict.objective[~hit], trace[~hit, -1])


def random_search(bases, planner, budget, seed, config=A.AdvSimConfig()):
    """Uniform random search over the same parameters and cost: the closest gap of each row's
    best candidate (an at-fault hit first, else the lowest cost)."""
    sc, geom = bases
    B, K = sc.batch_size, config.k_agents
    rep = torch.arange(B).repeat_interleave(budget)
    g = torch.Generator().manual_seed(seed)
    params = torch.rand(B * budget, K, C.PERTURB_PARAMS, generator=g) * 2 - 1
    slots = C.nearest_vehicles(sc, K)[rep]
    base = sc.index(rep)
    edits = A.search_edit_config(None, config)
    cand, _, acc = C.perturb_agents(base, geom.rows(rep), slots, params, edits)
    out = C.drive(cand, planner, REPLAY)
    cost, hit = A.candidate_cost(out, cand, base, slots, acc, config)
    key = torch.where(hit, cost - 2 * A.WORST_COST, cost).view(B, budget)
    best = key.argmin(1) + torch.arange(B) * budget
    return C.closest_gap(out, cand)[best]


def test_advsim_closer_than_random_search(bases, planner):
    budget, adv, rnd = 32, [], []
    for seed in (0, 1):
        res, _ = run(bases, planner, budget, seed=seed)
        adv.append(C.closest_gap(res.drive, res.final).mean().item())
        rnd.append(random_search(bases, planner, budget, seed).mean().item())
    print(f"mean closest gap at budget {budget}: AdvSim {adv}, random search {rnd}")
    assert sum(adv) < sum(rnd)


def test_invalid_drives_are_worst(bases):
    res, trace = run(bases, CheckedPlanner(NaNPlanner(), "nan"), 8, stop_on_collision=False)
    assert res.drive.invalid.all() and not res.best_so_far.any()
    assert (res.objective == A.WORST_COST).all() and (trace == A.WORST_COST).all()


@pytest.mark.parametrize("budget", [0, -3, 2.5, True, None])
def test_bad_budget(bases, planner, budget):
    sc, geom = bases
    with pytest.raises(InputError, match="budget"):
        A.search(sc, geom, planner, budget=budget, seed=0, traffic=REPLAY)


@pytest.mark.parametrize(
    "field, value",
    [
        ("k_agents", 0),
        ("k_agents", 1.5),
        ("population", 0),
        ("elite", 0.0),
        ("elite", 1.5),
        ("init_std", 0.0),
        ("min_std", -1.0),
        ("max_steer_offset", math.nan),
        ("max_accel_offset", -1.0),
        ("w_collision", -1.0),
        ("w_actor_collision", "big"),
        ("w_deviation", math.inf),
        ("w_rejected", -0.5),
        ("stop_on_collision", 1),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ConfigError, match=rf"AdvSimConfig\.{field} .*{value!r}"):
        A.AdvSimConfig(**{field: value})


def test_bad_base_ids(bases, planner):
    sc, geom = bases
    with pytest.raises(InputError, match="base_ids"):
        A.search(sc, geom, planner, budget=2, seed=0, traffic=REPLAY, base_ids=["a"])


def test_the_budget_split_and_a_population_of_two_generations(bases, planner):
    """split_budget is the search's own accounting; population_for cuts the population so the
    budget buys >= 2 generations (the default 8 at budget 8 buys one: no refit at all)."""
    assert A.split_budget(8, A.AdvSimConfig().population) == (8, 1)
    assert A.population_for(8, 8) == 4 and A.split_budget(8, 4) == (4, 2)
    assert A.population_for(64, 8) == 8  # a large budget keeps the configured population
    assert A.population_for(3, 8) == 1 and A.split_budget(3, 1) == (1, 3)
    assert A.population_for(1, 8) == 1 and A.split_budget(1, 1) == (1, 1)  # cannot reach 2
    res, trace = run(bases, planner, 8, population=A.population_for(8, 8))
    assert trace.shape[1] == 2  # two generations ran
    assert int(res.rollouts.max()) <= 8
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InputError, match="population"):
            A.population_for(8, bad)
        with pytest.raises(InputError, match="population"):
            A.split_budget(8, bad)
    with pytest.raises(InputError, match="budget"):
        A.population_for(0, 8)
