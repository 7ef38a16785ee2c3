"""The batched editing core: determinism, rewards, episode ends, auto-reset, real-data pools."""

import dataclasses
from pathlib import Path

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits.action import NUM_PARAMS, HybridAction, from_flat
from marl_edit.edits.base import Op, Reason
from marl_edit.edits.log import replay
from marl_edit.env import EditorCore, EnvConfig, PoolKind, PoolSpec, RewardConfig, load_pool
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.risk import AnchorRisk
from marl_edit.risk import reward as risk_reward
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim.traffic import TrafficMode

NGSIM_TRAIN = Path("/work/shared/data/commonroad-ngsim/train")
POOL_CFG = EnvConfig(pool="highway", pool_size=8)


@pytest.fixture(scope="module")
def pool():
    return load_pool(POOL_CFG)


def make_core(pool, **kw) -> EditorCore:
    return EditorCore(EnvConfig(pool="highway", pool_size=8, **kw), IDMPlanner(), pool=pool)


def action(meta, agent, params) -> HybridAction:
    meta = torch.as_tensor(meta, dtype=torch.long)
    agent = torch.as_tensor(agent, dtype=torch.long)
    params = torch.as_tensor(params, dtype=torch.float32)
    if params.dim() == 1:
        params = params.expand(meta.shape[0], NUM_PARAMS).clone()
    return HybridAction(meta, agent, params)


def random_flat(g: torch.Generator, b: int, n: int) -> torch.Tensor:
    """Uniform noise incl. invalid indices (meta -1 .. 5, agent -1 .. n) and some NaNs."""
    flat = torch.rand(b, 2 + NUM_PARAMS, generator=g) * 2.2 - 1.1
    flat[:, 0] = torch.randint(-1, 6, (b,), generator=g).float()
    flat[:, 1] = torch.randint(-1, n + 1, (b,), generator=g).float()
    nan = torch.rand(b, generator=g) < 0.05
    flat[nan, 2] = float("nan")
    return flat


def same_scenario(a, b) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


def test_pool_spec_and_config_checks():
    assert PoolSpec.parse("merge") == PoolSpec(PoolKind.MERGE)
    assert PoolSpec.parse("commonroad:a.xml, b.xml").paths == ("a.xml", "b.xml")
    for bad in ("roundabout", "commonroad:", "highway:x"):
        with pytest.raises(ConfigError, match="pool"):
            EnvConfig(pool=bad)
    with pytest.raises(ConfigError, match="max_edits"):
        EnvConfig(max_edits=0)
    assert EnvConfig().traffic_mode is TrafficMode.REPLAY
    assert EnvConfig(pool="commonroad:x").traffic_mode is TrafficMode.REPLAY_IDM
    with pytest.raises(ConfigError, match="w_risk"):
        RewardConfig(w_risk=float("nan"))
    for bad in ("yes", 1, None):
        with pytest.raises(ConfigError, match="keep_solvable"):
            EnvConfig(keep_solvable=bad)


def test_same_seed_same_actions_identical_rewards_terms_scenarios_and_replayable_logs(pool):
    cores = [make_core(pool, num_envs=4, seed=3) for _ in range(2)]
    g = torch.Generator().manual_seed(0)
    for _ in range(8):
        act = from_flat(random_flat(g, 4, 32), 32)
        a, b = (c.step(act) for c in cores)
        assert torch.equal(a.reward, b.reward)
        assert all(torch.equal(a.terms[k], b.terms[k]) for k in a.terms)
        assert torch.equal(a.reason, b.reason) and torch.equal(a.finished, b.finished)
        assert same_scenario(cores[0].scenario, cores[1].scenario)
        assert {k: v.to_json() for k, v in a.finished_logs.items()} == {
            k: v.to_json() for k, v in b.finished_logs.items()
        }
        for k, row in enumerate(a.finished.tolist()):  # the log replays the final scenario
            base = pool.scenarios.index([int(a.base_index[row])])
            log = a.finished_logs[row]
            again, final = replay(base, log, model=cores[0].model), a.final_scenario.index([k])
            assert same_scenario(again, final)  # Reconfigure too: the model runs in float64
    assert torch.equal(cores[0].reset(seed=5)["agent_xy"], cores[1].reset(seed=5)["agent_xy"])


