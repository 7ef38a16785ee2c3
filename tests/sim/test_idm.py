"""Parity of our batched IDM/MOBIL drivers (``marl_edit.sim.idm``) with highway-env's IDMVehicle.

Scripted micro-scenes on a straight 3-lane highway-env road (lanes at y = 0, 4, 8; speed limit
30 m/s) and random ``HighwayEnv`` traffic; every reference value comes from real highway-env
objects (``IDMVehicle.acceleration``, ``IDMVehicle.change_lane_policy``/``mobil``,
``Road.neighbour_vehicles``). A closed-loop rollout with ``IDMPlanner`` is compared with an
``IDMVehicle`` driving the same scene, and a last section bounds the deviation of our meta-action
controller from highway-env's ``MDPVehicle`` on curved lanes (see ``tools/parity_curved.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from marl_edit.geometry import lanes as L
from marl_edit.planners import IDMPlanner
from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import idm
from marl_edit.sim.bicycle import bicycle_step, steer_for_slip
from marl_edit.sim.collision import overlap_with
from marl_edit.sim.rollout import rollout
from marl_edit.sources.highway import map_scenario, preserve_idm_class_params
from marl_edit.sources.synthetic import AgentSpec, make_scenario

F64 = torch.float64
DT = 0.1
NET = RoadNetwork.straight_road_network(3, length=1000)  # speed_limit 30 m/s


_map_scenario = map_scenario  # (network, dtype) -> (Scenario, LaneMap)


SC, MAP = _map_scenario(NET)
GEOM = L.LaneGeometry.from_scenario(SC)
MAP_ID = {i: li[2] for li, i in MAP.index_of.items()}
"""Our lane index -> highway-env lane id on NET."""


@dataclasses.dataclass(frozen=True)
class Car:
    """A scripted IDMVehicle: lane id, arc length s [m], lateral offset [m], heading offset
    from the lane [rad], speed and desired speed [m/s]."""

    lane: int
    s: float
    speed: float
    target_speed: float | None = None
    lat: float = 0.0
    dyaw: float = 0.0


DEFAULT = idm.IDMParams()
CUSTOM = idm.IDMParams(
    comfort_acc_max=2.5,
    comfort_acc_min=-4.0,
    distance_wanted=8.0,
    time_wanted=1.0,
    delta=3.5,
    politeness=0.3,
)


def _set_params(v: IDMVehicle, p: idm.IDMParams) -> None:
    """Instance attributes shadow highway-env's class constants (as sources.highway does)."""
    v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN = p.comfort_acc_max, p.comfort_acc_min
    v.DISTANCE_WANTED, v.TIME_WANTED = p.distance_wanted, p.time_wanted
    v.DELTA, v.POLITENESS = p.delta, p.politeness


def _road(cars: list[Car], p: idm.IDMParams = DEFAULT) -> tuple[Road, list[IDMVehicle]]:
    """A highway-env road with the scripted cars; car 0 (the ego) drives with params ``p``."""
    road = Road(NET, np_random=np.random.RandomState(0))
    vehicles = []
    for c in cars:
        lane = NET.get_lane(("0", "1", c.lane))
        v = IDMVehicle(
            road,
            lane.position(c.s, c.lat),
            lane.heading_at(c.s) + c.dyaw,
            speed=c.speed,
            target_speed=c.speed if c.target_speed is None else c.target_speed,
        )
        road.vehicles.append(v)
        vehicles.append(v)
    _set_params(vehicles[0], p)
    return road, vehicles


def _view(scenes: list[list[IDMVehicle]]) -> idm.TrafficView:
    """B scenes (padded with invalid agents) as one TrafficView.

    highway-env's ``IDMVehicle.acceleration`` clips the desired speed of the vehicle it evaluates
    to that vehicle's lane speed limit; our IDM takes the desired speed as given, so it is clipped
    here, as ``IDMPlanner`` does for the AV.
    """
    n = max(len(s) for s in scenes)
    state = torch.zeros(len(scenes), n, 5, dtype=F64)
    valid = torch.zeros(len(scenes), n, dtype=torch.bool)
    for b, vehicles in enumerate(scenes):
        for i, v in enumerate(vehicles):
            target = float(np.clip(v.target_speed, 0, v.lane.speed_limit))
            state[b, i] = torch.tensor([*v.position, v.heading, v.speed, target], dtype=F64)
            valid[b, i] = True
    return idm.TrafficView(state[..., :2], state[..., 2], state[..., 3], valid, state[..., 4])


