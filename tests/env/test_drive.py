"""The drive core on hand-built micro-scenes: the decision period (a meta-action, then IDLE; a
continuous action clipped and held), the ends (terminal vs time-out, off road), the reward of a
decision that ends inside its period, the highway-env reward, and the traces as a Rollout."""

import pytest
import torch

from marl_edit.env.drive import (
    DRIVE_TERMS,
    MAX_ACCEL,
    DriveReward,
    DriveRules,
    DriveTraces,
    decide,
    drive_reward,
)
from marl_edit.sim import engine
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario

COAST = torch.zeros(1, 2)
"""(accel, steer) = 0: the AV keeps its speed and heading."""
R_SLOW = 1.0 / 1.4
"""The reward of a step on road, no crash, below 20 m/s: lmap(0, [-1, 0.4], [0, 1])."""


def crash_scene():
    """AV at x = 0 at 10 m/s, a stopped car centred at x = 30 in the same lane: coasting, the
    bumpers meet after 2.5 s, the 25th step (tests/sim/test_rollout.py)."""
    return make_scenario([AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 4.0)], steps=61)


def start(sc, kind=ActionKind.CONTINUOUS, horizon=None):
    state = engine.reset(sc, engine.SimConfig(kind), horizon=horizon)
    return state, torch.zeros(1, dtype=torch.long)


class Constant:
    """A planner-protocol planner of one fixed (accel, steer)."""

    action_kind = ActionKind.CONTINUOUS

    def __init__(self, action):
        self.action = torch.tensor(action)

    def reset(self, scenario, geometry, mask=None):
        pass

    def act(self, obs):
        return self.action.to(obs.ego.dtype).expand(obs.ego.shape[0], 2)


# ------------------------------------------------------------------------------ decision period
def test_a_meta_decision_is_its_action_once_then_idle():
    """AV in the left lane (y = 0 of 0, 4, 8): LANE_RIGHT targets the next lane (y = 4); held
    for five steps it would target the one after (y = 8). A decision of period 5 targets y = 4
    and equals LANE_RIGHT then four IDLE steps."""
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=25.0)])
    right = torch.tensor([int(MetaAction.LANE_RIGHT)])
    idle = torch.tensor([int(MetaAction.IDLE)])
    state, length = start(sc, ActionKind.META)
    d = decide(state, right, length, DriveRules(decision_period=5))
    lane_y = sc.lane_xy[0, :, 0, 1]
    assert float(lane_y[d.state.meta.target_lane[0, 0]]) == 4.0
    by_hand, held = state, state
    for k in range(5):
        by_hand, _ = engine.step(by_hand, right if k == 0 else idle)
        held, _ = engine.step(held, right)
    assert float(lane_y[held.meta.target_lane[0, 0]]) == 8.0
    assert torch.equal(d.state.agent_state, by_hand.agent_state)
    assert int(d.length[0]) == 5 and int(d.state.step[0]) == 5


def test_a_continuous_action_is_clipped_and_held_for_the_period():
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0)])
    state, length = start(sc)
    traces = DriveTraces(state)
    d = decide(
        state, torch.tensor([[9.0, 0.0]]), length, DriveRules(decision_period=4), traces=traces
    )
    drive = traces.rollout(0, d.state)
    assert torch.equal(drive.ego_action[0], torch.tensor([[MAX_ACCEL, 0.0]] * 4, dtype=sc.dtype))
    assert float(d.state.agent_state[0, 0, 3]) == pytest.approx(10.0 + 4 * 0.1 * MAX_ACCEL)


# ------------------------------------------------------------------------------ ends
@pytest.mark.parametrize("horizon", [24, 25, 40])
def test_a_collision_is_terminal_and_the_horizon_a_time_out(horizon):
    """The crash comes at the 25th step. Horizon 24: a time-out before it; 25: the crash at the
    horizon is terminal, not a time-out; 40: terminal at 25."""
    state, length = start(crash_scene(), horizon=horizon)
    rules = DriveRules()
    steps = 0
    while True:
        d = decide(state, COAST, length, rules)
        state, length, steps = d.state, d.length, steps + 1
        if bool(d.done[0]):
            break
    assert steps == min(horizon, 25) and int(length[0]) == steps
    assert bool(d.time_out[0]) == (horizon == 24)
    assert bool(d.collision[0]) == (horizon != 24) == bool(state.collided[0])


def test_the_time_out_counts_the_given_length_not_the_engine_steps():
    """A drive handed a length of horizon - 1 (rsl-rl's random start) times out after one step."""
    state, _ = start(crash_scene(), horizon=40)
    d = decide(state, COAST, torch.tensor([39]), DriveRules())
    assert bool(d.done[0]) and bool(d.time_out[0]) and int(d.length[0]) == 40


def test_off_road_ends_the_drive_only_with_end_on_offroad():
    """Steering right out of the right lane: with end_on_offroad the drive ends (terminal) at
    its first off-road step; without, it drives on to the horizon (a time-out)."""
    sc = make_scenario([AgentSpec(0.0, 8.0, speed=15.0)])
    steer = torch.tensor([[0.0, 0.2]])
    runs = {}
    for end in (True, False):
        state, length = start(sc, horizon=30)
        rules = DriveRules(end_on_offroad=end)
        first_off = None
        while True:
            d = decide(state, steer, length, rules)
            state, length = d.state, d.length
            if first_off is None and bool(d.offroad[0]):
                first_off = int(length[0])
            if bool(d.done[0]):
                break
        runs[end] = (first_off, int(length[0]), bool(d.time_out[0]))
    first_off, at, time_out = runs[True]
    assert first_off is not None and at == first_off < 30 and not time_out
    assert runs[False] == (first_off, 30, True)