def test_terminate_first_ends_with_the_risk_reward_of_the_unedited_base(pool):
    core = make_core(pool, num_envs=4)
    base, ids = core.scenario, core.base_index.clone()
    out = core.step(action([Op.TERMINATE] * 4, [-1] * 4, torch.zeros(NUM_PARAMS)))
    assert out.done.all() and out.terminated.all() and not out.time_out.any()
    expected = risk_reward(AnchorRisk()(base)).float()
    assert torch.equal(out.terms["risk"], expected)
    assert torch.equal(out.terms["feasibility"], torch.zeros(4))
    assert torch.equal(out.n_safe, pool.n_safe[ids]) and torch.equal(out.base_index, ids)
    assert same_scenario(out.final_scenario, base)
    # the pool's stored off-road steps are the ones the risk model computes for its anchors
    anchors = pool.anchors.index(ids)
    assert torch.equal(pool.anchor_off_road[ids], AnchorRisk().road_steps(base, anchors))
    assert torch.allclose(out.reward, sum(out.terms.values()))


def test_a_failing_plugin_planner_makes_invalid_rows_that_are_no_collisions(pool):
    from marl_edit.planners import load
    from marl_edit.planners.plugin import SAFE_ACCEL

    plugins = Path(__file__).resolve().parents[1] / "planners" / "plugins"
    cfg = EnvConfig(pool="highway", pool_size=8, num_envs=4)
    core = EditorCore(cfg, load(f"{plugins / 'nan_rows.py'}:NaNRows"), pool=pool)
    out = core.step(action([Op.TERMINATE] * 4, [-1] * 4, torch.zeros(NUM_PARAMS)))
    assert out.invalid.tolist() == [False, True, False, True]  # NaN on the odd rows
    assert torch.equal(out.final_rollout.invalid, out.invalid)
    assert not out.collided[1::2].any() and torch.all(out.terms["collision"][1::2] == 0)
    assert torch.all(out.final_rollout.ego_action[1::2, 0, 0] == SAFE_ACCEL)


def test_stopped_car_added_ahead_of_the_av_lowers_n_safe(pool):
    core = make_core(pool, num_envs=8)
    # AV's lane (0 -> bin 2), 12 m ahead (-30 + (p + 1) / 2 * 90 = 12), centred, speed 0,
    # no acceleration / steering: a car standing in the AV's lane.
    p = torch.zeros(NUM_PARAMS)
    p[1], p[4] = -1 + 2 * 42 / 90, -1.0
    add = core.step(action([Op.ADD] * 8, [-1] * 8, p))
    ok = add.accepted
    assert ok.sum() >= 3, add.reason
    speed = core.scenario.agent_speed[torch.arange(8), add.agent.clamp(min=0)]
    assert (speed[ok] == 0).all()
    end = core.step(action([Op.TERMINATE] * 8, [-1] * 8, torch.zeros(NUM_PARAMS)))
    assert (end.n_safe[ok] < end.n_safe_base[ok]).all(), (end.n_safe, end.n_safe_base)
    assert (add.terms["feasibility"][ok] == core.cfg.reward.r_ok).all()
    assert (add.terms["plausibility"][ok] >= 0).all()


def test_max_edits_times_out(pool):
    core = make_core(pool, num_envs=3, max_edits=2)
    p = torch.full((NUM_PARAMS,), float("nan"))
    first = core.step(action([Op.PERTURB] * 3, [1] * 3, p))
    assert not first.done.any() and torch.equal(core.edit_count, torch.full((3,), 1))
    second = core.step(action([Op.PERTURB] * 3, [1] * 3, p))
    assert second.done.all() and second.time_out.all() and not second.terminated.any()
    assert (second.n_safe >= 0).all() and torch.equal(core.edit_count, torch.zeros(3, dtype=int))
    assert all(len(log.records) == 2 for log in second.finished_logs.values())


