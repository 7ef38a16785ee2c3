"""The BO baseline on the real highway-env pool with the IDM planner: budget accounting, replayable
finals, determinism, that the GP steps improve on the Sobol start and beat random search, and
bad input."""

from __future__ import annotations

import functools

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits.apply import EditConfig
from marl_edit.edits.base import Op
from marl_edit.edits.log import replay
from marl_edit.env import EnvConfig, load_pool
from marl_edit.errors import InputError
from marl_edit.planners.idm import IDMPlanner
from marl_edit.planners.plugin import CheckedPlanner
from marl_edit.scenario.scenario import FIELDS
from marl_edit.search import bo
from marl_edit.search.common import drive, nearest_vehicles, perturb_agents
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.traffic import TrafficMode

BUDGET = 6
COMPARE_BUDGET = 16
"""The budget at which BO is compared with random search (module docstring of test 4)."""
NO_STOP = bo.BOConfig(stop_on_collision=False)


@functools.cache
def rows():
    pool = load_pool(EnvConfig(pool="highway", pool_size=8))
    return pool.rows(torch.arange(pool.size))


@functools.cache
def run(budget: int = BUDGET, seed: int = 0, config: bo.BOConfig = bo.BOConfig()):
    sc, geo = rows()
    return bo.search(
        sc, geo, IDMPlanner(), budget=budget, seed=seed, traffic=TrafficMode.REPLAY, config=config
    )


def same(a, b) -> bool:
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in FIELDS)


def test_rollouts_stay_within_the_budget():
    res = run()
    assert res.rollouts.dtype == torch.long and bool((res.rollouts <= BUDGET).all())
    assert res.best_so_far.shape == (8, BUDGET)
    # a row stops early only on an at-fault collision, which its budget curve then shows
    early = res.rollouts < BUDGET
    assert bool(res.best_so_far[early, -1].all())
    assert bool(
        res.best_so_far[torch.arange(8), res.rollouts - 1].eq(res.drive.collided_at_fault).all()
    )
    full = run(config=NO_STOP)
    assert bool((full.rollouts == BUDGET).all())


def test_logs_replay_and_drives_reproduce():
    res = run(config=NO_STOP)
    sc, _ = rows()
    cfg = bo.search_edit_config(None, NO_STOP)
    for b, log in enumerate(res.logs):
        assert log.base_id == sc.scenario_id[b]
        assert [r.op for r in log.records] == [int(Op.PERTURB)] * NO_STOP.k_agents
        assert same(replay(sc.index([b]), log, cfg), res.final.index([b]))
    again = drive(res.final, IDMPlanner(), TrafficMode.REPLAY)
    assert torch.equal(again.collided, res.drive.collided)
    assert torch.equal(again.first_collision, res.drive.first_collision)
    assert torch.equal(again.at_fault, res.drive.at_fault)
    assert torch.equal(bo.objective(again, res.final), res.objective)


def test_the_same_seed_gives_the_same_result():
    a = run()
    sc, geo = rows()
    b = bo.search(sc, geo, IDMPlanner(), budget=BUDGET, seed=0, traffic=TrafficMode.REPLAY)
    assert same(a.final, b.final) and a.logs == b.logs
    assert torch.equal(a.objective, b.objective) and torch.equal(a.rollouts, b.rollouts)
    c = run(seed=1)
    assert a.logs != c.logs and not torch.equal(a.objective, c.objective)


def random_search(budget: int, seed: int) -> torch.Tensor:
    """Best objective per row of ``budget`` uniform draws in the same space. -> [B] float64."""
    sc, geo = rows()
    cfg, planner = bo.search_edit_config(None, NO_STOP), IDMPlanner()
    slots = nearest_vehicles(sc, NO_STOP.k_agents)
    gen = torch.Generator().manual_seed(seed)
    best = torch.full((sc.batch_size,), bo.GAP_MAX, dtype=torch.float64)
    for _ in range(budget):
        p = torch.rand(*slots.shape, 6, generator=gen, dtype=torch.float64) * 2 - 1
        edited, _, _ = perturb_agents(sc, geo, slots, p, cfg)
        best = torch.minimum(best, bo.objective(drive(edited, planner, TrafficMode.REPLAY), edited))
    return best


def test_gp_steps_improve_on_the_sobol_start_and_beat_random_search():
    """At budget 16 (measured over seeds 0-3: BO's mean best closest gap over the 8 bases was
    0.6-2.4 m, random search's 4.9-7.6 m; at budgets 8 and 12 BO won on 3 of the 4 seeds)."""
    start = run(budget=NO_STOP.n_init, config=NO_STOP)  # the same Sobol points come first
    res = run(budget=COMPARE_BUDGET, config=NO_STOP)
    new_hit = res.drive.collided_at_fault & ~start.drive.collided_at_fault
    assert bool(((res.objective <= start.objective) | new_hit).all())
    assert res.objective.mean() < start.objective.mean()
    assert res.objective.mean() < random_search(COMPARE_BUDGET, seed=0).mean()


class NaNPlanner:
    """Brakes straight, except row 0 gets NaN actions."""

    action_kind = ActionKind.CONTINUOUS

    def reset(self, scenario, geometry=None, mask=None):
        pass

    def act(self, obs):
        a = torch.zeros(obs.ego.shape[0], 2)
        a[0] = float("nan")
        return a


def test_invalid_drives_are_not_adversarial():
    sc, geo = rows()
    planner = CheckedPlanner(NaNPlanner(), "nan")
    res = bo.search(
        sc,
        geo,
        planner,
        budget=NO_STOP.n_init + 1,
        seed=0,
        traffic=TrafficMode.REPLAY,
        config=NO_STOP,
    )
    assert bool(res.drive.invalid[0]) and res.objective[0] == bo.GAP_MAX
    assert bool(torch.isfinite(res.objective).all())


@pytest.mark.parametrize("budget", [0, -1, 2.5, True, "6"])
def test_bad_budget(budget):
    sc, geo = rows()
    with pytest.raises(InputError, match="budget"):
        bo.search(sc, geo, IDMPlanner(), budget=budget, seed=0, traffic=TrafficMode.REPLAY)


@pytest.mark.parametrize(
    "field, value",
    [
        ("k_agents", 0),
        ("n_init", 1.5),
        ("candidates", 0),
        ("local_share", 1.5),
        ("local_scale", 0.0),
        ("max_steer_offset", -0.1),
        ("max_accel_offset", float("nan")),
        ("stop_on_collision", "yes"),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ConfigError, match=rf"BOConfig\.{field} .*{value!r}"):
        bo.BOConfig(**{field: value})


def test_bad_edit_config_and_seed():
    sc, geo = rows()
    off = EditConfig(enabled=(Op.ADD,))
    with pytest.raises(ConfigError, match="PERTURB"):
        bo.search(sc, geo, IDMPlanner(), budget=1, seed=0, traffic=TrafficMode.REPLAY, edits=off)
    with pytest.raises(InputError, match="seed"):
        bo.search(sc, geo, IDMPlanner(), budget=1, seed=-1, traffic=TrafficMode.REPLAY)
