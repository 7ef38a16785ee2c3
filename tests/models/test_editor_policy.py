"""Hybrid-action actor / critic and their distribution: masks, densities by hand, entropy and KL
identities, degenerate rows, the layout contract with the edits, and a PPO smoke run through
rsl-rl's unmodified OnPolicyRunner."""

import copy
import math
import time

import pytest
import torch
from rsl_rl.runners import OnPolicyRunner

from marl_edit.config import ConfigError
from marl_edit.edits.action import NUM_OPS, NUM_PARAMS
from marl_edit.edits.base import Op
from marl_edit.env import EnvConfig, RewardConfig
from marl_edit.env.vec_env import POLICY_KEYS, EditorVecEnv
from marl_edit.models import VectorNet, VectorNetConfig, save_encoder
from marl_edit.models.editor_policy import (
    EDITOR_OBS_GROUPS,
    EDITOR_OBS_KEYS,
    EditorActor,
    EditorCritic,
)
from marl_edit.models.hybrid_distribution import FALLBACK_SLOT, MASKED_LOGIT, HybridDistribution
from marl_edit.planners import IDMPlanner

ENC = {"hidden": 16, "subgraph_layers": 2, "heads": 2, "ffn": 32}
M = NUM_OPS


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small tensors: one intra-op thread is faster than two contended ones (restored after)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def env(one_thread):
    torch.manual_seed(0)
    cfg = EnvConfig(
        pool="highway",
        pool_size=8,
        num_envs=8,
        max_edits=3,
        reward=RewardConfig(use_collision=False),
    )
    return EditorVecEnv(cfg, IDMPlanner())


@pytest.fixture()
def obs(env):
    return env.get_observations().clone()


def actor_for(obs, seed=0, **kw):
    torch.manual_seed(seed)
    groups = copy.deepcopy(EDITOR_OBS_GROUPS)
    return EditorActor(obs, groups, "actor", 2 + NUM_PARAMS, encoder=ENC, hidden_dims=[16], **kw)


def critic_for(obs, seed=1):
    torch.manual_seed(seed)
    groups = copy.deepcopy(EDITOR_OBS_GROUPS)
    return EditorCritic(obs, groups, "critic", 1, encoder=ENC, hidden_dims=[16])


def packed(meta, mu, ptr, meta_mask=None, ptr_mask=None) -> torch.Tensor:
    meta, mu, ptr = (torch.as_tensor(x, dtype=torch.float32) for x in (meta, mu, ptr))
    if meta_mask is not None:
        meta = torch.where(torch.as_tensor(meta_mask), meta, MASKED_LOGIT)
    if ptr_mask is not None:
        ptr = torch.where(torch.as_tensor(ptr_mask), ptr, MASKED_LOGIT)
    return torch.cat([meta, mu, ptr], -1)


def dist(P=2, **kw) -> HybridDistribution:
    return HybridDistribution(2 + P, **kw)


# ----------------------------------------------------------------------------- layout contract
def test_layout_matches_the_edits_and_the_env(env):
    """The constants passed by config equal the edits' (models may not import edits)."""
    d = HybridDistribution(env.num_actions)
    assert d.num_meta == M == 5 and d.num_params == NUM_PARAMS == env.num_actions - 2
    assert d.needs_pointer.nonzero()[:, 0].tolist() == [Op.PERTURB, Op.RECONFIGURE]
    assert tuple(EDITOR_OBS_KEYS) == tuple(POLICY_KEYS)


# ----------------------------------------------------------------------------- masks
def test_masked_meta_and_pointer_are_never_sampled(obs):
    actor = actor_for(obs)
    B, N = obs["agent_mask"].shape
    meta_mask = torch.zeros(B, M, dtype=torch.bool)
    meta_mask[:, Op.TERMINATE] = True
    meta_mask[::2, Op.PERTURB] = True
    meta_mask[1::2, Op.ADD] = True
    agent_mask = torch.zeros(B, N, dtype=torch.bool)
    agent_mask[:, 1] = True
    agent_mask[::2, 2] = True
    obs["meta_mask"], obs["agent_mask"] = meta_mask, agent_mask
    with torch.no_grad():
        out = actor.head_output(obs).repeat(125, 1)  # 1000 rows
        actor.distribution.update(out)
        a = actor.distribution.sample()
    mm, am = meta_mask.repeat(125, 1), agent_mask.repeat(125, 1)
    f, slot = a[:, 0].long(), a[:, 1].long()
    assert (a[:, 0] == f).all() and (a[:, 1] == slot).all()
    assert mm.gather(1, f[:, None]).all()
    assert am.gather(1, slot[:, None]).all()
    assert (a[:, 2:].abs() < 1).all()
    # both valid choices do occur (the masks are not over-restrictive)
    assert set(f[::2].tolist()) == {Op.PERTURB, Op.TERMINATE}
    assert set(slot[::2].tolist()) == {1, 2}