def test_rejected_actions_cost_r_bad_and_leave_the_scenario_unchanged(pool):
    core = make_core(pool, num_envs=4)
    before = core.scenario
    p = torch.zeros(4, NUM_PARAMS)
    p[0, 0] = float("nan")  # a NaN parameter
    p[1, 0] = 1e9  # out of range
    out = core.step(action([Op.PERTURB, Op.PERTURB, Op.PERTURB, -1], [1, 1, 0, 1], p))
    assert not out.accepted.any()
    assert out.reason.tolist() == [Reason.BAD_NUMBER, Reason.BAD_NUMBER, Reason.AV_SELECTED, 3]
    r_bad = core.cfg.reward.r_bad
    assert torch.equal(out.terms["feasibility"], torch.full((4,), -r_bad))
    assert torch.equal(out.reward, torch.full((4,), -r_bad))
    assert same_scenario(core.scenario, before)


def test_auto_reset_replaces_only_finished_rows(pool):
    core = make_core(pool, num_envs=4, seed=1)
    before, ids = core.scenario, core.base_index.clone()
    nan = torch.full((NUM_PARAMS,), float("nan"))
    out = core.step(action([Op.TERMINATE, Op.PERTURB, Op.TERMINATE, Op.PERTURB], [1] * 4, nan))
    assert out.finished.tolist() == [0, 2] and sorted(out.finished_logs) == [0, 2]
    keep = [1, 3]
    assert same_scenario(core.scenario.index(keep), before.index(keep))
    assert torch.equal(core.base_index[keep], ids[keep])
    assert core.edit_count.tolist() == [0, 1, 0, 1]
    fresh = pool.scenarios.index(core.base_index[[0, 2]])
    assert same_scenario(core.scenario.index([0, 2]), fresh)
    assert torch.equal(core.n_safe_base, pool.n_safe[core.base_index])
    assert [len(core.logs[b].records) for b in range(4)] == [0, 1, 0, 1]


def test_a_core_that_never_drives_needs_no_planner(pool):
    """Without use_collision (a view that drives the final scenes itself, as the AEC env), the
    core is built without a planner and steps as one with a planner does; with it, the planner
    is required."""
    cfg = EnvConfig(pool="highway", pool_size=8, num_envs=4, seed=3, max_edits=2)
    with pytest.raises(InputError, match="use_collision"):
        EditorCore(cfg, pool=pool)
    off = dataclasses.replace(cfg, reward=RewardConfig(use_collision=False))
    bare, driven = EditorCore(off, pool=pool), EditorCore(off, IDMPlanner(), pool=pool)
    assert bare.planner is None
    g = torch.Generator().manual_seed(5)
    for _ in range(4):
        act = from_flat(random_flat(g, 4, 32), 32)
        a, b = bare.step(act), driven.step(act)
        assert torch.equal(a.reward, b.reward) and torch.equal(a.done, b.done)
        assert a.final_rollout is None and b.final_rollout is None


def test_scenarios_stay_valid_over_100_random_steps(pool):
    # The closed-loop rollout (covered above) is off to keep the test fast; edits, plausibility,
    # common sense and risk all run.
    core = make_core(pool, num_envs=4, seed=7, reward=RewardConfig(use_collision=False))
    g = torch.Generator().manual_seed(11)
    seen = set()
    for i in range(100):
        out = core.step(from_flat(random_flat(g, 4, 32), 32))
        seen |= set(out.reason.tolist())
        assert torch.isfinite(out.reward).all()
        if out.final_scenario is not None:
            out.final_scenario.validate()
        if i % 10 == 9:
            core.scenario.validate()
    core.scenario.validate()
    assert Reason.OK in seen and len(seen) >= 3


