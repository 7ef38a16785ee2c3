"""Parity of our batched kinematics and controllers with highway-env's own vehicles."""

import numpy as np
import pytest
import torch
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from marl_edit.geometry import lanes as L
from marl_edit.sim import controllers as C
from marl_edit.sim.bicycle import bicycle_step
from marl_edit.sources.highway import map_scenario

STEPS = 50
DT = 0.1


_map_scenario = map_scenario  # (network, dtype) -> (Scenario, LaneMap)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_bicycle_matches_highway_env_continuous(dtype):
    rng = np.random.default_rng(0)
    road = Road(RoadNetwork.straight_road_network(3), np_random=np.random.RandomState(0))
    n = 16
    x0 = np.c_[
        rng.uniform(0, 300, n),
        rng.uniform(-2, 10, n),
        rng.uniform(-0.3, 0.3, n),
        rng.uniform(0, 35, n),
    ]
    accel = rng.uniform(-6, 6, (STEPS, n))
    steer = rng.uniform(-0.5, 0.5, (STEPS, n)) * np.sin(np.arange(STEPS))[:, None]
    ref = np.zeros((STEPS, n, 4))
    for i in range(n):
        v = Vehicle(road, x0[i, :2], heading=x0[i, 2], speed=x0[i, 3])
        for t in range(STEPS):
            v.act({"acceleration": accel[t, i], "steering": steer[t, i]})
            v.step(DT)
            ref[t, i] = [*v.position, v.heading, v.speed]
    state = torch.as_tensor(x0, dtype=dtype)
    ours = []
    for t in range(STEPS):
        state = bicycle_step(
            state,
            torch.as_tensor(accel[t], dtype=dtype),
            torch.as_tensor(steer[t], dtype=dtype),
            DT,
        )
        ours.append(state)
    ours = torch.stack(ours).double().numpy()
    assert np.abs(ours[..., :2] - ref[..., :2]).max() < 1e-3
    assert np.abs(ours[..., 2] - ref[..., 2]).max() < 1e-4


def test_bicycle_speed_limits_match():
    road = Road(RoadNetwork.straight_road_network(1), np_random=np.random.RandomState(0))
    v = Vehicle(road, [0.0, 0.0], heading=0.0, speed=39.5)
    state = torch.tensor([0.0, 0.0, 0.0, 39.5], dtype=torch.float64)
    for _ in range(20):
        v.act({"acceleration": 6.0, "steering": 0.0})
        v.step(DT)
        state = bicycle_step(state, torch.tensor(6.0, dtype=torch.float64), torch.tensor(0.0), DT)
    assert abs(state[3].item() - v.speed) < 1e-9
    assert v.speed > 40.0  # highway-env's limit acts one step late: speed overshoots then decays


def _meta_rollout_reference(network, lane_index, s0, lat0, speed, actions):
    road = Road(network, np_random=np.random.RandomState(0))
    lane = network.get_lane(lane_index)
    v = MDPVehicle(road, lane.position(s0, lat0), heading=lane.heading_at(s0), speed=speed)
    road.vehicles.append(v)
    start = np.array([*v.position, v.heading, v.speed])
    names = {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}
    out = []
    for a in actions:
        v.act(names[int(a)])
        v.act()  # env.step: action_type.act(action) then road.act() -> act(None)
        v.step(DT)
        out.append([*v.position, v.heading, v.speed])
    return start, np.array(out), v


def _meta_rollout_ours(network, lane_index, start, actions, dtype=torch.float64):
    sc, m = _map_scenario(network, dtype)
    geom = L.LaneGeometry.from_scenario(sc)
    state = torch.as_tensor(start, dtype=dtype).view(1, 1, 4)
    ts = torch.tensor(C.DEFAULT_TARGET_SPEEDS, dtype=dtype)
    lane = torch.tensor([[m.index_of[lane_index]]])
    st = C.init_meta_state(state[..., 3], lane, ts)
    out = []
    for a in actions:
        st, acc, steer = C.meta_action_control(
            geom, sc.lane_left, sc.lane_right, sc.lane_succ, st, torch.tensor([[int(a)]]), state, ts
        )
        state = bicycle_step(state, acc, steer, DT)
        out.append(state[0, 0])
    return torch.stack(out).double().numpy()


@pytest.mark.parametrize("seed", range(6))
def test_meta_actions_match_highway_env_straight(seed):
    rng = np.random.default_rng(seed)
    network = RoadNetwork.straight_road_network(4, length=10000)
    actions = rng.choice(5, size=STEPS, p=[0.1, 0.5, 0.1, 0.15, 0.15])
    lane_index = ("0", "1", int(rng.integers(4)))
    start, ref, _ = _meta_rollout_reference(
        network,
        lane_index,
        float(rng.uniform(50, 200)),
        float(rng.uniform(-1, 1)),
        float(rng.uniform(18, 30)),
        actions,
    )
    ours = _meta_rollout_ours(network, lane_index, start, actions)
    assert np.abs(ours[:, :2] - ref[:, :2]).max() < 1e-2