def _ego_lane(scenes: list[list[IDMVehicle]]) -> torch.Tensor:
    return torch.tensor([[MAP.index_of[tuple(s[0].lane_index)]] for s in scenes])


def _batch_geom(b: int) -> L.LaneGeometry:
    return L.LaneGeometry.from_scenario(Scenario.stack([SC] * b))


# ------------------------------------------------------------------------------ IDM
def _idm_scenes() -> dict[str, list[Car]]:
    scenes: dict[str, list[Car]] = {}
    for v in (0.0, 10.0, 25.0, 35.0):
        for v0 in (25.0, 30.0):
            scenes[f"free v={v} v0={v0}"] = [Car(1, 100.0, v, v0)]
    for gap in (6.0, 15.0, 30.0, 60.0, 120.0):
        for dv in (-5.0, 0.0, 5.0, 10.0):
            scenes[f"leader gap={gap} dv={dv}"] = [
                Car(1, 100.0, 25.0, 30.0),
                Car(1, 100 + gap, 25 - dv),
            ]
    # a leader off-centre and turned: the closing speed is the projection on the ego's heading
    scenes["leader lat=1.4 turned"] = [
        Car(1, 100.0, 25.0, 30.0, dyaw=0.05),
        Car(1, 125.0, 20.0, lat=1.4, dyaw=-0.2),
    ]
    scenes["ego turned, leader"] = [
        Car(1, 100.0, 22.0, 30.0, lat=-0.8, dyaw=0.1),
        Car(1, 130.0, 24.0),
    ]
    scenes["leader in other lane"] = [
        Car(1, 100.0, 25.0, 30.0),
        Car(0, 110.0, 10.0),
        Car(2, 115.0, 0.0),
    ]
    scenes["vehicle behind"] = [Car(1, 100.0, 25.0, 30.0), Car(1, 92.0, 30.0)]
    scenes["leader and other lanes"] = [
        Car(1, 100.0, 25.0, 30.0),
        Car(1, 140.0, 20.0),
        Car(1, 170.0, 5.0),  # behind the leader: not the leader
        Car(0, 105.0, 0.0),
        Car(1, 80.0, 35.0),
    ]
    return scenes


@pytest.mark.parametrize("p", [DEFAULT, CUSTOM], ids=["default", "custom"])
def test_idm_matches_highway_env_on_scripted_scenes(p):
    names, scripted = zip(*_idm_scenes().items(), strict=True)
    roads = [_road(list(cars), p) for cars in scripted]
    scenes = [vs for _, vs in roads]
    ref, leader = [], []
    for road, vs in roads:
        front, rear = road.neighbour_vehicles(vs[0], vs[0].lane_index)
        ref.append(vs[0].acceleration(ego_vehicle=vs[0], front_vehicle=front, rear_vehicle=rear))
        leader.append(-1 if front is None else vs.index(front))
    ref = np.array(ref)

    B = len(scenes)
    geom, view, lane = _batch_geom(B), _view(scenes), _ego_lane(scenes)
    index = torch.zeros(B, 1, dtype=torch.long)
    step = idm.idm_step(geom, lane, lane, index, view, p)[:, 0].numpy()
    np.testing.assert_allclose(step, np.clip(ref, -idm.ACC_MAX, idm.ACC_MAX), atol=1e-9, rtol=0)

    # the unclipped IDM law on the leader found by neighbours_on_lane
    nb = idm.neighbours_on_lane(geom, lane, view.xy[:, :1], index, view.xy, view.valid)
    assert torch.where(nb.has_front, nb.front, -1)[:, 0].tolist() == leader  # the same leader
    velocity = view.speed[..., None] * torch.stack([torch.cos(view.yaw), torch.sin(view.yaw)], -1)
    front_vel = velocity.gather(1, nb.front[..., None].expand(B, 1, 2))
    heading = torch.stack([torch.cos(view.yaw[:, :1]), torch.sin(view.yaw[:, :1])], -1)
    closing = ((velocity[:, :1] - front_vel) * heading).sum(-1)  # dv . e_self (vector form)
    raw = idm.idm_acceleration(
        view.speed[:, :1], view.target_speed[:, :1], nb.front_gap, closing, nb.has_front, p
    )[:, 0].numpy()
    np.testing.assert_allclose(raw, ref, atol=1e-9, rtol=1e-12)

    # highway-env itself ignores vehicles in other lanes and behind: same as the free road
    free = dict(zip(names, ref, strict=True))
    assert free["leader in other lane"] == free["vehicle behind"] == free["free v=25.0 v0=30.0"]
    assert (np.diff([free[f"leader gap={g} dv=5.0"] for g in (6.0, 15.0, 30.0, 60.0)]) > 0).all()


