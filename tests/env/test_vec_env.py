"""The rsl-rl view of the editing core: the VecEnv contract, equality with the core driven
directly, episode counters, logged metrics and a real OnPolicyRunner smoke run."""

import math

import pytest
import torch
from rsl_rl.env import VecEnv
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from marl_edit.edits.action import NUM_PARAMS, from_flat
from marl_edit.edits.base import Op
from marl_edit.env import (
    OBS_GROUPS,
    TERMS,
    EditorCore,
    EditorVecEnv,
    EnvConfig,
    RewardConfig,
    load_pool,
)
from marl_edit.env.vec_env import POLICY_GROUP, POLICY_KEYS
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.testing.rsl_rl import tiny_train_cfg

B = 8
POOL_CFG = EnvConfig(pool="highway", pool_size=8)
NO_ROLLOUT = RewardConfig(use_collision=False)
"""Skips the closed-loop rollout at episode ends (the slow term) where a test does not need it."""


@pytest.fixture(scope="module")
def pool():
    return load_pool(POOL_CFG)


def env_cfg(**kw) -> EnvConfig:
    kw = {"num_envs": B, "keep_logs": False, "max_edits": 3, **kw}
    return EnvConfig(pool="highway", pool_size=8, **kw)


def make_env(pool, **kw) -> EditorVecEnv:
    return EditorVecEnv(env_cfg(**kw), IDMPlanner(), pool=pool)


def flat(meta, agent, params=0.0) -> torch.Tensor:
    """[B, 2 + P] flat actions from per-row meta / agent columns and one parameter value."""
    out = torch.full((B, 2 + NUM_PARAMS), float(params))
    out[:, 0] = torch.as_tensor(meta, dtype=torch.float32)
    out[:, 1] = torch.as_tensor(agent, dtype=torch.float32)
    return out


def random_flat(g: torch.Generator, n: int) -> torch.Tensor:
    """Valid-looking edits of every kind (meta 0..4, agent 1..n-1, params in [-1, 1])."""
    out = torch.rand(B, 2 + NUM_PARAMS, generator=g) * 2 - 1
    out[:, 0] = torch.randint(0, len(Op), (B,), generator=g).float()
    out[:, 1] = torch.randint(1, n, (B,), generator=g).float()
    return out


def test_satisfies_the_installed_rsl_rl_vec_env_interface(pool):
    env = make_env(pool)
    assert isinstance(env, VecEnv) and not getattr(type(env), "__abstractmethods__", None)
    assert env.num_envs == B and env.num_actions == 2 + NUM_PARAMS
    assert env.max_episode_length == 3 and env.device == torch.device("cpu")
    assert isinstance(env.cfg, EnvConfig)
    buf = env.episode_length_buf
    assert buf.shape == (B,) and buf.dtype == torch.long and not buf.any()

    obs = env.get_observations()
    assert isinstance(obs, TensorDict) and tuple(obs.batch_size) == (B,)
    core_obs = env.core.observation()
    assert set(obs.keys()) == set(core_obs) | {POLICY_GROUP}
    policy = obs[POLICY_GROUP]
    assert policy.dtype == torch.float32 and policy.dim() == 2
    assert policy.shape[1] == sum(core_obs[k][0].numel() for k in POLICY_KEYS)
    n_xy = core_obs["agent_xy"][0].numel()
    assert torch.equal(policy[:, :n_xy], core_obs["agent_xy"].reshape(B, -1))
    for k, v in core_obs.items():
        assert obs[k].dtype == (torch.float32 if v.is_floating_point() else v.dtype), k
        assert torch.equal(obs[k], v.to(obs[k].dtype)), k
    assert obs["meta_mask"].dtype == obs["agent_valid"].dtype == torch.bool

    out = env.step(flat(int(Op.TERMINATE), 0))
    assert len(out) == 4
    obs2, rewards, dones, extras = out
    assert isinstance(obs2, TensorDict) and obs2[POLICY_GROUP].shape == policy.shape
    assert rewards.shape == (B,) and rewards.dtype == torch.float32
    assert dones.shape == (B,) and dones.dtype == torch.long and dones.all()
    assert extras["time_outs"].shape == (B,) and extras["time_outs"].dtype == torch.bool
    assert not extras["time_outs"].any()
    with pytest.raises(InputError, match="actions"):
        env.step(torch.zeros(B - 1, env.num_actions))
    with pytest.raises(InputError, match="core"):
        EditorVecEnv(env_cfg(), IDMPlanner(), core=env.core)


