"""The planner's rsl-rl view: the VecEnv contract, equality with ``sim.rollout``, the scenario
buffer, episode ends with row-wise auto-reset, and a real OnPolicyRunner smoke run."""

import math

import pytest
import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from marl_edit.edits.action import NUM_PARAMS, from_flat
from marl_edit.edits.base import Op
from marl_edit.env import (
    EditorCore,
    EnvConfig,
    PlannerEnvConfig,
    PlannerVecEnv,
    RewardConfig,
    ScenarioBuffer,
    load_pool,
)
from marl_edit.env.drive import MAX_ACCEL, MAX_STEER
from marl_edit.env.planner_vec_env import KINEMATICS_KEY, OBS_GROUPS, POLICY_GROUP
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.sim import engine
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import rollout
from marl_edit.sim.traffic import TrafficMode
from marl_edit.testing.rsl_rl import tiny_train_cfg

B = 4
POOL_CFG = EnvConfig(pool="highway", pool_size=8)


@pytest.fixture(scope="module")
def pool():
    return load_pool(POOL_CFG)


def make_cfg(**kw) -> PlannerEnvConfig:
    env_kw = {"num_envs": B, "seed": kw.pop("seed", 0), "traffic": kw.pop("traffic", None)}
    return PlannerEnvConfig(EnvConfig(pool="highway", pool_size=8, **env_kw), **kw)


def same_rows(a, b) -> bool:
    return all(torch.equal(v, getattr(b, k)) for k, v in a.tensors().items())


def test_satisfies_the_installed_rsl_rl_vec_env_interface(pool):
    env = PlannerVecEnv(make_cfg(), pool=pool)
    assert isinstance(env, VecEnv) and not getattr(type(env), "__abstractmethods__", None)
    assert env.num_envs == B and env.num_actions == 2 and env.device == torch.device("cpu")
    sc = pool.scenarios
    assert env.max_episode_length == sc.num_steps - 1 - sc.t_now
    assert isinstance(env.cfg, PlannerEnvConfig)
    buf = env.episode_length_buf
    assert buf.shape == (B,) and buf.dtype == torch.long and not buf.any()

    obs = env.get_observations()
    assert isinstance(obs, TensorDict) and tuple(obs.batch_size) == (B,)
    kin = engine.observe(env.state).kinematics
    V, F = kin.shape[1:]
    assert obs[KINEMATICS_KEY].shape == (B, V, F) and obs[KINEMATICS_KEY].dtype == torch.float32
    assert obs[POLICY_GROUP].shape == (B, V * F) and obs[POLICY_GROUP].dtype == torch.float32
    assert torch.equal(obs[POLICY_GROUP], kin.reshape(B, -1).float())

    obs2, rewards, dones, extras = env.step(torch.zeros(B, 2))
    assert isinstance(obs2, TensorDict) and obs2[POLICY_GROUP].shape == (B, V * F)
    assert rewards.shape == (B,) and rewards.dtype == torch.float32
    assert dones.shape == (B,) and dones.dtype == torch.long
    assert extras["time_outs"].shape == (B,) and extras["time_outs"].dtype == torch.bool
    assert torch.equal(env.episode_length_buf, torch.where(dones.bool(), 0, 1))
    for k, v in extras["log"].items():
        assert isinstance(v, torch.Tensor) and v.dim() == 0 and math.isfinite(float(v)), k
    assert {"reward/collision", "reward/high_speed", "reward/on_road", "reward/total"} <= set(
        extras["log"]
    )
    with pytest.raises(InputError, match="actions"):
        env.step(torch.zeros(B, 3))
    with pytest.raises(InputError, match="finite"):
        env.step(torch.full((B, 2), float("nan")))
    with pytest.raises(InputError, match="horizon"):
        PlannerVecEnv(make_cfg(horizon=1000), pool=pool)


