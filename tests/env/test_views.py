"""One core, three views: the batched EditorVecEnv and the AEC env (B = 1, its own drive) give
the same rewards, final scenarios and edit logs for the same episodes and actions, and every
log replays its final scenario bit for bit whatever the batch the episode ran in."""

import numpy as np
import pytest
import torch

from marl_edit.edits.action import NUM_PARAMS
from marl_edit.edits.base import Op
from marl_edit.edits.log import replay
from marl_edit.env import EditorVecEnv, EnvConfig, PlannerPolicy, aec_env, load_pool
from marl_edit.env.aec import EDITOR, PLANNER
from marl_edit.env.core import EDIT_INDEX_BITS
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.scenario.scenario import FIELDS

B = 6
POOL_SIZE = 8


def config(**kw) -> EnvConfig:
    return EnvConfig(pool="highway", pool_size=POOL_SIZE, max_edits=4, **kw)


@pytest.fixture(scope="module")
def pool():
    return load_pool(config())


def same_scenario(a, b) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


def valid_actions(obs, g: torch.Generator, reconfigure_share: float = 0.4) -> torch.Tensor:
    """Masked-uniform meta and agent, many Reconfigures (the model-sampled edit), params in
    [-1, 1]. [B, 2 + P]."""
    meta_mask = obs["meta_mask"].float()
    meta = torch.multinomial(meta_mask, 1, generator=g)[:, 0]
    re = (torch.rand(meta.shape, generator=g) < reconfigure_share) & obs["meta_mask"][
        :, int(Op.RECONFIGURE)
    ]
    meta = torch.where(re, int(Op.RECONFIGURE), meta)
    agents = obs["agent_mask"].float()
    agents = torch.where(agents.sum(-1, keepdim=True) > 0, agents, 1.0)
    agent = torch.multinomial(agents, 1, generator=g)[:, 0]
    params = torch.rand(meta.shape[0], NUM_PARAMS, generator=g) * 2 - 1
    return torch.cat([meta[:, None].float(), agent[:, None].float(), params], 1)


def run_vec_env(pool, steps: int):
    """Episodes finished by a B-row EditorVecEnv: per episode its base index, episode seed,
    the flat actions, per-edit reward terms, the final scenario, log and collision flags."""
    env = EditorVecEnv(config(num_envs=B, seed=11), IDMPlanner(), pool=pool)
    g = torch.Generator().manual_seed(4)
    obs = env.reset(seed=11)
    running = [{"actions": [], "terms": []} for _ in range(B)]
    episodes = []
    for _ in range(steps):
        act = valid_actions(obs, g)
        obs, reward, dones, _ = env.step(act)
        res = env.last_result
        for b in range(B):
            running[b]["actions"].append(act[b].clone())
            running[b]["terms"].append({k: float(v[b]) for k, v in res.terms.items()})
        for k, b in enumerate(res.finished.tolist()):
            ep = running[b]
            ep.update(
                base_index=int(res.base_index[b]),
                episode_seed=int(res.seed[b]) >> EDIT_INDEX_BITS,
                final=res.final_scenario.index([k]),
                log=res.finished_logs[b],
                collided=bool(res.collided[b]),
                at_fault=bool(res.collided_at_fault[b]),
                reward=float(reward[b]),
            )
            episodes.append(ep)
            running[b] = {"actions": [], "terms": []}
    return episodes


def run_aec(pool, ep) -> dict:
    """The same episode in the AEC env, the IDM planner driving through the env's own steps."""
    env = aec_env(config(), pool=pool)
    env.reset(options={"base_index": ep["base_index"], "episode_seed": ep["episode_seed"]})
    edits = []
    for a in ep["actions"]:
        assert env.agent_selection == EDITOR
        params = a[2:].numpy().astype(np.float32)
        env.step({"meta": int(a[0]), "agent": int(a[1]), "params": params})
        edits.append((env.rewards[EDITOR], dict(env.infos[EDITOR]["terms"])))
    assert env.agent_selection == PLANNER  # the editor's episode ended with the last action
    policy = PlannerPolicy(IDMPlanner(), env)
    while env.phase == "drive":
        env.step(policy(None))
    return {
        "edits": edits,
        "final": (env.rewards[EDITOR], env.infos[EDITOR]),
        "scenario": env.final_scenario,
        "log": env.edit_log,
    }


def test_vec_env_rows_and_aec_episodes_are_identical_and_logs_replay_bit_for_bit(pool):
    episodes = run_vec_env(pool, steps=10)
    reconfigured = sum(
        r.op == Op.RECONFIGURE and r.accepted for ep in episodes for r in ep["log"].records
    )
    assert len(episodes) >= 8 and reconfigured >= 5, (len(episodes), reconfigured)
    for ep in episodes:
        aec = run_aec(pool, ep)
        # every edit's reward terms (the VecEnv's finishing edit also carries risk + collision)
        assert len(aec["edits"]) == len(ep["terms"])
        for (_r, terms), vec_terms in zip(aec["edits"], ep["terms"], strict=True):
            for k, v in terms.items():
                assert v == vec_terms[k], (k, v, vec_terms[k])
        final_reward, info = aec["final"]
        last = ep["terms"][-1]
        assert info["terms"]["risk"] == last["risk"]
        assert info["terms"]["collision"] == last["collision"]
        assert (info["collided"], info["at_fault"]) == (ep["collided"], ep["at_fault"])
        assert sum(aec["edits"][-1][1].values()) + final_reward == pytest.approx(
            ep["reward"], abs=1e-6
        )
        # the same final scene and the same log, and the log replays it alone (B = 1)
        assert same_scenario(aec["scenario"], ep["final"])
        assert aec["log"].to_json() == ep["log"].to_json()
        base = pool.scenarios.index([ep["base_index"]])
        assert same_scenario(replay(base, ep["log"]), ep["final"])


def test_given_episodes_are_checked(pool):
    env = aec_env(config(), pool=pool)
    with pytest.raises(InputError, match="base_index"):
        env.reset(options={"base_index": POOL_SIZE, "episode_seed": 0})
    with pytest.raises(InputError, match="episode_seed"):
        env.reset(options={"base_index": 0})
    with pytest.raises(InputError, match="both"):
        env.core.reset(base_index=torch.tensor([0]))
