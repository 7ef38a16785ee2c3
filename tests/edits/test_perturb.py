"""PerturbAgent on hand-built scenes: replay, feasibility, what changes, rejections, batching."""

from __future__ import annotations

import math

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.edits import base
from marl_edit.edits import perturb as P
from marl_edit.edits.base import Reason
from marl_edit.scenario import AgentType, Scenario
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim.rules import KinematicLimits, kinematic_infeasibility
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road
from marl_edit.testing.plausibility import transform

T_NOW, STEPS = 10, 61
STRAIGHT = (1, 2, 3)
"""Agents of :func:`scene` on straight constant-acceleration tracks."""
CURVED = (4, 5)
"""Agents of :func:`scene` on circle arcs."""
PEDESTRIAN = 6


def scene(dtype: torch.dtype = torch.float32) -> Scenario:
    """AV + five cars (accelerating, braking, stopping, two on circle arcs) + a pedestrian."""
    agents = [
        AgentSpec(0.0, 4.0, speed=15.0),  # AV
        AgentSpec(30.0, 4.0, speed=12.0, accel=0.5),
        AgentSpec(-20.0, 0.0, speed=20.0, accel=-1.0),
        AgentSpec(10.0, 8.0, speed=2.0, accel=-0.3),  # stops 6.7 s after t_now: slow throughout
        AgentSpec(50.0, 8.0, speed=25.0),  # replaced by an arc below
        AgentSpec(-40.0, 0.0, speed=10.0),  # replaced by an arc below
        AgentSpec(60.0, -3.0, kind=AgentType.PEDESTRIAN),
    ]
    sc = make_scenario(agents, straight_road(3), steps=STEPS, t_now=T_NOW, dtype=torch.float64)
    t = (torch.arange(STEPS, dtype=torch.float64) - T_NOW) * sc.dt
    xy, yaw, v = sc.agent_xy.clone(), sc.agent_yaw.clone(), sc.agent_speed.clone()
    # constant speed v0 and yaw rate w (yaw = the direction of travel, as in recorded logs)
    for i, (v0, w) in zip(CURVED, ((25.0, 0.1), (10.0, -0.3)), strict=True):
        x0, y0 = agents[i].x, agents[i].y
        xy[0, i, :, 0] = x0 + v0 / w * torch.sin(w * t)
        xy[0, i, :, 1] = y0 + v0 / w * (1 - torch.cos(w * t))
        yaw[0, i], v[0, i] = w * t, v0
    return sc.replace(agent_xy=xy, agent_yaw=yaw, agent_speed=v).to(dtype=dtype).validate()


MECHANICS = P.PerturbConfig(check_road=False)
"""The mechanics tests steer cars anywhere (the road check has its own test)."""


def run(sc: Scenario, agent, params, cfg: P.PerturbConfig = MECHANICS):
    b = sc.batch_size
    agent = torch.as_tensor(agent, dtype=torch.long).expand(b)
    params = torch.as_tensor(params, dtype=torch.float32).expand(b, P.NUM_PARAMS)
    res = P.apply(sc, agent, params, cfg, seed=torch.arange(b))
    res.scenario.validate()
    return res


def same(a: Scenario, b: Scenario) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


def error(a: Scenario, b: Scenario, agent: int) -> torch.Tensor:
    """Largest position difference of one agent over time [m]. Shape: [B]."""
    return (a.agent_xy[:, agent] - b.agent_xy[:, agent]).norm(dim=-1).amax(-1)


# ------------------------------------------------------------------------------ contract
def test_param_names_and_config_checks():
    assert P.NUM_PARAMS == len(P.PARAM_NAMES) == 6
    with pytest.raises(ConfigError, match="max_accel_offset"):
        P.PerturbConfig(max_accel_offset=-1.0)
    with pytest.raises(ConfigError, match="max_steer_offset"):
        P.PerturbConfig(max_steer_offset=math.inf)
    with pytest.raises(ConfigError, match="limit_share"):
        P.PerturbConfig(limit_share=1.5)
    with pytest.raises(ConfigError, match="limit_share"):
        P.PerturbConfig(limit_share=0.0)
    with pytest.raises(ConfigError, match="limits.max_yaw_rate"):
        P.PerturbConfig(limits=KinematicLimits(max_yaw_rate=0.0))
    for bad in (math.nan, 0.0, -1.0, True):
        with pytest.raises(ConfigError, match="max_lateral_accel"):
            P.PerturbConfig(max_lateral_accel=bad)


