"""Deviation of our meta-action controller from highway-env's ``MDPVehicle`` on curved lanes.

Run: ``python tools/parity_curved.py``. For each start state, a highway-env ``MDPVehicle`` drives
IDLE for 50 steps at 10 Hz on highway-env's analytic lanes, and the same start state is driven by
``controllers.meta_action_control`` + ``kinematics.bicycle_step`` on our polylines (chords of
``CURVE_SPACING`` = 1 m, piecewise-constant headings). Worlds: merge (straight ramp ``j-k``, the
sine ramp ``k-b``, then ``b-c`` lane 2, ending before the ramp's end at x = 310 m; one extra row
drives past that end, where our map has no successor), intersection (right/left/straight from
``o0``, route planned with ``plan_route_to``) and a straight highway for reference. Our successor choice is told the route highway-env took: ``route_choice`` scores 0 for
every lane highway-env's vehicle targeted (``target_lane_index``), 1 elsewhere.

Prints one row per world/route: max and mean position deviation [m] over all steps and starts,
and the max heading deviation [rad]. Standalone on purpose (tools/ is not a package); the bound
test in ``tests/sim/test_idm.py`` repeats the ~30 measuring lines.
"""

from __future__ import annotations

import numpy as np
import torch
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.controller import MDPVehicle

from marl_edit.geometry import lanes as L
from marl_edit.sim import controllers as C
from marl_edit.sim.bicycle import bicycle_step
from marl_edit.sources.highway import map_scenario

STEPS = 50
DT = 0.1
MERGE_SPEEDS = (20.0, 25.0, 30.0)  # MDPVehicle.DEFAULT_TARGET_SPEEDS [m/s]
INTERSECTION_SPEEDS = (0.0, 4.5, 9.0)  # IntersectionEnv's DiscreteMetaAction target speeds [m/s]

# (world, route label, start lane, s0 [m], lat0 [m], speed [m/s], destination node or None)
STARTS = [
    ("merge", "ramp j-k > k-b > b-c", ("j", "k", 0), 110.0, 0.0, 25.0, None),
    ("merge", "ramp j-k > k-b > b-c", ("j", "k", 0), 130.0, 0.5, 20.0, None),
    ("merge", "ramp j-k > k-b > b-c", ("k", "b", 0), 0.0, 0.0, 20.0, None),
    ("merge", "ramp j-k > k-b > b-c", ("k", "b", 0), 20.0, -0.5, 22.0, None),
    ("merge", "ramp j-k > k-b > b-c", ("k", "b", 0), 40.0, 0.0, 20.0, None),
    # Known gap, kept visible: at the end of b-c lane 2 (x = 310 m) highway-env's next_lane goes on
    # to c-d lane 1, 4 m to the left; road_to_map links lanes only when they touch
    # (SUCCESSOR_TOLERANCE), so ours has no successor and drives straight on off the map.
    ("merge", "ramp end > c-d (unmapped)", ("b", "c", 2), 40.0, 0.0, 20.0, None),
    ("intersection", "o0 right (o3)", ("o0", "ir0", 0), 70.0, 0.0, 9.0, "o3"),
    ("intersection", "o0 right (o3)", ("o0", "ir0", 0), 85.0, 0.3, 9.0, "o3"),
    ("intersection", "o0 right (o3)", ("o0", "ir0", 0), 90.0, 0.0, 4.5, "o3"),
    ("intersection", "o0 left (o1)", ("o0", "ir0", 0), 70.0, 0.0, 9.0, "o1"),
    ("intersection", "o0 left (o1)", ("o0", "ir0", 0), 85.0, 0.3, 9.0, "o1"),
    ("intersection", "o0 left (o1)", ("o0", "ir0", 0), 90.0, 0.0, 4.5, "o1"),
    ("intersection", "o0 straight (o2)", ("o0", "ir0", 0), 70.0, 0.0, 9.0, "o2"),
    ("intersection", "o0 straight (o2)", ("o0", "ir0", 0), 90.0, 0.3, 4.5, "o2"),
    ("straight", "4 lanes, lane 1", ("0", "1", 1), 50.0, 0.0, 25.0, None),
    ("straight", "4 lanes, lane 1", ("0", "1", 1), 50.0, 1.0, 22.0, None),
]