def test_same_seed_same_flat_actions_match_the_core_driven_directly(pool):
    cfg = env_cfg(seed=5, max_edits=2)
    env = EditorVecEnv(core=EditorCore(cfg, IDMPlanner(), pool=pool))
    core = EditorCore(cfg, IDMPlanner(), pool=pool)
    g = torch.Generator().manual_seed(1)
    finished = 0
    for _ in range(3):
        actions = random_flat(g, cfg.max_agents)
        obs, rewards, dones, extras = env.step(actions)
        res = core.step(from_flat(actions, cfg.max_agents))
        assert torch.equal(rewards, res.reward)
        assert torch.equal(dones.bool(), res.done)
        assert not extras["time_outs"].any()  # L_max is a true end, never bootstrapped
        for k, v in core.observation().items():
            assert torch.equal(obs[k], v), k
        assert torch.equal(env.episode_length_buf, core.edit_count)
        finished += int(res.done.sum())
    assert finished > 0


def test_episode_length_buf_counts_edits_and_resets_on_done(pool):
    env = make_env(pool, reward=NO_ROLLOUT)
    noop = flat(-1, 0)  # an invalid meta: rejected, but it is still an edit of the episode
    first = flat([int(Op.TERMINATE)] + [-1] * (B - 1), 0)
    env.step(first)
    assert env.episode_length_buf.tolist() == [0] + [1] * (B - 1)
    env.step(noop)
    assert env.episode_length_buf.tolist() == [1] + [2] * (B - 1)
    _, _, dones, extras = env.step(noop)  # rows 1.. reach L_max = 3
    assert dones.tolist() == [0] + [1] * (B - 1)
    assert not extras["time_outs"].any()  # a true end: PPO must not bootstrap it
    assert extras["log"]["episode/time_out"].item() == 1.0
    assert env.episode_length_buf.tolist() == [2] + [0] * (B - 1)

    env.episode_length_buf = torch.full((B,), 2)  # rsl-rl's init_at_random_ep_len writes it
    _, _, dones, extras = env.step(noop)
    assert dones.all() and not env.episode_length_buf.any()
    with pytest.raises(InputError, match="episode_length_buf"):
        env.episode_length_buf = torch.full((B,), 3)


def test_extras_log_has_every_metric_finite_and_episode_ones_only_when_rows_finish(pool):
    env = make_env(pool)
    per_edit = {f"reward/{k}" for k in TERMS if k not in ("risk", "collision")}
    per_edit |= {"reward/total", "accept/all", "action/invalid_meta"}
    finished_keys = {"reward/risk", "reward/collision", "episode/time_out", "episode/n_safe"}
    finished_keys |= {"episode/solvable", "episode/collision", "episode/collision_at_fault"}
    finished_keys |= {"episode/invalid"}

    meta = [i % 4 for i in range(B)]  # every operation but Terminate; nothing finishes
    _, rewards, _, extras = env.step(flat(meta, [1 + i for i in range(B)]))
    log = extras["log"]
    assert per_edit <= set(log) and not finished_keys & set(log)
    assert {f"accept/{o.name.lower()}" for o in Op if o is not Op.TERMINATE} <= set(log)
    assert "accept/terminate" not in log
    assert math.isclose(float(log["reward/total"]), float(rewards.mean()), rel_tol=1e-6)

    _, rewards, dones, extras = env.step(flat(int(Op.TERMINATE), 0))
    log = extras["log"]
    assert dones.all() and per_edit | finished_keys <= set(log)
    assert float(log["accept/terminate"]) == 1.0 and float(log["episode/time_out"]) == 0.0
    for k, v in log.items():
        assert isinstance(v, torch.Tensor) and v.dim() == 0 and math.isfinite(float(v)), k
    assert 0.0 <= float(log["episode/solvable"]) <= 1.0


def test_on_policy_runner_trains_two_iterations_on_the_flat_policy_observation(pool):
    env = make_env(pool, max_edits=2, reward=NO_ROLLOUT)
    train_cfg = tiny_train_cfg(OBS_GROUPS)
    runner = OnPolicyRunner(env, train_cfg, log_dir=None, device="cpu")
    runner.learn(2, init_at_random_ep_len=True)
    assert runner.current_learning_iteration == 1
    buf = env.episode_length_buf
    assert ((buf >= 0) & (buf < env.max_episode_length)).all()