def test_the_steer_offset_bound_keeps_the_lateral_acceleration_at_speed():
    """|d_off| <= min(max_steer_offset, delta(a_lat, u0)): the offset alone turns the bicycle
    with at most max_lateral_accel (u0^2 sin(beta) / l_half); ``inf`` keeps the fixed bound."""
    from marl_edit.sim.bicycle import HALF_LENGTH

    u0 = torch.tensor([0.0, 2.0, 10.0, 25.0, 40.0], dtype=torch.float64)
    cfg = P.PerturbConfig(max_steer_offset=0.15, max_lateral_accel=2.0)
    s = P.steer_offset_bound(u0, cfg)
    assert s[:2].tolist() == [0.15, 0.15]  # slow: the fixed cap binds
    beta = torch.atan(0.5 * torch.tan(s[2:]))
    lat = u0[2:].square() * torch.sin(beta) / HALF_LENGTH
    torch.testing.assert_close(lat, torch.full_like(lat, 2.0))
    assert (s[2:].diff() < 0).all() and s[3] < 0.02  # 25 m/s: about 0.016 rad
    fixed = P.steer_offset_bound(u0, P.PerturbConfig(max_lateral_accel=math.inf))
    assert fixed.tolist() == [0.15] * 5


def test_knot_weights_interpolate_linearly():
    w = base.knot_weights(5, 3, torch.float64, "cpu")
    values = w @ torch.tensor([0.0, 1.0, 4.0], dtype=torch.float64)
    assert values.tolist() == [0.0, 0.5, 1.0, 2.5, 4.0]
    assert base.knot_weights(1, 3, torch.float64, "cpu").tolist() == [[1.0, 0.0, 0.0]]


# ------------------------------------------------------------------------------ replay
@pytest.mark.parametrize("agent", STRAIGHT + CURVED)
def test_zero_params_replay_the_log(agent):
    # The constant-acceleration tracks move 0.125 m .. 0.25 m off over 5 s if the speed channel
    # is integrated with explicit Euler, and the arcs 0.6 m .. 2.7 m if the logged yaw is taken
    # for the bicycle's body yaw; the position inversion replays both to float rounding.
    sc = scene()
    res = run(sc, agent, torch.zeros(1, P.NUM_PARAMS))
    assert res.reason.tolist() == [Reason.OK]
    assert error(res.scenario, sc, agent).item() < 1e-3
    speed = res.scenario.agent_speed[0, agent, T_NOW + 1 :] - sc.agent_speed[0, agent, T_NOW + 1 :]
    assert speed.abs().max().item() < 0.1  # travel speed of the next step vs logged speed


def test_accel_offsets_speed_up_or_slow_down_the_agent():
    sc = scene()
    faster = run(sc, 1, [[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]]).scenario
    slower = run(sc, 1, [[-1.0, -1.0, -1.0, 0.0, 0.0, 0.0]]).scenario
    # +3 m/s^2 for 5 s: 0.5 a t^2 = 37.5 m ahead (Euler: a dt^2 F (F - 1) / 2 = 36.75 m)
    ahead = faster.agent_xy[0, 1, -1, 0] - sc.agent_xy[0, 1, -1, 0]
    behind = sc.agent_xy[0, 1, -1, 0] - slower.agent_xy[0, 1, -1, 0]
    assert abs(ahead.item() - 36.75) < 0.05 and abs(behind.item() - 36.75) < 0.05
    assert torch.allclose(faster.agent_xy[0, 1, :, 1], sc.agent_xy[0, 1, :, 1])  # still straight
    # braking hard stops the slow car and keeps it stopped (speed never below 0)
    stopped = run(sc, 3, [[-1.0, -1.0, -1.0, 0.0, 0.0, 0.0]]).scenario
    assert stopped.agent_speed[0, 3, T_NOW + 1 :].min().item() == 0.0
    assert stopped.agent_speed[0, 3, -1].item() == 0.0