def test_only_terminate_valid_and_no_slot_is_finite(obs):
    actor = actor_for(obs)
    obs["meta_mask"] = torch.zeros_like(obs["meta_mask"])
    obs["meta_mask"][:, Op.TERMINATE] = True
    obs["agent_mask"] = torch.zeros_like(obs["agent_mask"])
    a = actor(obs, stochastic_output=True)
    d = actor.distribution
    assert (a[:, 0] == Op.TERMINATE).all() and (a[:, 1] == FALLBACK_SLOT).all()
    lp, parts = actor.get_output_log_prob(a), d.entropy_parts()
    assert torch.isfinite(lp).all() and torch.isfinite(actor.output_entropy).all()
    assert torch.allclose(parts["meta"], torch.zeros(len(a)), atol=1e-6)
    assert (parts["pointer"] == 0).all()
    assert (d.log_prob_parts(a)["pointer"] == 0).all()
    # a pointer-needing action on such a row still has no pointer term (no slot to point at)
    a2 = a.clone()
    a2[:, 0] = Op.PERTURB
    assert (d.log_prob_parts(a2)["pointer"] == 0).all()
    lp.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in actor.parameters() if p.grad is not None)


# ----------------------------------------------------------------------------- densities
META = [0.0, 1.0, 2.0, 7.0, 0.5]
META_MASK = [True, True, True, False, True]
PTR = [0.2, -1.0, 3.0]
PTR_MASK = [True, True, False]
MU = [0.1, -0.4]


def hand_log_softmax(logits, mask, k):
    z = sum(math.exp(x) for x, ok in zip(logits, mask, strict=True) if ok)
    return logits[k] - math.log(z)


def hand_normal(x, mu, s):
    return -((x - mu) ** 2) / (2 * s * s) - math.log(s) - 0.5 * math.log(2 * math.pi)


@pytest.mark.parametrize("squash", [True, False])
def test_log_prob_matches_a_hand_computation(squash):
    d = dist(init_std=0.5, squash=squash)
    d.update(packed([META], [MU], [PTR], [META_MASK], [PTR_MASK]).expand(3, -1))
    acts = torch.tensor([[2.0, 1.0, 0.3, -0.5], [1.0, 1.0, 0.3, -0.5], [0.0, 0.0, 0.9, 0.0]])
    got = d.log_prob(acts)
    s = 0.5
    for i, (f, a, *x) in enumerate(acts.tolist()):
        want = hand_log_softmax(META, META_MASK, int(f))
        if int(f) in (Op.PERTURB, Op.RECONFIGURE):
            want += hand_log_softmax(PTR, PTR_MASK, int(a))
        for xj, mj in zip(x, MU, strict=True):
            if squash:
                u = math.atanh(xj)
                want += hand_normal(u, mj, s) - math.log(1 - xj * xj)
            else:
                want += hand_normal(xj, mj, s)
        assert got[i].item() == pytest.approx(want, abs=1e-4), i


def test_squashed_density_integrates_to_one():
    """The tanh change of variables is right: q(x) on a fine grid of (-1, 1) sums to 1."""
    d = dist(P=1, init_std=0.7)
    x = torch.linspace(-1 + 1e-4, 1 - 1e-4, 200001)
    acts = torch.stack([torch.full_like(x, Op.ADD), torch.zeros_like(x), x], -1)
    row = packed([META], [[0.4]], [PTR], [META_MASK], [PTR_MASK])
    d.update(row.expand(len(x), -1))
    q = d.log_prob_parts(acts)["params"].exp()
    assert (q * (x[1] - x[0])).sum().item() == pytest.approx(1.0, abs=2e-3)


