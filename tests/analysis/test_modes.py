"""Failure modes (``sim.modes``): every mode's hand-built scene, driven closed loop by the
simulator (replay traffic, a scripted AV), is classified as that mode."""

import math

import pytest
import torch

from marl_edit.analysis import Mode, classify
from marl_edit.scenario import Scenario
from marl_edit.sim import rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road
from marl_edit.testing.planners import ScriptedPlanner

STRAIGHT = [[0.0, 0.0]]  # hold speed and heading
SWERVE_RIGHT = [[0.0, 0.05]] * 10 + [[0.0, 0.0]]  # towards lane 2 (+y, the driver's right)

# The AV drives lane 1 (y = 4) of a 3-lane road; lane 0 (y = 0) is its left, lane 2 (y = 8)
# its right.


def _turning_track(sc: Scenario, agent: int, x0: float, y0: float, v: float) -> Scenario:
    """Agent ``agent`` comes the other way (heading pi) on y = y0 from x0, then turns across
    the AV's lane on an arc of radius 8 m to heading +pi/2 (towards +y), then drives on."""
    t = (torch.arange(sc.num_steps, dtype=torch.float64) - sc.t_now) * sc.dt
    R, straight = 8.0, 10.0
    s = v * t
    arc = math.pi / 2 * R
    xy, yaw = [], []
    for d in s.tolist():
        if d <= straight:
            xy.append((x0 - d, y0))
            yaw.append(math.pi)
        elif d <= straight + arc:
            th = -math.pi / 2 - (d - straight) / R
            cx, cy = x0 - straight, y0 + R
            xy.append((cx + R * math.cos(th), cy + R * math.sin(th)))
            yaw.append(math.pi + (th + math.pi / 2))
        else:
            xy.append((x0 - straight - R, y0 + R + (d - straight - arc)))
            yaw.append(math.pi / 2)
    axy, ayaw, speed = sc.agent_xy.clone(), sc.agent_yaw.clone(), sc.agent_speed.clone()
    axy[0, agent] = torch.tensor(xy, dtype=axy.dtype)
    ayaw[0, agent] = torch.tensor(yaw, dtype=ayaw.dtype)
    speed[0, agent] = v
    return sc.replace(agent_xy=axy, agent_yaw=ayaw, agent_speed=speed)


def _crossing_road() -> dict:
    """Lane 0 along +x at y = 4 and lane 1 along +y at x = 30, crossing it."""
    road = straight_road(2)
    road["lane_xy"] = torch.tensor(
        [[[[-100.0, 4.0], [900.0, 4.0]], [[30.0, -100.0], [30.0, 900.0]]]], dtype=torch.float64
    )
    road["lane_left"] = torch.full((1, 2), -1, dtype=torch.long)
    road["lane_right"] = torch.full((1, 2), -1, dtype=torch.long)
    return road


def _ending_lane_2() -> dict:
    road = straight_road(3)
    road["lane_xy"][0, 2, 1, 0] = 60.0  # lane 2 ends at x = 60: an on-ramp's merging lane
    return road


AV = AgentSpec(0.0, 4.0, speed=15.0)
SCENES = {
    Mode.LEAD_STOPPED: ([AV, AgentSpec(40.0, 4.0, speed=0.0)], {}, STRAIGHT),
    Mode.LEAD_DECELERATING: ([AV, AgentSpec(20.0, 4.0, speed=15.0, accel=-6.0)], {}, STRAIGHT),
    Mode.LEAD_SLOWER: ([AV, AgentSpec(30.0, 4.0, speed=5.0)], {}, STRAIGHT),
    Mode.CUT_IN: ([AV, AgentSpec(15.0, 8.0, yaw=-0.12, speed=10.0)], {}, STRAIGHT),
    Mode.AV_LANE_CHANGE: ([AV, AgentSpec(10.0, 8.0, speed=12.0)], {}, SWERVE_RIGHT),
    Mode.MERGING_VEHICLE: (
        [AgentSpec(10.0, 4.0, speed=17.0), AgentSpec(20.0, 8.0, yaw=-0.1, speed=15.0)],
        {"road": _ending_lane_2()},
        STRAIGHT,
    ),
    Mode.STRAIGHT_CROSSING: (
        [AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(30.0, -26.0, yaw=math.pi / 2, speed=15.0)],
        {"road": _crossing_road()},
        STRAIGHT,
    ),
    Mode.TURN_ACROSS_PATH: ([AgentSpec(0.0, 4.0, speed=20.0), AgentSpec(60.0, 0.0)], {}, STRAIGHT),
    Mode.STATIC_IN_PATH: ([AV], {"regions": [(40.0, 4.0, 0.0, 4.5, 2.0)]}, STRAIGHT),
    Mode.LEFT_PATH_OBSTACLE: ([AV], {"regions": [(30.0, 8.0, 0.0, 4.5, 2.0)]}, SWERVE_RIGHT),
    Mode.OTHER: (
        [AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(-20.0, 4.0, speed=20.0)],
        {},
        STRAIGHT,
    ),
}


def scene(mode: Mode) -> tuple[Scenario, ScriptedPlanner]:
    agents, kw, script = SCENES[mode]
    sc = make_scenario(agents, steps=61, **kw)
    if mode is Mode.TURN_ACROSS_PATH:
        sc = _turning_track(sc, 1, 60.0, 0.0, 8.0)
    return sc, ScriptedPlanner(script)


@pytest.mark.parametrize("mode", list(SCENES), ids=lambda m: m.label)
def test_every_modes_hand_built_scene_is_classified_as_that_mode(mode):
    sc, planner = scene(mode)
    drive = rollout(sc, planner)
    assert bool(drive.collided[0]), f"{mode.label}: the scene's AV does not collide"
    got = classify(sc, drive)
    assert Mode(int(got.mode[0])) is mode, got.row(0)


def test_the_scenes_batched_give_the_same_modes_and_no_collision_is_none():
    """One batch of every scene (padded to one agent count) plus a scene without a collision:
    the rules read the batch row by row in tensors, so each row keeps its mode."""
    scenes = [scene(m)[0] for m in SCENES]
    planners = [scene(m)[1] for m in SCENES]
    free = make_scenario([AgentSpec(0.0, 4.0, speed=10.0)], steps=61)
    batch = Scenario.stack([*scenes, free])
    actions = [p.actions for p in planners]
    drives = [rollout(s, p) for s, p in zip(scenes, planners, strict=True)]
    want = [Mode(int(classify(s, d).mode[0])) for s, d in zip(scenes, drives, strict=True)]
    assert want == list(SCENES)
    # the same drives in one batch: a per-row script (the AV actions of each scene)
    H = max(a.shape[0] for a in actions)
    script = torch.stack([torch.cat([a, a[-1:].expand(H - a.shape[0], 2)]) for a in actions])

    class PerRow:
        action_kind = planners[0].action_kind

        def reset(self, *a, **k):
            pass

        def act(self, obs):
            k = obs.step.clamp(max=H - 1)
            rows = torch.arange(len(actions))
            out = script[rows, k[: len(actions)]]
            return torch.cat([out, torch.zeros(1, 2, dtype=out.dtype)]).to(obs.ego.dtype)

    got = classify(batch, rollout(batch, PerRow()))
    assert [Mode(int(m)) for m in got.mode] == [*SCENES, Mode.NONE]
    assert got.party[-1] == -1 and got.contact_step[-1] == -1


def test_labels_round_trip_and_every_mode_is_described():
    for m in Mode:
        assert Mode.of_label(m.label) is m and m.description
    with pytest.raises(ValueError, match="unknown failure mode"):
        Mode.of_label("crash")