def network(world: str):
    if world == "straight":
        return RoadNetwork.straight_road_network(4, length=10000)
    env = {"merge": MergeEnv, "intersection": IntersectionEnv}[world]()
    env.reset(seed=0)
    return env.unwrapped.road.network


def highway_env_run(net, lane_index, s0, lat0, speed, speeds, destination):
    """IDLE for STEPS steps as ``env.step`` does (act(IDLE), road.act() -> act(), step)."""
    road = Road(net, np_random=np.random.RandomState(0))
    lane = net.get_lane(lane_index)
    v = MDPVehicle(road, lane.position(s0, lat0), lane.heading_at(s0), speed, target_speeds=speeds)
    if destination is not None:
        v.plan_route_to(destination)
    road.vehicles.append(v)
    start = np.array([*v.position, v.heading, v.speed])
    followed, out = {v.target_lane_index}, []
    for _ in range(STEPS):
        v.act("IDLE")
        v.act()
        v.step(DT)
        followed.add(v.target_lane_index)
        out.append([*v.position, v.heading, v.speed])
    return start, np.array(out), followed


def our_run(net, lane_index, start, speeds, followed):
    sc, m = map_scenario(net)
    geom = L.LaneGeometry.from_scenario(sc)
    ts = torch.tensor(speeds, dtype=torch.float64)
    route = torch.ones(1, 1, sc.num_lanes, dtype=torch.float64)
    route[0, 0, [m.index_of[tuple(i)] for i in followed]] = 0.0  # highway-env's lanes
    state = torch.as_tensor(start, dtype=torch.float64).view(1, 1, 4)
    st = C.init_meta_state(state[..., 3], torch.tensor([[m.index_of[lane_index]]]), ts)
    idle = torch.tensor([[int(C.MetaAction.IDLE)]])
    out = []
    for _ in range(STEPS):
        st, acc, steer = C.meta_action_control(
            geom, sc.lane_left, sc.lane_right, sc.lane_succ, st, idle, state, ts, route
        )
        state = bicycle_step(state, acc, steer, DT)
        out.append(state[0, 0])
    return torch.stack(out).numpy()


def deviation(ours: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-step position deviation [m] and |wrapped heading deviation| [rad]."""
    pos = np.linalg.norm(ours[:, :2] - ref[:, :2], axis=-1)
    head = np.abs((ours[:, 2] - ref[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return pos, head


def main() -> None:
    nets: dict[str, object] = {}
    rows: dict[tuple[str, str], list] = {}
    for world, label, lane_index, s0, lat0, speed, dest in STARTS:
        net = nets.setdefault(world, network(world))
        speeds = INTERSECTION_SPEEDS if world == "intersection" else MERGE_SPEEDS
        start, ref, followed = highway_env_run(net, lane_index, s0, lat0, speed, speeds, dest)
        pos, head = deviation(our_run(net, lane_index, start, speeds, followed), ref)
        rows.setdefault((world, label), []).append((pos, head))
    header = f"{'world':<13} {'route':<26} {'runs':>4} {'max pos [m]':>12} {'mean pos [m]':>13} {'max head [rad]':>15}"
    print(header)
    print("-" * len(header))
    for (world, label), runs in rows.items():
        pos = np.concatenate([p for p, _ in runs])
        head = np.concatenate([h for _, h in runs])
        print(
            f"{world:<13} {label:<26} {len(runs):>4} {pos.max():>12.4f} {pos.mean():>13.4f} "
            f"{head.max():>15.4f}"
        )


if __name__ == "__main__":
    main()
