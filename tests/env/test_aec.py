"""The PettingZoo AEC view (editor then planner, B = 1): PettingZoo's own conformance tests on
every pool kind, a full episode with a frozen IDM planner, determinism, the drive reward."""

from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import api_test, seed_test

from marl_edit.edits.action import NUM_PARAMS, from_dict
from marl_edit.env import EditorCore, EditPlannerAEC, EnvConfig, PlannerPolicy, aec_env, load_pool
from marl_edit.env.aec import EDITOR, PLANNER
from marl_edit.planners import IDMPlanner

NGSIM_TRAIN = Path("/work/shared/data/commonroad-ngsim/train")
NGSIM_FILES = [NGSIM_TRAIN / "USA_US101-1_1_T-1.xml", NGSIM_TRAIN / "USA_US101-4_1_T-1.xml"]
POOL_SIZE = 8


def config(pool: str = "highway", **kw) -> EnvConfig:
    return EnvConfig(pool=pool, pool_size=POOL_SIZE, **kw)


@pytest.fixture(scope="module")
def highway_pool():
    return load_pool(config())


def play(env: EditPlannerAEC, seed: int, policy: PlannerPolicy | None = None) -> list[tuple]:
    """One episode: a seeded random editor (masked sampling), ``policy`` or random driving.
    Returns (agent, reward, terminated, truncated, info) of every turn."""
    env.reset(seed=seed)
    for i, agent in enumerate(env.agents):
        env.action_space(agent).seed(seed + i)
    turns = []
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, info = env.last()
        assert env.observation_space(agent).contains(obs)
        turns.append((agent, reward, terminated, truncated, info))
        if terminated or truncated:
            action = None
        elif agent == PLANNER:
            action = policy(obs) if policy is not None else env.action_space(agent).sample()
        else:
            action = env.action_space(agent).sample(info["action_mask"])
        env.step(action)
    return turns


@pytest.mark.parametrize("pool", ["highway", "merge", "intersection"])
def test_pettingzoo_api_test_passes_on_highway_env_pools(pool):
    api_test(aec_env(config(pool)), num_cycles=1000)


@pytest.mark.skipif(
    not all(f.is_file() for f in NGSIM_FILES), reason=f"NGSIM train files absent ({NGSIM_TRAIN})"
)
def test_pettingzoo_api_test_passes_on_ngsim_train_pool():
    spec = "commonroad:" + ",".join(str(f) for f in NGSIM_FILES)
    api_test(aec_env(config(spec)), num_cycles=1000)


def test_pettingzoo_seed_test_passes(highway_pool):
    seed_test(lambda: aec_env(config(), pool=highway_pool), num_cycles=1000)


def test_spaces_are_the_same_objects_and_the_core_is_one_env_without_rollout(highway_pool):
    env = aec_env(config(num_envs=16), pool=highway_pool)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
    assert env.core.num_envs == 1 and not env.config.reward.use_collision
    assert env.core.planner is None  # the drive is the env's own: no planner in the core
    assert env.user_config.reward.use_collision
    planner_box = env.action_space(PLANNER)
    assert planner_box.shape == (2,) and np.allclose(planner_box.high, [5.0, np.pi / 4])


def test_full_episode_random_editor_frozen_idm_planner_reports_final_terms(highway_pool):
    env = aec_env(config(), IDMPlanner(), pool=highway_pool)
    turns = play(env, seed=1, policy=env.frozen_policy())
    assert env.agents == []
    agents = [t[0] for t in turns]
    n_edits = agents.index(PLANNER)
    assert 1 <= n_edits <= env.config.max_edits
    # the editor's last turn is its dead turn: the final terms of the drive
    editor_final = [t for t in turns if t[0] == EDITOR][-1]
    _, reward, terminated, truncated, info = editor_final
    assert terminated and not truncated and info["final"]
    assert set(info["terms"]) == {"risk", "collision"}
    assert info["edit_count"] == n_edits == len(env.edit_log.records)
    assert -1.0 <= info["terms"]["risk"] <= 1.0
    assert info["terms"]["collision"] == float(info["at_fault"])
    planner_final = turns[-1]
    assert planner_final[0] == PLANNER and (planner_final[2] or planner_final[3])
    assert planner_final[2] == info["collided"]
    assert info["drive_steps"] == sum(1 for t in turns if t[0] == PLANNER) - 1
    for agent, r, *_, inf in turns:
        if agent == PLANNER and "terms" in inf:
            assert 0.0 <= r <= 1.0 and set(inf["terms"]) == {"collision", "high_speed", "on_road"}
    # the frozen editor scene is what the editor sees at the end
    assert env.final_scenario is not None
    assert int(env.observe(EDITOR)["edit_count"][0]) == n_edits