@pytest.mark.parametrize("traffic", [None, TrafficMode.REPLAY_IDM])
def test_idm_planner_through_the_vec_env_matches_sim_rollout_before_any_reset(pool, traffic):
    env = PlannerVecEnv(make_cfg(seed=2, traffic=traffic), pool=pool)
    assert env.traffic is (traffic or TrafficMode.REPLAY)  # highway pool: replay by default
    start = env.state.scenario
    planner = IDMPlanner()
    planner.reset(env.state.scenario, env.state.geometry)
    ego, agents, rewards = [env.state.agent_state[:, 0]], [env.state.agent_state], []
    for _ in range(15):
        obs = env.sim_observation()
        act = planner.act(obs)
        assert bool((act[:, 0].abs() <= MAX_ACCEL).all() and (act[:, 1].abs() <= MAX_STEER).all())
        _, r, dones, _ = env.step(act)
        assert not dones.any()
        ego.append(env.state.agent_state[:, 0])
        agents.append(env.state.agent_state)
        rewards.append(r)
    ref = rollout(start, IDMPlanner(), traffic=env.traffic)
    k = len(ego)
    assert torch.equal(torch.stack(ego, 1), ref.ego[:, :k])
    assert torch.equal(torch.stack(agents, 2), ref.agent_state[:, :, :k])
    assert torch.equal(env.episode_length_buf, torch.full((B,), k - 1))
    assert all(bool(((r >= 0) & (r <= 1)).all()) for r in rewards)


def test_buffer_ring_wraps_and_samples_deterministically_for_a_seed(pool):
    sc = pool.scenarios
    buf = ScenarioBuffer(sc.index([0, 1]), capacity=3)
    assert len(buf) == 2 and buf.cursor == 2
    buf.add(sc.index([5, 6]))  # row 2 <- 5, wraps: row 0 <- 6
    assert len(buf) == 3 and buf.cursor == 1 and buf.added == 2
    assert same_rows(buf.rows(torch.tensor([0, 1, 2])), sc.index([6, 1, 5]))
    buf.add(
        sc.index([2, 3, 4, 5, 7])
    )  # more than capacity: the last 3 rows land where a row-by-row add puts them
    assert buf.cursor == (1 + 5) % 3
    assert same_rows(buf.rows(torch.tensor([0, 1, 2])), sc.index([4, 5, 7]))
    buf.add(None)
    assert buf.added == 7

    draws = [buf.sample(torch.Generator().manual_seed(9), 6) for _ in range(2)]
    assert same_rows(draws[0], draws[1])
    idx = buf.draw(torch.Generator().manual_seed(9), 6)
    assert same_rows(draws[0], buf.rows(idx)) and bool(((idx >= 0) & (idx < 3)).all())
    with pytest.raises(InputError, match="padding"):
        buf.add(sc.replace(agent_size=sc.agent_size[:, :4], agent_type=sc.agent_type[:, :4]))

    # two envs with one seed drive identical bytes
    outs = []
    for _ in range(2):
        env = PlannerVecEnv(make_cfg(seed=4, horizon=3), pool=pool)
        g = torch.Generator().manual_seed(0)
        steps = [env.step(torch.rand(B, 2, generator=g) * 2 - 1)[:3] for _ in range(5)]
        outs.append(steps)
    for (o1, r1, d1), (o2, r2, d2) in zip(*outs, strict=True):
        assert torch.equal(o1[POLICY_GROUP], o2[POLICY_GROUP])
        assert torch.equal(r1, r2) and torch.equal(d1, d2)


def test_editor_final_scenarios_go_into_the_buffer(pool):
    rc = RewardConfig(use_collision=False, use_risk=False, use_plausibility=False)
    core = EditorCore(
        EnvConfig(pool="highway", pool_size=8, num_envs=2, keep_logs=False, reward=rc),
        IDMPlanner(),
        pool=pool,
    )
    flat = torch.zeros(2, 2 + NUM_PARAMS)
    flat[:, 0] = int(Op.TERMINATE)
    res = core.step(from_flat(flat, core.cfg.max_agents))
    buf = ScenarioBuffer.from_pool(pool, capacity=8)
    buf.add(res.final_scenario)
    assert buf.added == 2 and same_rows(buf.rows(torch.tensor([0, 1])), res.final_scenario)


