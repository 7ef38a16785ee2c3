"""The categorical action distribution for rsl-rl: hand-computed log-prob, entropy and KL,
the mode, sampling frequencies; PPO on PlannerVecEnv with highway-env's meta-actions."""

import copy
import math

import torch
from rsl_rl.runners import OnPolicyRunner

from marl_edit.env import EnvConfig
from marl_edit.env.planner_vec_env import OBS_GROUPS, PlannerEnvConfig, PlannerVecEnv
from marl_edit.models.categorical_distribution import CategoricalDistribution
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.traffic import TrafficMode


def test_log_prob_entropy_kl_and_mode_by_hand():
    d = CategoricalDistribution(1, num_actions=3)
    logits = torch.tensor([[0.0, math.log(2.0), math.log(5.0)]])  # p = 1/8, 2/8, 5/8
    d.update(logits)
    p = torch.tensor([1 / 8, 2 / 8, 5 / 8])
    assert torch.allclose(d.log_prob(torch.tensor([[2.0]])), torch.log(p[2:3]))
    assert torch.allclose(d.entropy, -(p * p.log()).sum().reshape(1))
    assert d.mean.item() == 2.0 and d.deterministic_output(logits).item() == 2.0
    k = torch.arange(3.0)
    assert torch.allclose(d.std, ((p * (k - (p * k).sum()) ** 2).sum()).sqrt().reshape(1, 1))
    (old,) = d.params
    d.update(torch.zeros(1, 3))
    (new,) = d.params
    q = torch.full((3,), 1 / 3)
    assert torch.allclose(
        d.kl_divergence((old,), (new,)), (p * (p.log() - q.log())).sum().reshape(1)
    )
    assert torch.allclose(d.kl_divergence((old,), (old,)), torch.zeros(1))


def test_samples_follow_the_probabilities():
    torch.manual_seed(0)
    d = CategoricalDistribution(1, num_actions=3)
    d.update(torch.log(torch.tensor([[0.1, 0.3, 0.6]])).expand(20000, 3))
    s = d.sample()
    assert s.shape == (20000, 1) and set(s.unique().tolist()) <= {0.0, 1.0, 2.0}
    freq = torch.bincount(s[:, 0].long(), minlength=3).float() / 20000
    assert torch.allclose(freq, torch.tensor([0.1, 0.3, 0.6]), atol=0.02)


def test_ppo_trains_on_meta_actions_and_rows_restart():
    torch.manual_seed(0)
    env_cfg = EnvConfig(pool="highway", pool_size=4, num_envs=8, traffic=TrafficMode.IDM)
    env = PlannerVecEnv(PlannerEnvConfig(env_cfg, horizon=6, action_kind=ActionKind.META))
    assert env.num_actions == 1
    cfg = {
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 1, "num_mini_batches": 2},
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": [16],
            "distribution_cfg": {"class_name": CategoricalDistribution},
        },
        "critic": {"class_name": "MLPModel", "hidden_dims": [16]},
        "obs_groups": copy.deepcopy(OBS_GROUPS),
        "num_steps_per_env": 8,  # past the 6-step horizon: every row restarts (reset_where)
        "save_interval": 100,
    }
    runner = OnPolicyRunner(env, cfg, log_dir=None, device="cpu")
    losses = []
    runner.iteration_callbacks.append(lambda r, it, loss, st: losses.append(loss))
    runner.learn(2)
    assert len(losses) == 2 and all(math.isfinite(v) for loss in losses for v in loss.values())
    # out-of-range and fractional indices are rounded and clipped, never an error
    _, r, _, _ = env.step(torch.tensor([[-3.0], [0.4], [1.6], [9.0], [2.0], [3.0], [4.0], [1.0]]))
    assert torch.isfinite(r).all()