@pytest.mark.parametrize("seed", range(20))
def test_neighbours_match_road_neighbour_vehicles(seed):
    """Front/rear vehicles of every vehicle on every lane of its road, in random traffic."""
    env = HighwayEnv(config={"vehicles_count": 25, "lanes_count": 3 + seed % 2})
    env.reset(seed=seed)
    for _ in range(seed % 3):
        env.step(1)  # IDLE, 15 simulation steps: vehicles mid lane change
    road = env.unwrapped.road
    vehicles = road.vehicles
    assert len(vehicles) >= 20
    sc, m = _map_scenario(road.network)
    geom = L.LaneGeometry.from_scenario(sc)
    xy = torch.tensor(np.array([v.position for v in vehicles]), dtype=F64)[None]
    queries = [
        (i, lane_index)
        for i, v in enumerate(vehicles)
        for lane_index in road.network.all_side_lanes(v.lane_index)
    ]
    self_index = torch.tensor([[i for i, _ in queries]])
    lanes = torch.tensor([[m.index_of[li] for _, li in queries]])
    nb = idm.neighbours_on_lane(
        geom,
        lanes,
        xy[:, self_index[0]],
        self_index,
        xy,
        torch.ones(1, len(vehicles), dtype=torch.bool),
    )
    for k, (i, lane_index) in enumerate(queries):
        front, rear = road.neighbour_vehicles(vehicles[i], lane_index)
        lane = road.network.get_lane(lane_index)
        s_self = lane.local_coordinates(vehicles[i].position)[0]
        assert bool(nb.has_front[0, k]) == (front is not None), (i, lane_index)
        assert bool(nb.has_rear[0, k]) == (rear is not None), (i, lane_index)
        if front is not None:
            assert vehicles[int(nb.front[0, k])] is front, (i, lane_index)
            gap = lane.local_coordinates(front.position)[0] - s_self
            assert abs(nb.front_gap[0, k].item() - gap) < 1e-9
        if rear is not None:
            assert vehicles[int(nb.rear[0, k])] is rear, (i, lane_index)
            gap = s_self - lane.local_coordinates(rear.position)[0]
            assert abs(nb.rear_gap[0, k].item() - gap) < 1e-9


