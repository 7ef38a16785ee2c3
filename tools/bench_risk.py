"""Benchmark: the batched anchor risk model vs a per-scenario python-fcl baseline.

Workload (issue 4): 256 scenarios x 30 agents x 50 future steps x 9 grid anchors. The batch is
``marl_edit.sources.highway.generate("highway", 8, seed)`` (30 agents, 50 future steps) tiled to
256 with ``Scenario.index`` (recording 256 highway-env scenarios is slow); ``--source synthetic``
uses seeded random traffic on a 3-lane straight road instead (no highway-env needed).

Printed (median of ``--repeats`` runs after a warm-up, in ms for the whole batch):

- anchor generation alone (``AnchorRisk.anchors``: bicycle + steering controller, 50 steps),
- the risk check given the anchors (SAT with the swept-bounds prefilter + drivable area),
- the total ``AnchorRisk()(scenario)`` against the issue's target (< 150 ms, goal 50 ms),
- the same check with the dense SAT (``RiskConfig(prefilter=False)``), for reference,
- the baseline, measured in the same process on ``--fcl-scenes`` scenarios and scaled to the
  batch: one scenario at a time, each anchor box at each step collided with a python-fcl
  ``DynamicAABBTreeCollisionManager`` of that step's agent and region boxes (managers and
  objects built inside the timed region, as a fresh scenario needs them), plus
  ``lanes.on_road`` for that scenario alone. Its safe flags are checked against ours.

Ratios are baseline / ours. Run: ``python tools/bench_risk.py [--threads 1] [--device cpu]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import time

import numpy as np
import torch

from marl_edit.geometry import lanes as L
from marl_edit.risk import AnchorRisk, RiskConfig
from marl_edit.risk.anchors import Anchors
from marl_edit.scenario import Scenario
from marl_edit.sim.collision import box_corners

TARGET_MS = 150.0
GOAL_MS = 50.0
FCL_HEIGHT = 0.1  # [m] thickness of the 3D boxes handed to fcl


def highway_batch(batch: int, seed: int) -> Scenario:
    from marl_edit.sources.highway import TrafficConfig, generate

    base = generate("highway", 8, seed, config=TrafficConfig(n_agents=30, future_steps=50))
    return base.index([i % base.batch_size for i in range(batch)])


def synthetic_batch(batch: int, seed: int, n_agents: int = 30) -> Scenario:
    """Seeded random traffic: 3 lanes, agents spread over 600 m at 15-30 m/s, a parked box."""
    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    g = torch.Generator().manual_seed(seed)
    scenes = []
    for _ in range(min(batch, 8)):
        r = torch.rand(n_agents, 5, generator=g).tolist()
        specs = [AgentSpec(0.0, 4.0 * int(3 * r[0][0]), speed=15 + 15 * r[0][1])]
        for row in r[1:]:
            specs.append(
                AgentSpec(-100 + 600 * row[0], 4.0 * int(3 * row[1]), speed=15 + 15 * row[2])
            )
        scenes.append(
            make_scenario(specs, regions=[(150.0, 8.0, 0.0, 5.0, 2.0)], steps=61, t_now=10)
        )
    base = Scenario.stack(scenes)
    return base.index([i % base.batch_size for i in range(batch)])


def median_ms(fn, repeats: int, sync) -> float:
    fn()  # warm-up
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


# ----------------------------------------------------------------------------- fcl baseline
def _fcl_object(fcl, box: np.ndarray):
    """A thin 3D box at z = 0 with yaw about z (quaternion w, x, y, z)."""
    quat = np.array([math.cos(box[2] / 2), 0.0, 0.0, math.sin(box[2] / 2)])
    tf = fcl.Transform(quat, np.array([box[0], box[1], 0.0]))
    return fcl.CollisionObject(fcl.Box(float(box[3]), float(box[4]), FCL_HEIGHT), tf)


def fcl_safe(sc: Scenario, anchors: Anchors, config: RiskConfig) -> np.ndarray:
    """The risk check of one scenario (B = 1) the per-scenario way: fcl for the boxes, one
    ``lanes.on_road`` call for the corners. Returns safe [M] (bool)."""
    import fcl

    h, m = anchors.horizon, anchors.num_anchors
    ego = anchors.boxes(sc.agent_size[:, 0])[0, :, 1:].double().numpy()  # [M, H, 5]
    boxes = sc.agent_box[0, 1:].double().numpy()  # [N - 1, T, 5]
    valid = sc.agent_valid[0, 1:].numpy()
    regions = sc.region_box[0, sc.region_valid[0]].double().numpy()
    region_objs = [_fcl_object(fcl, r) for r in regions]
    unsafe = np.zeros(m, dtype=bool)
    for k in range(1, h + 1):
        t = sc.t_now + k
        objs = list(region_objs)
        if t < sc.num_steps:
            objs += [_fcl_object(fcl, boxes[n, t]) for n in np.flatnonzero(valid[:, t])]
        if not objs:
            continue
        manager = fcl.DynamicAABBTreeCollisionManager()
        manager.registerObjects(objs)
        manager.setup()
        for i in range(m):
            data = fcl.CollisionData()
            manager.collide(_fcl_object(fcl, ego[i, k - 1]), data, fcl.defaultCollisionCallback)
            unsafe[i] |= data.result.is_collision
    geom = L.LaneGeometry.from_scenario(sc)
    ego_t = anchors.boxes(sc.agent_size[:, 0])[:, :, 1:]
    corners = box_corners(ego_t).reshape(1, -1, 2)
    off = ~L.on_road(geom, corners, config.road_margin).view(m, -1).all(-1)
    return anchors.exists[0].numpy() & ~(unsafe | off.numpy())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--source", default="highway", choices=["highway", "synthetic"])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--fcl-scenes", type=int, default=4, help="scenarios the baseline runs")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads; 1 (default) measured fastest on a busy 2-core machine "
        "(2 threads ran 10-30x slower from oversubscription)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    t0 = time.perf_counter()
    sc = highway_batch(args.batch, args.seed) if args.source == "highway" else None
    if sc is None:
        sc = synthetic_batch(args.batch, args.seed)
    sc = sc.to(device)
    build_s = time.perf_counter() - t0
    model = AnchorRisk()
    m, h = model.config.anchors.num_anchors, model.config.anchors.horizon
    print(
        f"workload: {sc.batch_size} scenarios x {sc.num_agents} agents x {h} steps x {m} anchors "
        f"({args.source}, {sc.dtype}, {device}, CPU threads: {torch.get_num_threads()}; "
        f"batch built in {build_s:.1f} s)"
    )

    anchors = model.anchors(sc)
    t_anchor = median_ms(lambda: model.anchors(sc), args.repeats, sync)
    t_check = median_ms(lambda: model(sc, anchors), args.repeats, sync)
    t_total = median_ms(lambda: model(sc), args.repeats, sync)
    dense = AnchorRisk(dataclasses.replace(model.config, prefilter=False))
    t_dense = median_ms(lambda: dense(sc, anchors), max(3, args.repeats // 3), sync)
    res = model(sc, anchors)
    assert torch.equal(dense(sc, anchors).safe, res.safe), "prefilter and dense SAT disagree"

    # Baseline on a subset, scaled to the batch.
    n_fcl = min(args.fcl_scenes, sc.batch_size)
    cpu_sc, cpu_anchors = sc.to("cpu"), anchors.index(list(range(sc.batch_size)))
    cpu_anchors = dataclasses.replace(
        cpu_anchors, state=cpu_anchors.state.cpu(), exists=cpu_anchors.exists.cpu()
    )
    per, agree = [], 0
    for i in range(n_fcl):
        one_sc, one_a = cpu_sc.index([i]), cpu_anchors.index([i])
        fcl_safe(one_sc, one_a, model.config)  # warm-up
        t1 = time.perf_counter()
        safe = fcl_safe(one_sc, one_a, model.config)
        per.append(time.perf_counter() - t1)
        agree += int((safe == res.safe[i].cpu().numpy()).sum())
    t_fcl = 1e3 * statistics.median(per) * sc.batch_size

    safe_frac = float(res.n_safe.sum()) / max(1, int(res.n_anchors.sum()))
    print(
        f"results: mean risk {res.risk.mean().item():.3f}, safe anchors {100 * safe_frac:.1f} %, "
        f"unsolvable {int((~res.solvable).sum())} / {sc.batch_size}"
    )
    print(f"anchor generation (grid, bicycle + controller):  {t_anchor:8.1f} ms")
    print(f"risk check given anchors (prefiltered SAT):      {t_check:8.1f} ms")
    print(
        f"total AnchorRisk()(scenario):                    {t_total:8.1f} ms  "
        f"(target < {TARGET_MS:.0f} ms: {'met' if t_total < TARGET_MS else 'MISSED'}; "
        f"goal {GOAL_MS:.0f} ms: {'met' if t_total < GOAL_MS else 'not met'})"
    )
    print(f"risk check given anchors, dense SAT:             {t_dense:8.1f} ms")
    print(
        f"baseline (per scenario: fcl manager + on_road), {n_fcl} scenarios scaled x"
        f"{sc.batch_size / n_fcl:.0f}: {t_fcl:8.1f} ms; agreement {agree} / {n_fcl * m} anchors"
    )
    print(f"speed-up baseline / risk check:  {t_fcl / t_check:7.1f}x")
    print(f"speed-up baseline / total:       {t_fcl / t_total:7.1f}x")
    print(f"speed-up dense / prefiltered:    {t_dense / t_check:7.1f}x")
    if agree != n_fcl * m:
        raise SystemExit("fcl baseline and AnchorRisk disagree")


if __name__ == "__main__":
    main()