@pytest.mark.skipif(not NGSIM_TRAIN.is_dir(), reason=f"NGSIM train data absent ({NGSIM_TRAIN})")
def test_ngsim_pool_of_av_centric_windows_runs(tmp_path):
    files = [NGSIM_TRAIN / "USA_US101-1_1_T-1.xml", NGSIM_TRAIN / "USA_US101-4_1_T-1.xml"]
    pool_spec = "commonroad:" + ",".join(str(f) for f in files)
    cfg = EnvConfig(pool=pool_spec, pool_size=4, num_envs=2, max_edits=2, cache_dir=str(tmp_path))
    core = EditorCore(cfg, IDMPlanner())
    assert core.pool.spec.kind is PoolKind.COMMONROAD and core.traffic is TrafficMode.REPLAY_IDM
    assert core.scenario.num_agents == cfg.max_agents
    g = torch.Generator().manual_seed(0)
    done = 0
    for _ in range(3):
        out = core.step(from_flat(random_flat(g, 2, cfg.max_agents), cfg.max_agents))
        done += int(out.done.sum())
    assert done >= 2
    core.scenario.validate()


def test_fuzz_10000_adversarial_actions_never_raise_or_corrupt(pool):
    # 100 envs x 100 edits: NaN, +-inf, +-1e30, out-of-range and negative indices, every
    # meta-action on empty slots; every scenario validates after every step and the AV never
    # moves. Risk and the closed-loop rollout are off for speed (covered by the tests above).
    B = 100
    rc = RewardConfig(use_collision=False, use_risk=False)
    core = make_core(pool, num_envs=B, seed=3, reward=rc)
    g = torch.Generator().manual_seed(5)
    specials = torch.tensor([float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 3.0, -2.5])
    av = core.scenario.agent_xy[:, 0].clone()
    for _ in range(100):
        flat = random_flat(g, B, 32)
        flat[:, 1] = torch.randint(-5, 40, (B,), generator=g).float()
        hit = torch.rand(flat.shape, generator=g) < 0.05
        flat = torch.where(
            hit, specials[torch.randint(0, len(specials), flat.shape, generator=g)], flat
        )
        base = core.base_index.clone()
        out = core.step(from_flat(flat, 32))
        assert torch.isfinite(out.reward).all()
        core.scenario.validate()
        kept = ~out.done  # rows not reset this step keep their AV exactly
        assert torch.equal(core.scenario.agent_xy[kept, 0], av[kept])
        assert torch.equal(core.base_index[kept], base[kept])
        av = core.scenario.agent_xy[:, 0].clone()


def test_a_crash_no_anchor_escapes_earns_no_collision_reward(pool):
    """A parked car dropped ~1 m ahead of the AV (stopping check and keep_solvable off): every
    AV crashes at fault with no safe anchor; with col_if_solvable (the default) the collision
    term is 0."""
    from marl_edit.edits.apply import EditConfig
    from marl_edit.edits.undrivable import UndrivableConfig

    edits = EditConfig(undrivable=UndrivableConfig(av_brake=0.0))
    lon = 2 * (6.0 + 10.0) / 110.0 - 1  # 6 m ahead on [-max_behind, max_ahead] = [-10, 100]
    params = torch.zeros(NUM_PARAMS)
    params[0] = lon
    terms = {}
    for solvable_only in (True, False):
        core = make_core(
            pool,
            num_envs=4,
            edits=edits,
            keep_solvable=False,
            reward=RewardConfig(col_if_solvable=solvable_only),
        )
        out = core.step(action([Op.UNDRIVABLE] * 4, [-1] * 4, params))
        assert out.accepted.all()
        out = core.step(action([Op.TERMINATE] * 4, [-1] * 4, torch.zeros(NUM_PARAMS)))
        assert out.collided_at_fault.all() and (out.n_safe == 0).all()
        terms[solvable_only] = out.terms["collision"]
    assert torch.equal(terms[True], torch.zeros(4))
    assert torch.equal(terms[False], torch.ones(4))  # w_col = 1
    # with the stopping-distance check on (the default), that placement is refused
    core = make_core(pool, num_envs=4)
    out = core.step(action([Op.UNDRIVABLE] * 4, [-1] * 4, params))
    assert (out.reason == Reason.IN_STOPPING_DISTANCE).all()