def test_steer_offsets_turn_towards_their_sign():
    sc = scene()
    right = run(sc, 1, [[0.0, 0.0, 0.0, 0.2, 0.2, 0.2]]).scenario  # +delta: towards +y
    left = run(sc, 1, [[0.0, 0.0, 0.0, -0.2, -0.2, -0.2]]).scenario
    dy_right = (right.agent_xy[0, 1, -1, 1] - sc.agent_xy[0, 1, -1, 1]).item()
    dy_left = (left.agent_xy[0, 1, -1, 1] - sc.agent_xy[0, 1, -1, 1]).item()
    assert dy_right > 1.0 and dy_left < -1.0
    assert abs(dy_right + dy_left) < 1e-3  # mirror images
    assert right.agent_yaw[0, 1, -1].item() > 0.1


# ------------------------------------------------------------------------------ feasibility
def test_random_perturbations_never_break_the_limits():
    sc = scene()
    n = 1000
    g = torch.Generator().manual_seed(0)
    agent = torch.tensor(STRAIGHT + CURVED)[torch.randint(0, 5, (n,), generator=g)]
    params = torch.rand(n, P.NUM_PARAMS, generator=g) * 2 - 1
    big = sc.index([0] * n)
    # by construction: without the safety net, still nothing new for the rule to flag
    cfg = P.PerturbConfig(check_rule=False, check_road=False)
    res = P.apply(big, agent, params, cfg, seed=torch.arange(n))
    out = res.scenario.validate()
    assert res.accepted.all()
    assert not P.new_infeasible_steps(out, big, agent, cfg.limits).any()
    assert not kinematic_infeasibility(out).any.any()  # the log is clean, so is the edit
    # ... so the safety net rejects none of them
    assert P.apply(big, agent, params, MECHANICS, seed=torch.arange(n)).accepted.all()
    # only the selected agent's future changed; it is valid over the whole future
    edited = torch.arange(sc.num_agents)[None] == agent[:, None]  # [n, N]
    for name in ("agent_xy", "agent_yaw", "agent_speed", "agent_valid"):
        a, b = getattr(out, name), getattr(big, name)
        assert torch.equal(a[~edited], b[~edited]), name  # other agents and the AV, bit for bit
        assert torch.equal(a[edited][:, : T_NOW + 1], b[edited][:, : T_NOW + 1]), name
    assert out.agent_valid[edited][:, T_NOW + 1 :].all()
    for name in set(FIELDS) - {"agent_xy", "agent_yaw", "agent_speed", "agent_valid"}:
        assert torch.equal(getattr(out, name), getattr(big, name)), name
    assert res.agent.tolist() == agent.tolist()


def test_rule_helper_flags_only_what_the_edit_broke():
    sc = scene()
    jump = sc.agent_xy.clone()
    jump[0, 2, 30:, 0] += 2.0  # a 2 m teleport: 20 m/s for one step
    bad = sc.replace(agent_xy=jump)
    for agent, expect in ((2, True), (1, False)):
        new = P.new_infeasible_steps(bad, sc, torch.tensor([agent]), KinematicLimits())
        assert bool(new.any()) == expect
        assert not P.new_infeasible_steps(sc, sc, torch.tensor([agent]), KinematicLimits()).any()


# ------------------------------------------------------------------------------ rejections
@pytest.mark.parametrize(
    ("agent", "value", "reason"),
    [
        (0, 0.5, Reason.AV_SELECTED),
        (-1, 0.5, Reason.BAD_INDEX),
        (9, 0.5, Reason.BAD_INDEX),
        (8, 0.5, Reason.EMPTY_SLOT),  # a padded slot
        (PEDESTRIAN, 0.5, Reason.NOT_VEHICLE),
        (1, math.nan, Reason.BAD_NUMBER),
        (1, math.inf, Reason.BAD_NUMBER),
        (1, -math.inf, Reason.BAD_NUMBER),
        (1, 1.01, Reason.BAD_NUMBER),
    ],
)
def test_bad_actions_are_rejected_unchanged(agent, value, reason):
    sc = scene().pad(agents=9)
    params = torch.full((1, P.NUM_PARAMS), 0.5)
    params[0, 4] = value
    res = run(sc, agent, params)
    assert res.reason.tolist() == [int(reason)] and res.accepted.tolist() == [False]
    assert res.agent.tolist() == [-1]
    assert same(res.scenario, sc)