def test_entropy_parts_sum_to_entropy_and_match_hand_values():
    d = dist(init_std=0.5)
    d.update(packed([META], [MU], [PTR], [META_MASK], [PTR_MASK]))
    parts = d.entropy_parts()
    assert torch.allclose(parts["meta"] + parts["pointer"] + parts["params"], d.entropy)
    p = torch.softmax(torch.tensor([x for x, ok in zip(META, META_MASK, strict=True) if ok]), -1)
    h_meta = -(p * p.log()).sum()
    q = torch.softmax(torch.tensor([x for x, ok in zip(PTR, PTR_MASK, strict=True) if ok]), -1)
    w = torch.softmax(torch.tensor(META).masked_fill(~torch.tensor(META_MASK), -1e9), -1)
    w = w[Op.PERTURB] + w[Op.RECONFIGURE]
    assert parts["meta"].item() == pytest.approx(h_meta.item(), abs=1e-5)
    assert parts["pointer"].item() == pytest.approx((w * -(q * q.log()).sum()).item(), abs=1e-5)
    h_gauss = 2 * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(0.5))
    assert parts["params"].item() == pytest.approx(h_gauss, abs=1e-5)


def test_kl_is_zero_for_equal_and_positive_for_different_params():
    d = dist(init_std=0.5)
    d.update(packed([META, META], [MU, MU], [PTR, PTR], [META_MASK] * 2, [PTR_MASK] * 2))
    old = tuple(p.clone() for p in d.params)
    assert torch.allclose(d.kl_divergence(old, old), torch.zeros(2), atol=1e-6)
    # change each factor alone: each KL is > 0
    for i, delta in ((0, [0.0, 0.0, 1.0, 0.0, 0.0]), (1, [1.5, 0.0, 0.0]), (2, [0.3, 0.0])):
        new = [p.clone() for p in old]
        new[i] = new[i] + torch.tensor(delta)
        kl = d.kl_divergence(old, tuple(new))
        assert (kl > 1e-4).all() and torch.isfinite(kl).all(), i
    new = [p.clone() for p in old]
    new[3] = new[3] * 1.5
    assert (d.kl_divergence(old, tuple(new)) > 1e-4).all()
    # the meta part is the categorical KL over the valid entries
    new = [p.clone() for p in old]
    new[0] = new[0] + torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])
    new[1] = old[1]
    valid = torch.tensor(META_MASK)
    want = torch.distributions.kl_divergence(
        torch.distributions.Categorical(logits=old[0][0, valid]),
        torch.distributions.Categorical(logits=new[0][0, valid]),
    )
    assert d.kl_divergence(old, tuple(new))[0].item() == pytest.approx(want.item(), abs=1e-6)


def test_deterministic_output_is_the_mode(obs):
    actor = actor_for(obs)
    with torch.no_grad():
        mode = actor(obs)
        actor(obs, stochastic_output=True)
    d = actor.distribution
    meta_logits, ptr_logits, mu, _ = d.params
    assert torch.equal(mode[:, 0].long(), meta_logits.argmax(-1))
    any_slot = obs["agent_mask"].any(-1)
    want_slot = torch.where(any_slot, ptr_logits.argmax(-1), FALLBACK_SLOT)
    assert torch.equal(mode[:, 1].long(), want_slot)
    assert torch.allclose(mode[:, 2:], torch.tanh(mu))
    assert torch.equal(mode, d.mean)
    assert torch.equal(mode, d.as_deterministic_output_module()(actor.head_output(obs).detach()))
    # on a hand-made row as well
    d2 = dist()
    out = d2.deterministic_output(packed([META], [MU], [PTR], [META_MASK], [PTR_MASK]))
    assert out[0, :2].tolist() == [2.0, 0.0]