# ------------------------------------------------------------------------------ MOBIL
# (scene, expected ego lane id after the decision with politeness 0, with politeness 0.5)
MOBIL_SCENES = {
    "slow leader, free side lane: change": (
        [Car(0, 100.0, 25.0, 30.0), Car(0, 125.0, 15.0)],
        1,
        1,
    ),
    "slow leader, fast new follower close behind: unsafe": (
        [Car(0, 100.0, 25.0, 30.0), Car(0, 125.0, 15.0), Car(1, 92.0, 30.0)],
        0,
        0,
    ),
    "free road: no incentive": ([Car(0, 100.0, 25.0, 30.0)], 0, 0),
    "side lane as slow: no incentive": (
        [Car(0, 100.0, 25.0, 30.0), Car(0, 125.0, 15.0), Car(1, 125.0, 15.0)],
        0,
        0,
    ),
    "middle lane, both sides free: right wins (checked last)": (
        [Car(1, 100.0, 25.0, 30.0), Car(1, 125.0, 15.0)],
        2,
        2,
    ),
    "middle lane, right side blocked: left": (
        [Car(1, 100.0, 25.0, 30.0), Car(1, 125.0, 15.0), Car(2, 96.0, 30.0)],
        0,
        0,
    ),
    "nearly stopped ego never changes": (
        [Car(0, 100.0, 0.5, 30.0), Car(0, 108.0, 0.0)],
        0,
        0,
    ),
    "old follower gains: change only when polite": (
        [Car(0, 100.0, 25.0, 25.0), Car(0, 80.0, 28.0, 30.0)],
        0,
        1,
    ),
    "new follower loses: change only when selfish": (
        [Car(0, 100.0, 28.0, 30.0), Car(0, 190.0, 25.0), Car(1, 68.0, 24.0, 30.0)],
        1,
        0,
    ),
}


@pytest.mark.parametrize("politeness", [0.0, 0.5])
def test_mobil_matches_highway_env(politeness):
    p = idm.IDMParams(politeness=politeness)
    names = list(MOBIL_SCENES)
    roads = [_road(MOBIL_SCENES[n][0], p) for n in names]
    ref = []
    for _, vs in roads:
        ego = vs[0]
        ego.timer = 2 * ego.LANE_CHANGE_DELAY  # its decision tick: change_lane_policy runs MOBIL
        ego.change_lane_policy()
        ref.append(ego.target_lane_index[2])
    expected = [MOBIL_SCENES[n][1 if politeness == 0.0 else 2] for n in names]
    assert ref == expected  # the scripted situations do what their names say, in highway-env

    scenes = [vs for _, vs in roads]
    B = len(scenes)
    lane = _ego_lane(scenes)
    new = idm.mobil_decision(
        _batch_geom(B),
        torch.cat([SC.lane_left] * B),
        torch.cat([SC.lane_right] * B),
        lane,
        lane.clone(),
        torch.zeros(B, 1, dtype=torch.long),
        _view(scenes),
        p,
        torch.ones(B, 1, dtype=torch.bool),
    )[:, 0]
    ours = [MAP_ID[int(i)] for i in new]
    assert dict(zip(names, ours, strict=True)) == dict(zip(names, ref, strict=True))


def test_mobil_single_lane_checks_match_mobil():
    """``IDMVehicle.mobil(lane)`` for each side lane alone agrees with our gain/safety tests
    (a one-side-lane road: our decision is exactly that lane's MOBIL verdict)."""
    for politeness in (0.0, 0.5):
        p = idm.IDMParams(politeness=politeness)
        for name, (cars, *_) in MOBIL_SCENES.items():
            if cars[0].lane != 0 or cars[0].speed < 1:
                continue
            _, vs = _road(cars, p)
            verdict = vs[0].mobil(("0", "1", 1))
            lane = _ego_lane([vs])
            new = idm.mobil_decision(
                GEOM,
                SC.lane_left,
                SC.lane_right,
                lane,
                lane.clone(),
                torch.zeros(1, 1, dtype=torch.long),
                _view([vs]),
                p,
                torch.ones(1, 1, dtype=torch.bool),
            )
            assert (MAP_ID[int(new)] == 1) == verdict, (name, politeness)