def test_an_edit_that_leaves_no_safe_anchor_is_refused_and_replays_as_refused(pool):
    """keep_solvable (the default): the parked car ~1 m ahead (stopping check off) leaves no
    safe anchor, so the env refuses it (NO_SAFE_ANCHOR, scenario kept, -r_bad); the episode
    ends solvable, and the edit log replays to the unchanged base. A car parked far ahead keeps
    an escape and is accepted."""
    from marl_edit.edits.apply import EditConfig
    from marl_edit.edits.undrivable import UndrivableConfig

    edits = EditConfig(undrivable=UndrivableConfig(av_brake=0.0))
    # replay-IDM traffic reacts to regions: the far car may stand where logged cars drive later
    core = make_core(pool, num_envs=4, edits=edits, traffic=TrafficMode.REPLAY_IDM)
    edits = core.cfg.edits  # as the env resolved it (reacting_traffic True)
    assert edits.undrivable.reacting_traffic is True
    assert (core.n_safe_now > 0).all()
    before = core.scenario
    near = torch.zeros(NUM_PARAMS)
    near[0] = 2 * (6.0 + 10.0) / 110.0 - 1
    out = core.step(action([Op.UNDRIVABLE] * 4, [-1] * 4, near))
    assert (out.reason == Reason.NO_SAFE_ANCHOR).all() and not out.accepted.any()
    assert (out.agent == -1).all()
    assert torch.equal(out.terms["feasibility"], torch.full((4,), -0.5))
    for f in FIELDS:
        a, b = getattr(core.scenario, f), getattr(before, f)
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, f
    far = torch.zeros(NUM_PARAMS)
    far[0] = 2 * (50.0 + 10.0) / 110.0 - 1  # 50 m ahead, in the lane to its right
    far[1] = 4.0 / 4.5
    out = core.step(action([Op.UNDRIVABLE] * 4, [-1] * 4, far))
    assert out.accepted.all() and (core.n_safe_now > 0).all()
    out = core.step(action([Op.TERMINATE] * 4, [-1] * 4, torch.zeros(NUM_PARAMS)))
    assert (out.n_safe > 0).all()
    for k, b in enumerate(out.finished.tolist()):
        log = out.finished_logs[b]
        assert [r.reason for r in log.records[:2]] == [Reason.NO_SAFE_ANCHOR, Reason.OK]
        base = pool.scenarios.index([int(out.base_index[b])])
        again = replay(base, log, edits, model=core.model)
        assert same_scenario(again, out.final_scenario.index([k]))
        assert int(again.region_valid.sum()) == int(base.region_valid.sum()) + 1  # the far car
    # with the rule off, the near car is accepted and the scene is left unsolvable
    core = make_core(pool, num_envs=4, edits=edits, keep_solvable=False)
    out = core.step(action([Op.UNDRIVABLE] * 4, [-1] * 4, near))
    assert out.accepted.all()


def test_the_env_tells_undrivable_whether_its_traffic_reacts_to_regions():
    from marl_edit.edits.apply import EditConfig
    from marl_edit.edits.undrivable import UndrivableConfig

    assert EnvConfig(pool="highway").edits.undrivable.reacting_traffic is False  # replay
    for mode in (TrafficMode.REPLAY_IDM, TrafficMode.IDM):
        assert EnvConfig(pool="highway", traffic=mode).edits.undrivable.reacting_traffic is True
    given = EditConfig(undrivable=UndrivableConfig(reacting_traffic=False))
    cfg = EnvConfig(pool="highway", traffic=TrafficMode.IDM, edits=given)
    assert cfg.edits.undrivable.reacting_traffic is False  # a given value is kept