# ----------------------------------------------------------------------------- degenerate rows
def test_all_padding_rows_are_finite(obs):
    actor, critic = actor_for(obs), critic_for(obs)
    for k in ("agent_valid", "lane_valid", "region_valid", "agent_mask", "meta_mask"):
        obs[k] = torch.zeros_like(obs[k])
    obs["meta_mask"][:, Op.TERMINATE] = True
    a = actor(obs, stochastic_output=True)
    v = critic(obs)
    assert v.shape == (len(a), 1)
    for t in (a, v, actor.get_output_log_prob(a), actor.output_entropy, actor(obs)):
        assert torch.isfinite(t).all()
    (actor.get_output_log_prob(a).sum() + v.sum()).backward()
    for m in (actor, critic):
        assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


# ----------------------------------------------------------------------------- config
def test_config_errors_and_pretrained_encoder(obs, tmp_path):
    groups = {"actor": ["policy"], "critic": ["policy"]}
    with pytest.raises(ValueError, match="lacks the structured keys"):
        EditorActor(obs, groups, "actor", 2 + NUM_PARAMS, encoder=ENC)
    with pytest.raises(ConfigError, match="encoder.bogus"):
        EditorActor(obs, EDITOR_OBS_GROUPS, "actor", 2 + NUM_PARAMS, encoder={"bogus": 1})
    with pytest.raises(ValueError, match="obs_normalization"):
        EditorCritic(obs, EDITOR_OBS_GROUPS, "critic", 1, obs_normalization=True)
    with pytest.raises(ValueError, match="pointer_metas"):
        HybridDistribution(2 + NUM_PARAMS, pointer_metas=(7,))
    torch.manual_seed(3)
    enc = VectorNet(VectorNetConfig(**ENC))
    path = save_encoder(enc, tmp_path / "enc.pt")
    actor = EditorActor(obs, EDITOR_OBS_GROUPS, "actor", 2 + NUM_PARAMS, encoder_path=path)
    for a, b in zip(actor.encoder.state_dict().values(), enc.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ConfigError, match="differs"):
        EditorActor(
            obs,
            EDITOR_OBS_GROUPS,
            "actor",
            2 + NUM_PARAMS,
            encoder={"hidden": 32},
            encoder_path=path,
        )


# ----------------------------------------------------------------------------- PPO smoke
def test_on_policy_runner_trains_the_hybrid_actor_and_critic(env):
    torch.manual_seed(0)
    cfg = {
        "algorithm": {
            "class_name": "PPO",
            "num_learning_epochs": 1,
            "num_mini_batches": 2,
            "learning_rate": 1e-3,
            "schedule": "adaptive",  # exercises get_kl_divergence
            "desired_kl": 0.01,
        },
        # a class object and a "module:Class" string both resolve in rsl-rl's resolve_class
        "actor": {
            "class_name": EditorActor,
            "encoder": ENC,
            "hidden_dims": [16],
            "distribution_cfg": {"class_name": HybridDistribution, "init_std": 0.5},
        },
        "critic": {
            "class_name": "marl_edit.models.editor_policy:EditorCritic",
            "encoder": ENC,
            "hidden_dims": [16],
        },
        "obs_groups": copy.deepcopy(EDITOR_OBS_GROUPS),
        "num_steps_per_env": 4,
        "save_interval": 100,
    }
    runner = OnPolicyRunner(env, cfg, log_dir=None, device="cpu")
    assert isinstance(runner.alg.actor, EditorActor) and isinstance(runner.alg.critic, EditorCritic)
    losses = []
    runner.iteration_callbacks.append(lambda r, it, loss, stats: losses.append((loss, stats)))
    actor0 = [p.detach().clone() for p in runner.alg.actor.parameters()]
    critic0 = [p.detach().clone() for p in runner.alg.critic.parameters()]
    t0 = time.perf_counter()
    runner.learn(2)
    wall = time.perf_counter() - t0
    print(f"hybrid PPO smoke: 2 iterations x 4 steps x 8 envs in {wall:.2f} s")
    assert len(losses) == 2
    for loss, stats in losses:
        assert all(math.isfinite(v) for v in loss.values()), loss
        assert math.isfinite(stats["Model/mean_policy_std"])

    def moved(m, p0):
        return sum((p - q).abs().sum().item() for p, q in zip(m.parameters(), p0, strict=True))

    assert moved(runner.alg.actor, actor0) > 0
    assert moved(runner.alg.critic, critic0) > 0
    assert runner.alg.actor.distribution.log_std.grad is not None