def crash_scenario(sc):
    """``sc`` with agent 1 parked 8 m ahead of the AV (at t_now) for the whole window."""
    t = sc.t_now
    ego_xy, ego_yaw = sc.agent_xy[:, 0, t], sc.agent_yaw[:, 0, t]
    ahead = ego_xy + 8.0 * torch.stack([ego_yaw.cos(), ego_yaw.sin()], -1)
    xy, yaw, speed, valid = (
        x.clone() for x in (sc.agent_xy, sc.agent_yaw, sc.agent_speed, sc.agent_valid)
    )
    xy[:, 1] = ahead[:, None]
    yaw[:, 1] = ego_yaw[:, None]
    speed[:, 1] = 0.0
    valid[:, 1] = True
    return sc.replace(agent_xy=xy, agent_yaw=yaw, agent_speed=speed, agent_valid=valid)


def test_collisions_end_episodes_and_reset_only_those_rows(pool):
    safe = pool.scenarios.index([0])
    crash = crash_scenario(pool.scenarios.index([1]))
    buf = ScenarioBuffer(
        safe.replace(**{k: torch.cat([v, getattr(crash, k)]) for k, v in safe.tensors().items()}),
        capacity=2,
    )
    env = PlannerVecEnv(make_cfg(seed=0, horizon=20), buffer=buf)
    is_crash = env.state.agent_state[:, 1, 3] == 0  # the parked car of the crash scenario
    assert is_crash.any() and (~is_crash).any()
    hold = torch.zeros(B, 2)  # keep speed and heading: the AV runs into the parked car
    ended = torch.zeros(B, dtype=torch.bool)
    for _ in range(10):
        before = env.state
        _, r, dones, extras = env.step(hold)
        d = dones.bool()
        if not d.any():
            continue
        # the finished rows are crash rows ended as terminal states, not time-outs
        assert bool(is_crash[d].all()) and not extras["time_outs"].any()
        assert float(extras["log"]["episode/collision"]) == 1.0
        assert float(extras["log"]["episode/time_out"]) == 0.0
        assert bool((r[d] <= 0.4 / 1.4 + 1e-6).all())  # a crash: at most h / (h - c)
        assert torch.equal(env.reset_mask, d)
        # restarted rows: step 0, the drawn scenario at its t_now
        assert not env.episode_length_buf[d].any() and not env.state.step[d].any()
        assert not env.state.collided.any()
        rows = d.nonzero()[:, 0]
        fresh = env.state.scenario.index(rows)
        assert torch.equal(env.state.agent_state[d], fresh.state_at(fresh.t_now))
        # the others went on exactly as one engine step of the previous state
        with torch.inference_mode():  # the env's state is an inference-mode state
            ref, _ = engine.step(before, hold)
        keep = ~d
        assert torch.equal(env.state.agent_state[keep], ref.agent_state[keep])
        assert torch.equal(env.state.step[keep], ref.step[keep])
        ended |= d
        break
    assert ended.any()


def test_horizon_is_a_time_out_and_every_row_restarts(pool):
    env = PlannerVecEnv(make_cfg(seed=1, horizon=3), pool=pool)
    for _ in range(2):
        _, _, dones, extras = env.step(torch.zeros(B, 2))
        assert not dones.any() and not extras["time_outs"].any()
    _, _, dones, extras = env.step(torch.zeros(B, 2))
    assert dones.all() and extras["time_outs"].all()
    log = extras["log"]
    assert float(log["episode/time_out"]) == 1.0 and float(log["episode/length"]) == 3.0
    assert float(log["episode/collision"]) == 0.0 and float(log["episode/offroad"]) == 0.0
    assert not env.episode_length_buf.any() and env.state.common_step == 0


def test_offroad_ends_the_episode_only_when_configured(pool):
    steer = torch.tensor([[0.0, MAX_STEER]]).expand(B, 2)  # full lock: off the road soon
    env = PlannerVecEnv(make_cfg(horizon=40, end_on_offroad=True), pool=pool)
    for _ in range(40):
        _, _, dones, extras = env.step(steer)
        if dones.any():
            break
    assert dones.any() and not extras["time_outs"].any()
    assert float(extras["log"]["episode/offroad"]) > 0

    env = PlannerVecEnv(make_cfg(horizon=40, end_on_offroad=False), pool=pool)
    for _ in range(40):
        _, r, dones, _ = env.step(steer)
        off = env.state.went_offroad & ~env.state.collided  # rows not reset this step
        if off.any():
            break
    assert off.any() and not dones.bool()[off].any() and bool((r[off] == 0).all())