# ------------------------------------------------------------------------------ closed loop
def _logged_scenario(
    agents: list[tuple[float, float, float]],
    steps: int,
    lanes: int = 2,
    regions: tuple[tuple[float, float], ...] = (),
) -> Scenario:
    """Agents (x, y, speed) driving straight at constant speed on a ``lanes``-lane road
    (y = 0, 4, ...), and parked-car regions (4.8 m x 1.9 m) centred at ``regions`` (x, y)."""
    base, _ = map_scenario(RoadNetwork.straight_road_network(lanes, length=1000))
    n = len(agents)
    t = torch.arange(steps, dtype=F64) * DT
    xy = torch.zeros(1, n, steps, 2, dtype=F64)
    speed = torch.zeros(1, n, steps, dtype=F64)
    for i, (x, y, v) in enumerate(agents):
        xy[0, i, :, 0], xy[0, i, :, 1], speed[0, i] = x + v * t, y, v
    return base.replace(
        agent_xy=xy,
        agent_yaw=torch.zeros(1, n, steps, dtype=F64),
        agent_speed=speed,
        agent_valid=torch.ones(1, n, steps, dtype=torch.bool),
        agent_size=torch.tensor([[5.0, 2.0]] * n, dtype=F64)[None],
        agent_type=torch.zeros(1, n, dtype=torch.long),
        region_box=torch.tensor([[x, y, 0.0, 4.8, 1.9] for x, y in regions], dtype=F64).view(
            1, -1, 5
        ),
        region_valid=torch.ones(1, len(regions), dtype=torch.bool),
    ).validate()


def _highway_env_idm_drive(
    agents: list[tuple[float, float, float]],
    steps: int,
    lanes: int = 2,
    obstacles: tuple[tuple[float, float], ...] = (),
    driver: int = 0,
) -> np.ndarray:
    """highway-env IDMVehicle (agent ``driver``) among stopped/constant-speed Vehicles and
    ``Obstacle`` road objects at ``obstacles`` (x, y). Its states [steps + 1, 4]."""
    road = Road(
        RoadNetwork.straight_road_network(lanes, length=1000), np_random=np.random.RandomState(0)
    )
    cars = [
        IDMVehicle(road, [x, y], 0.0, speed=v, target_speed=v)
        if i == driver
        else Vehicle(road, [x, y], 0.0, v)
        for i, (x, y, v) in enumerate(agents)
    ]
    road.vehicles += cars
    road.objects += [Obstacle(road, [x, y]) for x, y in obstacles]
    ego = cars[driver]
    ego.timer = 1.05  # first MOBIL decision at step 0, as IDMPlanner's
    out = [[*ego.position, ego.heading, ego.speed]]
    for _ in range(steps):
        ego.act()
        ego.step(DT)
        out.append([*ego.position, ego.heading, ego.speed])
    return np.array(out)


def _crashes_in_highway_env(agents, steps, lanes, obstacles, driver) -> bool:
    """Whether highway-env's IDMVehicle of the same scene touches an obstacle (its own
    collision check, ``Road.act`` / ``Vehicle.handle_collisions`` with the objects)."""
    road = Road(
        RoadNetwork.straight_road_network(lanes, length=1000), np_random=np.random.RandomState(0)
    )
    x, y, v = agents[driver]
    ego = IDMVehicle(road, [x, y], 0.0, speed=v, target_speed=v)
    road.vehicles.append(ego)
    road.objects += [Obstacle(road, [a, b]) for a, b in obstacles]
    ego.timer = 1.05
    for _ in range(steps):
        road.act()
        road.step(DT)
    return bool(ego.crashed)


PARKED_AHEAD = [(100.0, 4.0, 25.0)]
"""An AV at 25 m/s in the middle lane (y = 4) of a 3-lane road (y = 0, 4, 8) ..."""
OBSTACLE = ((180.0, 4.0),)
"""... and a parked obstacle 80 m ahead in its lane."""


