"""The AV's continuous action is held to the bounds highway-env puts on its vehicles (accel
+-``IDMVehicle.ACC_MAX``, steer +-``MAX_STEERING_ANGLE``) and its speed to
``Vehicle.clip_actions``' limits; every clipped step is counted, per row, out to the stress
report and ``marl-edit planner eval``."""

import json
import math
from pathlib import Path

import pytest
import torch

from marl_edit.planners import IDMPlanner
from marl_edit.scenario import Scenario
from marl_edit.sim import SimConfig, observe, reset, rollout, step
from marl_edit.sim.bicycle import (
    HALF_LENGTH,
    MAX_ACCEL,
    MAX_SPEED,
    MAX_STEER,
    MIN_SPEED,
    clip_action,
)
from marl_edit.sim.planner import ActionKind
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road
from marl_edit.testing.planners import ConstantActionPlanner

HUGE = 1e30
DT = 0.1
FLOORED = f"{Path(__file__).resolve().parents[1] / 'planners' / 'plugins' / 'floored.py'}:Floored"


def _alone(n: int, speed: float = 20.0, steps: int = 201) -> Scenario:
    """n copies of the AV alone on a 20 km straight road (nothing to hit)."""
    road = straight_road(length=20_000.0, start=-10_000.0)
    one = make_scenario([AgentSpec(0.0, 4.0, speed=speed)], road, steps=steps)
    return Scenario.stack([one] * n)


def test_clip_action_holds_each_component_to_its_range_and_flags_it():
    assert (MAX_ACCEL, MAX_STEER, MAX_SPEED, MIN_SPEED) == (6.0, math.pi / 3, 40.0, -40.0)
    accel = torch.tensor([HUGE, -HUGE, 0.0, 1.0, 6.0, -6.0, 7.0, math.nan], dtype=torch.float64)
    steer = torch.tensor([0.0, 0.0, HUGE, -HUGE, 0.1, -1.0, 0.0, 0.0], dtype=torch.float64)
    a, s, clipped = clip_action(accel, steer)
    assert a[:7].tolist() == [6.0, -6.0, 0.0, 1.0, 6.0, -6.0, 6.0]
    assert s[:7].tolist() == [0.0, 0.0, math.pi / 3, -math.pi / 3, 0.1, -1.0, 0.0]
    # the bounds themselves are not clipped, nor a NaN (the plug-in checks' business)
    assert clipped.tolist() == [True, True, True, True, False, False, True, False]
    # a bound rounded to float32 (a planner's float32 clamp to MAX_STEER) is no clipped action
    s32 = torch.tensor([MAX_STEER], dtype=torch.float32).double()
    assert s32 > MAX_STEER
    assert not clip_action(torch.zeros(1, dtype=torch.float64), s32)[2].any()


def test_huge_actions_are_clipped_to_the_limits_and_every_step_is_counted():
    actions = torch.tensor(
        [[HUGE, 0.0], [-HUGE, 0.0], [0.0, HUGE], [0.0, -HUGE], [2.0, 0.05], [-6.0, -MAX_STEER]]
    )
    sc = _alone(len(actions))
    out = rollout(sc, ConstantActionPlanner(actions))
    H = out.collision.shape[1]
    assert out.clipped_actions.tolist() == [H, H, H, H, 0, 0]
    assert out.action_clipped[:4].all() and not out.action_clipped[4:].any()
    applied = out.ego_action
    assert torch.equal(applied[0, :, 0], torch.full((H,), MAX_ACCEL))
    assert torch.equal(applied[1, :, 0], torch.full((H,), -MAX_ACCEL))
    assert applied[2, :, 1].tolist() == pytest.approx([MAX_STEER] * H)
    assert applied[3, :, 1].tolist() == pytest.approx([-MAX_STEER] * H)
    assert torch.equal(applied[4:], actions[4:, None].expand(2, H, 2))
    v = out.ego[..., 3]
    # highway-env's soft speed limit: at most one step of MAX_ACCEL past it
    assert float(v.max()) <= MAX_SPEED + MAX_ACCEL * DT + 1e-4
    assert float(v.min()) >= MIN_SPEED - MAX_ACCEL * DT - 1e-4
    assert float(v[0, -1]) == pytest.approx(MAX_SPEED, abs=0.05)  # held at the limit
    assert float(v[1, -1]) == pytest.approx(MIN_SPEED, abs=0.05)
    # full lock is pi/3: yaw rate v sin(beta) / l, beta = atan(tan(pi/3) / 2)
    rate = (out.ego[2, 2, 2] - out.ego[2, 1, 2]) / DT
    beta = math.atan(0.5 * math.tan(math.pi / 3))
    assert float(rate) == pytest.approx(20.0 * math.sin(beta) / HALF_LENGTH, rel=1e-5)


