"""Closed-loop rollout: collisions, off-road, freezing after a crash, reactive traffic, devices."""

import pytest
import torch

from marl_edit.planners import ActionKind, IDMPlanner
from marl_edit.scenario import Scenario
from marl_edit.sim import engine
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.rollout import rollout, stack_rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road


class ConstantPlanner:
    """Applies one fixed (accel, steer) or meta-action every step."""

    def __init__(self, action, kind=ActionKind.CONTINUOUS):
        self.action = action
        self.action_kind = kind

    def reset(self, scenario, geometry, mask=None):
        self.b = scenario.batch_size

    def act(self, obs):
        if self.action_kind is ActionKind.META:
            return torch.full((self.b,), int(self.action), dtype=torch.long)
        return torch.tensor(self.action, dtype=obs.ego.dtype).expand(self.b, 2)


def test_coasting_into_stopped_car_collides_at_the_right_step():
    # AV at x=0 at 10 m/s, stopped car centred at x=30: bumpers meet when the AV has moved
    # 30 - 5 = 25 m, i.e. after 2.5 s -> step index 24 (positions after steps 1..25).
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 4.0)], steps=51)
    r = rollout(sc, ConstantPlanner((0.0, 0.0)))
    assert r.collided.tolist() == [True]
    assert r.first_collision.item() == 24
    assert r.collided_with.item() == 1
    # after the crash the AV is frozen where it hit
    assert torch.allclose(r.ego[0, 25:, :2], r.ego[0, 25, :2].expand(26, 2))
    assert not r.offroad.any()


def test_braking_in_time_avoids_the_stopped_car():
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 4.0)], steps=51)
    r = rollout(sc, ConstantPlanner((-5.0, 0.0)))
    assert not r.collided.any()
    assert r.ego[0, -1, 3].item() < 0  # highway-env's bicycle reverses below 0 (MIN_SPEED -40)


def test_region_collision_is_coded_negative():
    sc = make_scenario([AgentSpec(0.0, 0.0, speed=10.0)], regions=[(20.0, 0.0, 0.0, 2.0, 2.0)])
    r = rollout(sc, ConstantPlanner((0.0, 0.0)), horizon=30)
    assert r.collided.item() and r.collided_with.item() == -1


def test_steering_off_the_road_is_flagged_offroad():
    sc = make_scenario([AgentSpec(0.0, 8.0, speed=15.0)])  # rightmost lane of 3 (y = 0, 4, 8)
    r = rollout(sc, ConstantPlanner((0.0, 0.2)), horizon=30)
    assert r.went_offroad.item()
    first_off = int(r.offroad[0].nonzero()[0, 0])
    # the right edge is at y = 10; at the first off-road step a corner is beyond it by more than
    # the tolerance (SimConfig.offroad_margin), the step before it was not
    from marl_edit.geometry.lanes import OFFROAD_MARGIN
    from marl_edit.sim.collision import box_corners

    box = torch.cat([r.ego[0, first_off + 1, :3], sc.agent_size[0, 0]])
    assert box_corners(box)[:, 1].max() > 10.0 + OFFROAD_MARGIN
    box_prev = torch.cat([r.ego[0, first_off, :3], sc.agent_size[0, 0]])
    assert box_corners(box_prev)[:, 1].max() <= 10.0 + OFFROAD_MARGIN + 1e-4


def test_meta_action_lane_change_moves_one_lane():
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=25.0)])
    right = rollout(sc, ConstantPlanner(MetaAction.LANE_RIGHT, ActionKind.META), horizon=50)
    left = rollout(sc, ConstantPlanner(MetaAction.LANE_LEFT, ActionKind.META), horizon=50)
    assert abs(right.ego[0, -1, 1].item() - 8.0) < 0.2
    assert abs(left.ego[0, -1, 1].item() - 0.0) < 0.2


def test_idm_planner_follows_and_does_not_crash_in_a_queue():
    # a slower leader 40 m ahead on a one-lane road
    agents = [AgentSpec(0.0, 0.0, speed=25.0), AgentSpec(40.0, 0.0, speed=15.0)]
    sc = make_scenario(agents, straight_road(1), steps=201)  # 20 s: IDM settles
    r = rollout(sc, IDMPlanner())
    assert not r.collided.any()
    gap = sc.agent_xy[0, 1, -1, 0] - r.ego[0, -1, 0]
    # IDM equilibrium gap at 15 m/s: d0 + v T = 10 + 15 * 1.5 = 32.5 m (centre to centre)
    assert 25.0 < gap < 40.0
    assert abs(r.ego[0, -1, 3].item() - 15.0) < 0.5  # settles at the leader's speed
    assert r.ego[0, :, 1].abs().max() < 0.05  # and keeps its lane


def test_reactive_followers_brake_instead_of_replaying_into_the_av():
    # a follower logged at 30 m/s straight through the slow AV: replay crashes, IDM does not
    agents = [AgentSpec(30.0, 4.0, speed=5.0), AgentSpec(0.0, 4.0, speed=20.0)]
    sc = make_scenario(agents, steps=41)
    replay = rollout(sc, ConstantPlanner((0.0, 0.0)))
    reactive = rollout(sc, ConstantPlanner((0.0, 0.0)), reactive=True)
    assert replay.collided.item()
    assert not reactive.collided.item()
    assert reactive.agent_state[0, 1, -1, 3] < 20.0