def test_idm_planner_passes_a_parked_obstacle_by_changing_lanes_as_highway_env_does():
    """highway-env's IDMVehicle at 25 m/s with an ``Obstacle`` 80 m ahead in its lane changes
    lanes (``Road.neighbour_vehicles`` iterates vehicles + objects, so MOBIL sees it) and drives
    on. Our IDMPlanner on the same scene, the obstacle an undrivable region: the same decision,
    the same trajectory (1e-6 m), no collision. Before regions reached MOBIL it stopped behind."""
    steps = 100
    ref = _highway_env_idm_drive(PARKED_AHEAD, steps, lanes=3, obstacles=OBSTACLE)
    assert abs(ref[-1, 1] - 8.0) < 0.1 and ref[-1, 0] > 180.0 + 10  # highway-env: right lane
    assert ref[:, 3].min() > 20.0  # it drives on, it does not stop
    assert not _crashes_in_highway_env(PARKED_AHEAD, steps, 3, OBSTACLE, 0)
    sc = _logged_scenario(PARKED_AHEAD, steps + 1, lanes=3, regions=OBSTACLE)
    r = rollout(sc, IDMPlanner(allow_reverse=True))
    assert not r.collided.any() and not r.went_offroad.any()
    np.testing.assert_allclose(r.ego[0].numpy(), ref, atol=1e-6, rtol=0)


def test_a_reactive_traffic_car_passes_a_parked_obstacle_as_highway_env_does():
    """The same scene with the IDM car as traffic (agent 1, reactive in ``traffic="idm"``) and
    a stopped AV 100 m behind it in another lane: the car changes lanes around the region as
    highway-env's IDMVehicle does around its ``Obstacle`` (1e-6 m) and never touches it."""
    steps = 100
    agents = [(0.0, 0.0, 0.0), (100.0, 4.0, 25.0)]
    ref = _highway_env_idm_drive(agents, steps, lanes=3, obstacles=OBSTACLE, driver=1)
    assert abs(ref[-1, 1] - 8.0) < 0.1 and ref[-1, 0] > 190.0
    sc = _logged_scenario(agents, steps + 1, lanes=3, regions=OBSTACLE)
    r = rollout(sc, IDMPlanner(enable_lane_change=False), traffic="idm")
    car = r.agent_state[0, 1].numpy()
    np.testing.assert_allclose(car, ref, atol=1e-6, rtol=0)
    boxes = torch.cat([r.agent_state[0, 1, :, :3], torch.tensor([[5.0, 2.0]] * (steps + 1))], -1)
    assert not overlap_with(boxes[None], sc.region_box, sc.region_valid).any()


def test_a_replay_idm_car_whose_log_runs_into_a_region_brakes_behind_it():
    """A logged car at 20 m/s whose path runs through a parked-car region 60 m ahead: in
    replay-IDM traffic it brakes and stops behind the region (it used to drive through it); in
    replay it follows its log through the box (replay reacts to nothing)."""
    steps = 80
    agents = [(0.0, 0.0, 0.0), (100.0, 4.0, 20.0)]
    sc = _logged_scenario(agents, steps + 1, lanes=3, regions=((160.0, 4.0),))
    size = torch.tensor([5.0, 2.0], dtype=F64).expand(steps + 1, 2)
    for traffic, crosses in (("replay-idm", False), ("replay", True)):
        r = rollout(sc, IDMPlanner(enable_lane_change=False), traffic=traffic)
        boxes = torch.cat([r.agent_state[0, 1, :, :3], size], -1)
        hit = overlap_with(boxes[None], sc.region_box, sc.region_valid).any().item()
        assert hit is crosses, traffic
    r = rollout(sc, IDMPlanner(enable_lane_change=False), traffic="replay-idm")
    car = r.agent_state[0, 1]
    assert car[-1, 3].abs() < 0.5 and car[:, 0].max() < 160.0 - 2.4 - 2.5