def test_a_collided_av_counts_no_more_clipped_steps():
    # a parked car 30 m ahead: floored, the AV hits it within a second and stops there
    road = straight_road()
    one = make_scenario([AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 4.0)], road, steps=61)
    out = rollout(one, ConstantActionPlanner([HUGE, 0.0]))
    first = int(out.first_collision[0])
    assert 0 <= first < 20
    assert int(out.clipped_actions[0]) == first + 1  # the steps up to the hit, inclusive
    assert not out.action_clipped[0, first + 1 :].any()


def test_planners_within_the_limits_are_never_clipped():
    sc = _alone(3, speed=25.0)
    for planner in (ConstantActionPlanner([-MAX_ACCEL, MAX_STEER]), IDMPlanner()):
        assert rollout(sc, planner).clipped_actions.tolist() == [0, 0, 0]
    state = reset(sc, SimConfig(ActionKind.META))
    _, info = step(state, torch.full((3,), 3))  # FASTER: meta-actions are never clipped
    assert not info.clipped.any()


def test_step_flags_the_rows_it_clipped():
    state = reset(_alone(3), SimConfig())
    action = torch.tensor([[HUGE, 0.0], [0.0, 0.0], [0.0, -HUGE]])
    nxt, info = step(state, action)
    assert info.clipped.tolist() == [True, False, True]
    assert info.action[:, 0].tolist() == [6.0, 0.0, 0.0]
    assert float(nxt.agent_state[0, 0, 3]) == pytest.approx(20.0 + 6.0 * DT)
    assert observe(nxt).ego.shape == (3, 4)


def test_the_stress_report_counts_clipped_actions_per_episode_and_in_total():
    from marl_edit.evaluation import stress_test
    from marl_edit.report.stress import markdown, report

    result = stress_test(
        ConstantActionPlanner([HUGE, 0.0]), episodes=2, num_envs=2, seed=0, pool_size=8
    )
    rows = result.episode_rows
    assert all(r["clipped_actions"] > 0 for r in rows)
    s = result.to_json()
    assert s["stressed"]["clipped_actions"] == sum(r["clipped_actions"] for r in rows)
    assert s["stressed"]["clipped_drives"] == 2
    assert s["stressed"]["clipped_actions_mean"] == pytest.approx(
        s["stressed"]["clipped_actions"] / 2, abs=1e-6
    )
    assert s["base"]["clipped_drives"] == s["base"]["drives"] > 0
    s["out"] = "out"
    assert f"{s['stressed']['clipped_actions']} steps in 2 of 2 drives" in markdown(s)
    assert "clipped actions: stressed" in report(s)

    calm = stress_test(
        ConstantActionPlanner([0.0, 0.0]), episodes=2, num_envs=2, seed=0, pool_size=8
    )
    assert [r["clipped_actions"] for r in calm.episode_rows] == [0, 0]
    assert calm.to_json()["base"]["clipped_actions"] == 0


def test_planner_eval_counts_clipped_steps_in_both_simulators(capsys):
    from marl_edit import cli

    argv = ["planner", "eval", "--planner", FLOORED, "--sim", "both", "--env", "merge-v0"]
    assert cli.main([*argv, "--episodes", "1", "--seed", "0", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    for name, m in s["sims"].items():
        assert m["episode_clipped_actions"] == m["episode_steps"], name
        assert m["clipped_actions"] == m["steps"] and m["clipped_fraction"] == 1.0
    # the same limits in both: the speed stays at highway-env's limit, not 1e29 m/s
    ours, theirs = s["sims"]["marl-edit"]["mean_speed"], s["sims"]["highway-env"]["mean_speed"]
    assert ours <= MAX_SPEED + MAX_ACCEL * DT and theirs <= MAX_SPEED + 1.0
    argv = ["planner", "eval", "--planner", FLOORED, "--sim", "marl-edit", "--env", "merge-v0"]
    assert cli.main([*argv, "--episodes", "1"]) == 0
    head, row = capsys.readouterr().out.splitlines()[1:3]
    assert "clipped" in head and row.split()[-2] == str(s["sims"]["marl-edit"]["steps"])
