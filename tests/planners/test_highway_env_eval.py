"""A marl-edit planner driven inside real highway-env, and the same seeds in our simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from marl_edit.planners import IDMPlanner
from marl_edit.planners import highway_env as H
from marl_edit.sim.planner import ActionKind

SHORT = {"duration": 3}  # [s]: 30 steps at 10 Hz
ATOL = 1e-5  # highway-env observes in float32; our view is float64


def _without_wall(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "wall_s"}


def test_evaluate_is_finite_and_deterministic():
    a = H.evaluate(IDMPlanner(), "highway-v0", episodes=2, seed=3, config=SHORT)
    b = H.evaluate(IDMPlanner(), "highway-v0", episodes=2, seed=3, config=SHORT)
    assert _without_wall(a) == _without_wall(b)
    assert a["episodes"] == 2 and a["seed"] == 3 and a["env_id"] == "highway-v0"
    assert a["steps"] == sum(a["episode_steps"]) and 0 < a["steps"] <= 60
    assert 0.0 <= a["collision_rate"] <= 1.0
    assert math.isfinite(a["mean_speed"]) and 10.0 < a["mean_speed"] < 40.0
    assert math.isfinite(a["wall_s"])


def test_evaluate_marl_edit_is_finite_and_deterministic():
    a = H.evaluate_marl_edit(IDMPlanner(), "highway-v0", episodes=2, seed=3, config=SHORT)
    b = H.evaluate_marl_edit(IDMPlanner(), "highway-v0", episodes=2, seed=3, config=SHORT)
    assert _without_wall(a) == _without_wall(b)
    assert a["episode_steps"] == [30, 30] or any(a["episode_crashed"])
    assert math.isfinite(a["mean_speed"]) and 10.0 < a["mean_speed"] < 40.0


def test_initial_scenario_is_highway_env_reset_state():
    kind = ActionKind.CONTINUOUS
    sc, obs_cfg, horizon, end_x = H.initial_scenarios("merge-v0", kind, 1, seed=5)
    env = H.make_env("merge-v0", kind)
    env.reset(seed=5)
    u = env.unwrapped
    vehicles = [u.vehicle] + [v for v in u.road.vehicles if v is not u.vehicle]
    xy = np.array([v.position for v in vehicles])
    np.testing.assert_allclose(sc.agent_xy[0, :, 0].numpy(), xy, atol=1e-12)
    assert sc.region_valid.sum() == len(u.road.objects) == 1  # the obstacle at the ramp's end
    assert horizon == round(H.MAX_DURATION * 10) and end_x == 370.0


@pytest.mark.parametrize("env_id", ["highway-v0", "merge-v0"])
def test_adapter_observation_matches_highway_env_kinematics(env_id):
    """At every step of a drive, the planner's ``Kinematics`` view of the highway-env road
    equals the env's own ``observation_type.observe()`` (features_range cached at reset)."""
    kind = ActionKind.CONTINUOUS
    env = H.make_env(env_id, kind, {"duration": 4})
    env.reset(seed=1)
    view = H.RoadView(env, kind)
    planner = IDMPlanner()
    state = view.sim_state()
    planner.reset(state.scenario, state.geometry)
    seen = 0
    for k in range(40):
        obs = view.observe(k)
        ref = env.unwrapped.observation_type.observe()
        np.testing.assert_allclose(obs.kinematics[0].numpy(), ref, atol=ATOL, rtol=0)
        seen += int(ref[1:, 0].sum())
        action, _ = H.to_env_action(env, kind, planner.act(obs))
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert k >= 20 and seen > 0  # a real drive, with traffic in view


def test_continuous_action_maps_onto_the_normalised_range():
    env = H.make_env("highway-v0", ActionKind.CONTINUOUS, SHORT)
    env.reset(seed=0)
    u, clipped = H.to_env_action(env, ActionKind.CONTINUOUS, torch.tensor([[2.5, -np.pi / 8]]))
    np.testing.assert_allclose(u, [0.5, -0.5], atol=1e-6)
    assert not clipped
    u, clipped = H.to_env_action(env, ActionKind.CONTINUOUS, torch.tensor([[-8.0, 0.0]]))
    np.testing.assert_allclose(u, [-1.0, 0.0])
    assert clipped


def test_non_kinematics_observation_is_refused():
    with pytest.raises(H.HighwayEnvEvalError, match="only 'Kinematics'"):
        H.kinematics_config({"type": "OccupancyGrid"})
    with pytest.raises(H.HighwayEnvEvalError, match="'order'"):
        H.kinematics_config({"type": "Kinematics", "order": "shuffled"})