def test_idm_planner_stops_behind_a_stopped_car_when_the_side_lane_is_blocked():
    """AV at 25 m/s in lane y=4, a stopped car 60 m ahead in its lane and a stopped car next to
    it in the adjacent lane (no MOBIL gain): IDM brakes and stops behind, in lane, like
    highway-env's IDMVehicle. Scene 2 moves the adjacent car 5 m further: both change lanes."""
    steps = 150
    blocked = [(100.0, 4.0, 25.0), (160.0, 4.0, 0.0), (160.0, 0.0, 0.0)]
    escape = [(100.0, 4.0, 25.0), (160.0, 4.0, 0.0), (165.0, 0.0, 0.0)]
    sc = Scenario.stack([_logged_scenario(a, steps + 1) for a in (blocked, escape)])
    r = rollout(sc, IDMPlanner(allow_reverse=True))  # highway-env's IDMVehicle rolls back
    assert not r.collided.any() and not r.went_offroad.any()
    ego = r.ego[0].numpy()
    assert abs(ego[-1, 3]) < 0.1  # stopped
    bumper_gap = 160.0 - ego[:, 0].max() - 5.0
    assert 0 < bumper_gap < 10.0
    assert np.abs(ego[:, 1] - 4.0).max() < 1e-9  # never left its lane
    for b, agents in enumerate((blocked, escape)):
        ref = _highway_env_idm_drive(agents, steps)
        np.testing.assert_allclose(r.ego[b].numpy(), ref, atol=1e-6, rtol=0)
    assert r.ego[1, -1, 1].item() < 2.0  # scene 2: moved to lane y=0
    # by default the AV stops at speed 0 where highway-env's IDM rolls backwards
    assert (ego[:, 3] < -1e-3).any()
    stop = rollout(sc, IDMPlanner())
    assert (stop.ego[0, :, 3] >= 0).all() and not stop.collided.any()
    assert abs(stop.ego[0, -1, 3].item()) < 0.1 and stop.ego[0, :, 0].max() <= 155.0


# ------------------------------------------------------------------------------ curved lanes
# Measuring helper repeated from tools/parity_curved.py (tools/ is not a package). Our
# meta-action controller on the chord polylines vs highway-env's MDPVehicle on the analytic
# lanes, IDLE for 50 steps; our successor choice prefers the lanes highway-env targeted.
CURVE_STEPS = 50