# ------------------------------------------------------------------------------ reward
def test_a_decision_that_ends_inside_its_period_pays_its_steps_up_to_the_end():
    """Period 40, the crash at the 25th step: 24 steps of R_SLOW and 0 at the crash, over 40."""
    state, length = start(crash_scene())
    d = decide(state, COAST, length, DriveRules(decision_period=40))
    assert bool(d.done[0]) and not bool(d.time_out[0]) and int(d.length[0]) == 25
    assert float(d.reward[0]) == pytest.approx(24 * R_SLOW / 40, rel=1e-6)
    assert float(d.terms["collision"][0]) == pytest.approx(-1 / 40)
    assert float(d.terms["on_road"][0]) == pytest.approx(25 / 40)


def test_a_time_out_inside_the_period_stops_paying_at_the_horizon():
    """Three steps left of the horizon, period 10: three steps of R_SLOW over 10, not ten."""
    state, _ = start(crash_scene(), horizon=40)
    d = decide(state, COAST, torch.tensor([37]), DriveRules(decision_period=10))
    assert bool(d.time_out[0]) and int(d.length[0]) == 40
    assert float(d.reward[0]) == pytest.approx(3 * R_SLOW / 10, rel=1e-6)
    assert int(d.state.step[0]) == 10  # stepped to the period's end; the view restarts it


def test_a_period_of_one_pays_the_step_reward():
    state, length = start(crash_scene())
    d = decide(state, COAST, length, DriveRules())
    assert float(d.reward[0]) == pytest.approx(R_SLOW, rel=1e-6)
    assert set(d.terms) == set(DRIVE_TERMS) and d.log is None


def test_drive_reward_is_highway_env_normalised_speed_reward_times_on_road():
    cfg = DriveReward()
    crashed = torch.tensor([False, True, False, False])
    speed = torch.tensor([25.0, 25.0, 40.0, 25.0])
    on_road = torch.tensor([True, True, True, False])
    r, terms = drive_reward(crashed, speed, on_road, cfg)
    # lmap(-1 * crashed + 0.4 * clip((v - 20) / 10, 0, 1), [-1, 0.4], [0, 1]) * on_road
    expected = torch.tensor([(1 + 0.2) / 1.4, 0.2 / 1.4, 1.0, 0.0])
    assert torch.allclose(r, expected)
    assert torch.equal(terms["collision"], torch.tensor([0.0, -1.0, 0.0, 0.0]))


def test_the_rules_are_checked():
    with pytest.raises(ValueError, match="decision_period"):
        DriveRules(decision_period=0)
    with pytest.raises(ValueError, match="reward"):
        DriveRules(reward=None)


# ------------------------------------------------------------------------------ traces
def test_traces_of_a_drive_are_the_rollout_of_the_same_drive():
    """Decisions of 7 steps, the crash at the 25th (inside the fourth): the drive kept at its
    end is ``sim.rollout``'s of the same actions, cut at step 25 (not at the period's end)."""
    sc = crash_scene()
    ref = rollout(sc, Constant((0.0, 0.0)), horizon=30)
    state, length = start(sc, horizon=30)
    traces = DriveTraces(state, keep_ended=True)
    for _ in range(4):
        d = decide(state, COAST, length, DriveRules(decision_period=7), traces=traces)
        state, length = d.state, d.length
    assert bool(d.done[0]) and int(length[0]) == 25 and int(state.step[0]) == 28
    assert len(traces.ended) == 1 and traces.ended[0][0] == 0
    drive = traces.ended[0][1]
    cut = {
        "ego": ref.ego[:, :26],
        "ego_action": ref.ego_action[:, :25],
        "agent_state": ref.agent_state[:, :, :26],
        "agent_valid": ref.agent_valid[:, :, :26],
        "collision": ref.collision[:, :25],
        "offroad": ref.offroad[:, :25],
        "off_map": ref.off_map[:, :25],
    }
    for name, want in cut.items():
        assert torch.equal(getattr(drive, name), want), name
    for name in ("first_collision", "collided_with", "contact", "at_fault", "invalid"):
        assert torch.equal(getattr(drive, name), getattr(ref, name)), name
    assert int(drive.first_collision[0]) == 24


def test_traces_keep_each_rows_drive_from_its_restart():
    """B = 2: row 1 restarts after 3 steps; its drive then holds only the steps since."""
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0)])
    two = sc.index([0, 0])
    state, length = start(two)
    traces = DriveTraces(state)
    rules = DriveRules(decision_period=3)
    d = decide(state, torch.zeros(2, 2), length, rules, traces=traces)
    mask = torch.tensor([False, True])
    state = engine.reset_where(d.state, mask, two)
    traces.restarted(mask, state)
    d = decide(state, torch.zeros(2, 2), length, rules, traces=traces)
    assert traces.rollout(0, d.state).ego_action.shape == (1, 6, 2)
    assert traces.rollout(1, d.state).ego_action.shape == (1, 3, 2)
    assert torch.equal(traces.rollout(1, d.state).ego[0], traces.rollout(0, d.state).ego[0, :4])
    assert traces.offset == 0  # row 0 still needs the first steps