def test_batched_equals_one_by_one_and_is_deterministic():
    scs = [
        make_scenario([AgentSpec(0.0, 4.0, speed=v), AgentSpec(30.0 + v, 4.0, speed=10.0)])
        for v in (10.0, 18.0, 26.0)
    ]
    batch = Scenario.stack(scs)
    r = rollout(batch, IDMPlanner())
    r2 = rollout(batch, IDMPlanner())
    assert torch.equal(r.ego, r2.ego)
    for i, s in enumerate(scs):
        ri = rollout(s, IDMPlanner())
        assert torch.allclose(ri.ego[0], r.ego[i], atol=1e-4)
        assert ri.first_collision.item() == r.first_collision[i].item()


def test_av_must_be_valid_now():
    sc = make_scenario([AgentSpec(0.0, 4.0, speed=10.0)])
    bad = sc.replace(agent_valid=torch.zeros_like(sc.agent_valid))
    with pytest.raises(ValueError, match="AV .* not valid"):
        rollout(bad, IDMPlanner())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_rollout_on_cuda_matches_cpu():
    agents = [AgentSpec(0.0, 4.0, speed=25.0), AgentSpec(40.0, 4.0, speed=15.0)]
    sc = make_scenario(agents)
    cpu = rollout(sc, IDMPlanner())
    gpu = rollout(sc.to("cuda"), IDMPlanner())
    assert torch.allclose(cpu.ego, gpu.ego.cpu(), atol=1e-3)
    assert torch.equal(cpu.collision, gpu.collision.cpu())


def test_driving_past_an_open_map_end_is_off_the_map_not_off_road():
    # one 60 m lane (x from -100 to -40); the AV drives straight on past its end for 4 s. A closed end (the road
    # stops) is off road; an open end (the recording's map stops, the road goes on) is off the
    # map, and not off road; before the end neither
    sc = make_scenario([AgentSpec(-80.0, 0.0, speed=15.0)], straight_road(1, length=60.0), steps=41)
    closed = rollout(sc, ConstantPlanner((0.0, 0.0)))
    assert closed.went_offroad.item() and not closed.left_map.item()
    opened = sc.replace(lane_open=torch.tensor([[[False, True]]]))
    r = rollout(opened, ConstantPlanner((0.0, 0.0)))
    assert r.left_map.item() and not r.went_offroad.item()
    first = int(r.off_map[0].nonzero()[0, 0])
    assert r.off_map[0, first:].all() and not r.off_map[0, :first].any()
    # the open end's drivable area runs on for OPEN_END_RUNOUT, so the closed run leaves the
    # road a few steps earlier; its centre is past the end when it leaves the map
    assert not closed.offroad[0, :20].any() and closed.offroad[0, :first].any()
    assert r.ego[0, first + 1, 0] > -40.0
    # a lane whose start is open: reversing out of the map behind it is off the map too
    back = make_scenario(
        [AgentSpec(-90.0, 0.0, speed=-8.0)], straight_road(1, length=60.0), steps=41
    )
    b = rollout(
        back.replace(lane_open=torch.tensor([[[True, False]]])), ConstantPlanner((0.0, 0.0))
    )
    assert b.left_map.item() and not b.went_offroad.item()


def test_a_drive_stepped_by_hand_stacks_into_the_rollout_of_its_rows():
    """``stack_rollout`` of hand-stepped records: the whole batch is ``rollout``'s; ``rows``
    keeps one row; no steps gives empty step fields."""
    scs = [make_scenario([AgentSpec(0.0, 4.0, speed=v), AgentSpec(30.0, 4.0)]) for v in (10.0, 2.0)]
    batch = Scenario.stack(scs)
    planner = ConstantPlanner((0.0, 0.0))
    ref = rollout(batch, planner, horizon=30)
    state = engine.reset(batch, engine.SimConfig(), horizon=30)
    planner.reset(state.scenario, state.geometry)
    states, valid, steps = [state.agent_state], [state.agent_valid], []
    for _ in range(30):
        state, info = engine.step(state, planner.act(engine.observe(state)))
        states.append(state.agent_state)
        valid.append(state.agent_valid)
        steps.append(info)
    whole = stack_rollout(states, valid, steps, state)
    one = stack_rollout(states, valid, steps, state, rows=slice(1, 2))
    for name in ("ego", "ego_action", "agent_state", "collision", "first_collision", "at_fault"):
        assert torch.equal(getattr(whole, name), getattr(ref, name)), name
        assert torch.equal(getattr(one, name), getattr(ref, name)[1:2]), name
    assert ref.collided.tolist() == [True, False]
    empty = stack_rollout(states[:1], valid[:1], [], engine.reset(batch, engine.SimConfig()))
    assert empty.ego.shape == (2, 1, 4) and empty.collision.shape == (2, 0)
    assert empty.ego_action.shape == (2, 0, 2) and not empty.collided.any()