def test_agent_absent_at_t_now_is_rejected():
    sc = scene()
    valid = sc.agent_valid.clone()
    valid[0, 1, T_NOW] = False
    gone = sc.replace(agent_valid=valid)
    res = run(gone, 1, torch.zeros(1, P.NUM_PARAMS))
    assert res.reason.tolist() == [Reason.EMPTY_SLOT]
    assert same(res.scenario, gone)


def test_missing_future_steps_are_filled_and_valid():
    sc = scene()
    valid = sc.agent_valid.clone()
    valid[0, 1, 40:] = False  # the agent leaves the log 3 s after t_now
    cut = sc.replace(agent_valid=valid)
    res = run(cut, 1, torch.zeros(1, P.NUM_PARAMS))
    assert res.accepted.tolist() == [True]
    assert res.scenario.agent_valid[0, 1].all()
    # the logged part replays; after it the last travel speed is held, straight ahead
    out = res.scenario
    assert (out.agent_xy[0, 1, :40] - sc.agent_xy[0, 1, :40]).norm(dim=-1).max() < 1e-3
    held = out.agent_speed[0, 1, 40:]
    assert (held - held[0]).abs().max().item() < 1e-4
    assert (out.agent_xy[0, 1, 39:, 1] - 4.0).abs().max().item() < 1e-4


def test_no_future_is_a_no_op():
    sc = make_scenario([AgentSpec(0.0, 4.0), AgentSpec(20.0, 4.0, speed=5.0)], steps=11, t_now=10)
    res = run(sc, 1, torch.full((1, P.NUM_PARAMS), 0.7))
    assert res.accepted.tolist() == [True] and same(res.scenario, sc)


# ------------------------------------------------------------------------------ batching, frames
def test_row_in_a_batch_equals_the_row_alone():
    sc = scene()
    g = torch.Generator().manual_seed(3)
    n = 7
    big = sc.index([0] * n)
    agent = torch.tensor([1, 0, 2, 3, 4, 5, PEDESTRIAN])
    params = torch.rand(n, P.NUM_PARAMS, generator=g) * 2 - 1
    params[3, 1] = math.nan
    res = P.apply(big, agent, params, MECHANICS, seed=torch.arange(n))
    for b in range(n):
        one = P.apply(sc, agent[b : b + 1], params[b : b + 1], MECHANICS, seed=torch.tensor([b]))
        assert same(res.scenario.index([b]), one.scenario), b
        assert res.reason[b] == one.reason[0]
    assert res.reason.tolist() == [0, Reason.AV_SELECTED, 0, Reason.BAD_NUMBER, 0, 0, 11]


def test_edit_moves_with_the_frame():
    # the same scene rotated and moved far from the origin (a world frame) gets the same edit
    sc = scene(torch.float64)
    angle, shift = 0.7, (1500.0, -800.0)
    world = transform(sc, angle, shift)
    params = torch.tensor([[0.4, -0.8, 1.0, 0.5, -0.3, 0.9]])
    for agent in (1, 5):
        local = transform(run(sc, agent, params).scenario, angle, shift)
        moved = run(world, agent, params).scenario
        assert (local.agent_xy - moved.agent_xy).abs().max().item() < 1e-6
        assert (local.agent_speed - moved.agent_speed).abs().max().item() < 1e-9


def test_a_car_steered_off_the_road_is_rejected_but_a_lane_change_is_not():
    sc = scene()
    on = P.PerturbConfig()
    off_road = run(sc, 1, [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]], on)  # hard right for the horizon
    assert off_road.reason.tolist() == [Reason.OFF_ROAD] and same(off_road.scenario, sc)
    nudge = run(sc, 1, [[0.0, 0.0, 0.0, 0.05, 0.0, -0.05]], on)  # drifts, stays on the road
    assert nudge.accepted.tolist() == [True]
    assert not same(nudge.scenario, sc)
    assert run(sc, 1, [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]).accepted.tolist() == [True]  # check off