def _curved_deviation(world, lane_index, s0, lat0, speed, destination):
    net = {"merge": MergeEnv, "intersection": IntersectionEnv}[world]()
    with preserve_idm_class_params():  # MergeEnv.reset rewrites IDMVehicle class attributes
        net.reset(seed=0)
    net = net.unwrapped.road.network
    speeds = (0.0, 4.5, 9.0) if world == "intersection" else (20.0, 25.0, 30.0)
    road = Road(net, np_random=np.random.RandomState(0))
    lane = net.get_lane(lane_index)
    v = MDPVehicle(road, lane.position(s0, lat0), lane.heading_at(s0), speed, target_speeds=speeds)
    if destination is not None:
        v.plan_route_to(destination)
    road.vehicles.append(v)
    start = torch.tensor([*v.position, v.heading, v.speed], dtype=F64).view(1, 1, 4)
    followed, ref = {v.target_lane_index}, []
    for _ in range(CURVE_STEPS):
        v.act("IDLE")
        v.act()
        v.step(DT)
        followed.add(v.target_lane_index)
        ref.append([*v.position, v.heading])
    sc, m = _map_scenario(net)
    geom = L.LaneGeometry.from_scenario(sc)
    ts = torch.tensor(speeds, dtype=F64)
    route = torch.ones(1, 1, sc.num_lanes, dtype=F64)
    route[0, 0, [m.index_of[tuple(i)] for i in followed]] = 0.0
    state = start
    st = C.init_meta_state(state[..., 3], torch.tensor([[m.index_of[lane_index]]]), ts)
    idle = torch.tensor([[int(C.MetaAction.IDLE)]])
    ours = []
    for _ in range(CURVE_STEPS):
        st, acc, steer = C.meta_action_control(
            geom, sc.lane_left, sc.lane_right, sc.lane_succ, st, idle, state, ts, route
        )
        state = bicycle_step(state, acc, steer, DT)
        ours.append(state[0, 0, :3].numpy())
    ours, ref = np.array(ours), np.array(ref)
    pos = np.linalg.norm(ours[:, :2] - ref[:, :2], axis=-1)
    head = np.abs((ours[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return pos.max(), head.max()


# Bounds = 2x the max measured by tools/parity_curved.py over its mapped starts (merge ramp:
# 0.023 m / 0.0018 rad; intersection turns: 0.327 m / 0.066 rad, right turn worst). The deviation
# is geometric, not noise: piecewise-constant chord headings (1 m chords; 0.11 rad per chord on
# the 9 m right-turn radius), and highway-env extrapolating a circular lane as a circle before its
# start when follow_road switches 2.5 m early (lat -0.34 m there), where ours extends straight.
CURVED_STARTS = [
    ("merge", ("j", "k", 0), 110.0, 0.0, 25.0, None, 0.05, 0.004),
    ("merge", ("k", "b", 0), 20.0, -0.5, 22.0, None, 0.05, 0.004),
    ("intersection", ("o0", "ir0", 0), 85.0, 0.3, 9.0, "o3", 0.65, 0.13),  # right turn
    ("intersection", ("o0", "ir0", 0), 70.0, 0.0, 9.0, "o1", 0.65, 0.13),  # left turn
    ("intersection", ("o0", "ir0", 0), 90.0, 0.3, 4.5, "o2", 1e-6, 1e-6),  # straight on
]


@pytest.mark.parametrize(
    "world, lane_index, s0, lat0, speed, destination, max_pos, max_head", CURVED_STARTS
)
def test_curved_lane_deviation_is_bounded(
    world, lane_index, s0, lat0, speed, destination, max_pos, max_head
):
    pos, head = _curved_deviation(world, lane_index, s0, lat0, speed, destination)
    assert pos < max_pos and head < max_head, (pos, head)


def test_steer_for_slip_keeps_its_sign_at_saturation():
    # float32 asin(-1) rounds below -pi/2, where tan flips sign: atan(2 tan(asin(-1))) = +pi/2
    z = torch.tensor([-1.0, -0.999, -0.5, 0.0, 0.5, 0.999, 1.0])
    got = steer_for_slip(z)
    assert torch.equal(torch.sign(got), torch.sign(z))
    assert got[0].item() == pytest.approx(-torch.pi / 2)
    assert got[-1].item() == pytest.approx(torch.pi / 2)
    inner = z[1:-1].double()
    ref = torch.atan(2 * torch.tan(torch.asin(inner)))
    assert torch.allclose(steer_for_slip(inner), ref, atol=1e-12)


def test_a_slow_av_off_its_lane_centre_steers_back_towards_it():
    # 3 m/s, 0.8 m right of the centre of lane y = 4: the heading command saturates (the case
    # that used to steer the wrong way, away from the centre and into the next lane)
    sc = make_scenario([AgentSpec(0.0, 4.8, speed=3.0)], steps=31)
    geom = L.LaneGeometry.from_scenario(sc)
    state = sc.state_at(sc.t_now)[:, :1]
    steer = C.steering_control(geom, torch.tensor([[1]]), state)
    assert steer.item() == pytest.approx(-C.MAX_STEER)  # full lock to the left (towards -y)
    r = rollout(sc, IDMPlanner(enable_lane_change=False), horizon=30)
    lat = (r.ego[0, :, 1] - 4.0).abs()
    assert lat[10] < 0.5 * lat[0] and lat.max() <= lat[0] + 1e-5


def test_idm_planner_brakes_for_an_undrivable_region_ahead():
    # a parked-car region 60 m ahead in the AV's lane, side lanes blocked by stopped cars: the
    # planner stops behind it (it used to see only agents and drove into it)
    agents = [AgentSpec(0.0, 4.0, speed=20.0), AgentSpec(62.0, 0.0), AgentSpec(62.0, 8.0)]
    sc = make_scenario(agents, steps=101, regions=[(60.0, 4.0, 0.0, 4.8, 1.9)])
    r = rollout(sc, IDMPlanner())
    assert not r.collided.any()
    assert r.ego[0, -1, 3].abs() < 0.5 and r.ego[0, :, 0].max() < 60.0 - 2.4 - 2.5