def test_on_policy_runner_trains_two_iterations_on_the_kinematics_observation(pool):
    env = PlannerVecEnv(make_cfg(horizon=6), pool=pool)
    train_cfg = tiny_train_cfg(OBS_GROUPS)
    runner = OnPolicyRunner(env, train_cfg, log_dir=None, device="cpu")
    runner.learn(2, init_at_random_ep_len=True)
    assert runner.current_learning_iteration == 1
    buf = env.episode_length_buf
    assert ((buf >= 0) & (buf < env.max_episode_length)).all()
    # usable outside inference mode after training
    env.step(torch.zeros(B, 2))


# ------------------------------------------------------------------------------ decision period
def test_a_meta_decision_is_the_action_then_idle_for_the_period(pool):
    """decision_period P: one step(a) = one 0.1 s step with a, P - 1 with IDLE; the reward is
    the mean of the P step rewards (no drive ends here)."""
    P = 5
    meta = dict(horizon=20, action_kind=ActionKind.META, traffic=TrafficMode.IDM)
    slow = PlannerVecEnv(make_cfg(**meta), pool=pool)
    fast = PlannerVecEnv(make_cfg(**meta, decision_period=P), pool=pool)
    a = torch.tensor([[3.0], [0.0], [4.0], [2.0]])  # FASTER, LANE_LEFT, SLOWER, LANE_RIGHT
    idle = torch.full((B, 1), float(MetaAction.IDLE))
    rewards = []
    for k in range(P):
        _, r, d, _ = slow.step(a if k == 0 else idle)
        assert not d.any()
        rewards.append(r)
    _, r, d, extras = fast.step(a)
    assert not d.any() and not extras["time_outs"].any()
    assert torch.equal(fast.state.agent_state, slow.state.agent_state)
    assert torch.equal(fast.episode_length_buf, torch.full((B,), P))
    assert torch.allclose(r, torch.stack(rewards).mean(0), atol=1e-6)


def test_a_drive_that_ends_inside_the_period_ends_there(pool):
    crash = crash_scenario(pool.scenarios.index([1]))
    env = PlannerVecEnv(
        make_cfg(horizon=40, decision_period=20), buffer=ScenarioBuffer(crash, capacity=1)
    )
    ref = PlannerVecEnv(make_cfg(horizon=40), buffer=ScenarioBuffer(crash, capacity=1))
    hold = torch.zeros(B, 2)  # keep speed and heading: into the parked car within 2 s
    rewards, at = [], None
    for k in range(20):
        _, r, d, _ = ref.step(hold)
        rewards.append(r)
        if d.all():
            at = k + 1
            break
    assert at is not None and at < 20
    _, r, d, extras = env.step(hold)
    assert d.all() and not extras["time_outs"].any()
    assert float(extras["log"]["episode/collision"]) == 1.0
    assert float(extras["log"]["episode/length"]) == at  # the crash step, not the period's end
    assert torch.allclose(r, torch.stack(rewards).sum(0) / 20, atol=1e-6)
    assert not env.episode_length_buf.any() and env.state.common_step == 0  # restarted


def test_a_horizon_past_the_log_needs_reactive_traffic(pool):
    window = pool.scenarios.num_steps - 1 - pool.scenarios.t_now
    with pytest.raises(InputError, match="past the scenarios' logged future"):
        PlannerVecEnv(make_cfg(horizon=window + 10), pool=pool)
    env = PlannerVecEnv(make_cfg(horizon=window + 10, traffic=TrafficMode.IDM), pool=pool)
    assert env.max_episode_length == window + 10
    timed_out = torch.zeros(B, dtype=torch.bool)
    for _ in range(window + 10):  # driven past the log's end; only the horizon times out
        before = env.episode_length_buf.clone()
        _, _, _, extras = env.step(torch.zeros(B, 2))
        assert torch.equal(extras["time_outs"], (before == window + 9) & extras["time_outs"])
        timed_out |= extras["time_outs"]
        assert bool(torch.isfinite(env.state.agent_state[env.state.agent_valid]).all())
    assert timed_out.any() and bool((env.episode_length_buf <= window + 9).all())
    with pytest.raises(Exception, match="decision_period"):
        make_cfg(decision_period=0)