def test_same_seed_twice_identical_rewards_infos_and_the_core_risk(highway_pool):
    runs = []
    for _ in range(2):
        env = aec_env(config(max_edits=3), pool=highway_pool)
        runs.append(play(env, seed=7, policy=PlannerPolicy(IDMPlanner(), env)))
    assert [t[:4] for t in runs[0]] == [t[:4] for t in runs[1]]
    assert [t[4]["terms"] for t in runs[0] if "terms" in t[4]] == [
        t[4]["terms"] for t in runs[1] if "terms" in t[4]
    ]
    # the editor's final risk is the core's finishing-step risk for the same actions
    env = aec_env(config(max_edits=3), pool=highway_pool)
    env.reset(seed=7)
    env.action_space(EDITOR).seed(7)
    core = EditorCore(env.config, IDMPlanner(), pool=highway_pool)
    core.reset(seed=7)
    while env.agent_selection == EDITOR:
        action = env.action_space(EDITOR).sample(env.infos[EDITOR]["action_mask"])
        env.step(action)
        out = core.step(from_dict(action, env.num_slots))
    assert bool(out.done[0])
    policy = PlannerPolicy(IDMPlanner(), env)
    while not env.terminations[EDITOR]:
        env.step(policy(None))
    assert env.infos[EDITOR]["terms"]["risk"] == float(out.terms["risk"][0])


def test_malformed_editor_action_is_a_rejected_edit_and_bad_planner_action_raises(highway_pool):
    env = aec_env(config(), pool=highway_pool)
    env.step({"meta": 0, "agent": 99, "params": np.zeros(NUM_PARAMS, np.float32)})
    info = env.infos[EDITOR]
    assert info["reason"] == "BAD_INDEX" and not info["accepted"]
    assert env.rewards[EDITOR] == -env.config.reward.r_bad
    env.step({"meta": 4, "agent": 0, "params": np.zeros(NUM_PARAMS, np.float32)})  # Terminate
    assert env.agent_selection == PLANNER
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    env.step(np.array([100.0, -100.0]))  # clipped to the Box
    assert env.infos[PLANNER]["step"] == 1


def test_consecutive_episodes_reset_without_seed_continue_the_core_generator(highway_pool):
    env = aec_env(config(max_edits=2), pool=highway_pool)
    for k in range(3):
        env.reset(seed=3) if k == 0 else env.reset()
        for agent in env.agent_iter():
            _, _, terminated, truncated, info = env.last()
            if terminated or truncated:
                action = None
            elif agent == PLANNER:
                action = np.zeros(2, np.float32)
            else:
                action = env.action_space(agent).sample(info["action_mask"])
            env.step(action)
        assert env.agents == [] and env.drive_id == k + 1
    assert env.phase == "done"


# ------------------------------------------------------------------------------ meta planners
def test_a_meta_planner_makes_the_planner_agent_discrete(highway_pool):
    """With a META frozen planner (the shipped ``ppo``) the planner agent acts Discrete(5):
    PettingZoo's api_test passes, the frozen policy drives whole episodes, and an index outside
    0..4 is a clear error."""
    import gymnasium as gym

    from marl_edit.planners import load

    ppo = load("ppo")
    api_test(aec_env(config(), ppo, pool=highway_pool), num_cycles=300)
    env = aec_env(config(), ppo, pool=highway_pool)
    assert env.action_space(PLANNER) == gym.spaces.Discrete(5)
    policy = PlannerPolicy(ppo, env)
    for seed in range(3):
        turns = play(env, seed, policy)
        final = [t[4] for t in turns if t[0] == EDITOR and t[4].get("final")]
        steps = [t for t in turns if t[0] == PLANNER and t[4]["step"] > 0]
        assert len(final) == 1 and final[0]["drive_steps"] == len(steps) >= 1
        assert turns[-1][2] or turns[-1][3]
    env.reset(seed=0)
    while env.agent_selection != PLANNER:  # Terminate: the drive starts
        env.step(from_dict({"op": "terminate"}, env.num_slots))
    for bad in (5, -1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="meta-action index in 0..4"):
            env.step(bad)
    with pytest.raises(ValueError, match="acts continuous, the env's planner agent meta"):
        PlannerPolicy(IDMPlanner(), env)
