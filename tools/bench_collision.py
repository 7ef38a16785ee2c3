"""Benchmark: batched torch SAT (marl_edit.sim.collision) vs python-fcl's broad+narrow phase.

Workload: the anchor risk check. 9 AV anchor trajectories x 50 steps, each anchor box tested
against the 30 agent boxes of its step: 9 x 50 x 30 = 13,500 box pairs on a seeded 3-lane road.

- torch: one ``obb_overlap`` call on the broadcast [9, 50, 1, 5] x [1, 50, 30, 5] boxes, giving
  all 13,500 per-pair flags (warm-up first, median of repeats).
- fcl: one ``DynamicAABBTreeCollisionManager`` of the 30 agents per step; each anchor box is
  collided against its step's manager with ``manager.collide(obj, CollisionData(),
  fcl.defaultCollisionCallback)``, giving 450 per-anchor-step flags. The managers and the anchor
  collision objects are built outside the timed region (their build time is printed separately).

Both sides run on one CPU core by default (``--threads``), fcl being single-threaded.
The fcl side answers the smaller question ("does this anchor hit anything at this step?"), so
the ratio favours fcl. Agreement is checked on both levels: the per-anchor-step flags, and the
per-pair flags, recovered from fcl contacts (untimed).

A second, batched run repeats the workload for ``--batch`` scenes in one torch call (fcl: one
query per scene, anchor and step, as before).

Run: ``python tools/bench_collision.py [--device cuda] [--seed 0] [--batch 32]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import fcl
import numpy as np
import torch

from marl_edit.sim.collision import obb_overlap

N_ANCHORS = 9
N_STEPS = 50
N_AGENTS = 30
DT = 0.1  # [s]
LANE_WIDTH = 4.0  # [m]
N_LANES = 3
FCL_HEIGHT = 0.1  # [m] thickness of the 3D boxes handed to fcl


def road_scene(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """AV anchor boxes [A, T, 5] and agent boxes [T, N, 5] (float64) on a straight 3-lane road.

    The AV starts in the middle lane at 25 m/s; its anchors are 3 target lanes x 3 constant
    accelerations (-3, 0, +2 m/s^2), the lane change a cosine blend over 3 s. Agents are cars
    (80 %) and trucks spread 0-220 m along the road at 18-32 m/s, some drifting sideways.
    """
    g = torch.Generator().manual_seed(seed)

    def rand(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    t = torch.arange(N_STEPS, dtype=torch.float64) * DT  # [T]
    # Anchors.
    target_y = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64) * LANE_WIDTH
    accel = torch.tensor([-3.0, 0.0, 2.0], dtype=torch.float64)
    ty, ac = torch.meshgrid(target_y, accel, indexing="ij")
    ty, ac = ty.reshape(-1, 1), ac.reshape(-1, 1)  # [A, 1]
    v0, x0, y0 = 25.0, 60.0, LANE_WIDTH
    v = (v0 + ac * t).clamp(min=0.0)
    x = x0 + torch.cumsum(v * DT, -1) - v[:, :1] * DT
    blend = 0.5 - 0.5 * torch.cos(math.pi * (t / 3.0).clamp(max=1.0))
    y = y0 + (ty - y0) * blend
    dx = torch.diff(x, dim=-1, append=x[:, -1:] + v[:, -1:] * DT)
    dy = torch.diff(y, dim=-1, append=y[:, -1:])
    yaw = torch.atan2(dy, dx.clamp(min=1e-6))
    size = torch.tensor([4.8, 1.9], dtype=torch.float64).expand(N_ANCHORS, N_STEPS, 2)
    anchors = torch.cat([torch.stack([x, y, yaw], -1), size], -1)  # [A, T, 5]
    # Agents at constant velocity.
    lane = torch.randint(0, N_LANES, (N_AGENTS,), generator=g).double()
    ax0 = rand(N_AGENTS, lo=0.0, hi=220.0)
    ay0 = lane * LANE_WIDTH + rand(N_AGENTS, lo=-0.4, hi=0.4)
    speed = rand(N_AGENTS, lo=18.0, hi=32.0)
    ayaw = rand(N_AGENTS, lo=-0.03, hi=0.03)
    truck = torch.rand(N_AGENTS, generator=g) < 0.2
    length = torch.where(truck, rand(N_AGENTS, lo=8.0, hi=12.0), rand(N_AGENTS, lo=4.2, hi=5.2))
    width = torch.where(truck, torch.full_like(length, 2.5), rand(N_AGENTS, lo=1.7, hi=2.0))
    axs = ax0 + speed * torch.cos(ayaw) * t[:, None]  # [T, N]
    ays = ay0 + speed * torch.sin(ayaw) * t[:, None]
    agents = torch.stack(
        [axs, ays, ayaw.expand(N_STEPS, -1), length.expand(N_STEPS, -1), width.expand(N_STEPS, -1)],
        -1,
    )
    return anchors, agents


def fcl_transform(b: np.ndarray) -> fcl.Transform:
    """The pose of box b in 3D: translation (x, y, 0), rotation yaw about z (quaternion w, x, y, z)."""
    quat = np.array([math.cos(b[2] / 2), 0.0, 0.0, math.sin(b[2] / 2)])
    return fcl.Transform(quat, np.array([b[0], b[1], 0.0]))


def fcl_object(b: np.ndarray) -> tuple[fcl.CollisionObject, fcl.Box]:
    """A thin 3D box at z = 0, and its geometry (fcl contacts name the colliding geometries,
    which identifies the agent)."""
    geom = fcl.Box(b[3], b[4], FCL_HEIGHT)
    return fcl.CollisionObject(geom, fcl_transform(b)), geom


def median_time(fn, repeats: int, sync=lambda: None) -> float:
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", help="torch device for the SAT (cpu, cuda)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=200, help="torch repeats (fcl: 7)")
    parser.add_argument("--batch", type=int, default=32, help="scenes in the batched run (1: skip)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads; 1 (default) matches single-threaded fcl and is robust to a busy "
        "machine (two threads on a loaded 2-core box ran 20x slower from oversubscription)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    anchors, agents = road_scene(args.seed)  # [A, T, 5], [T, N, 5]
    # Same boxes, rounded to the torch dtype, on both sides.
    anchors = anchors.to(dtype).double()
    agents = agents.to(dtype).double()
    n_pairs = N_ANCHORS * N_STEPS * N_AGENTS
    print(
        f"workload: {N_ANCHORS} anchors x {N_STEPS} steps x {N_AGENTS} agents = {n_pairs} pairs "
        f"({args.dtype}, torch on {device}, CPU threads: {torch.get_num_threads()})"
    )

    # ---------------------------------------------------------------- torch
    ta = anchors.to(device, dtype)[:, :, None, :]  # [A, T, 1, 5]
    tb = agents.to(device, dtype)[None]  # [1, T, N, 5]
    for _ in range(10):
        obb_overlap(ta, tb)
    sync()
    t_torch = median_time(lambda: obb_overlap(ta, tb), args.repeats, sync)
    pairs = obb_overlap(ta, tb).cpu().numpy()  # [A, T, N]
    t_torch_any = median_time(lambda: obb_overlap(ta, tb).any(-1), args.repeats, sync)

    # ---------------------------------------------------------------- fcl
    a_np, g_np = anchors.numpy(), agents.numpy()
    t0 = time.perf_counter()
    managers, agent_geoms = [], []
    for t in range(N_STEPS):
        objs, geoms = zip(*(fcl_object(g_np[t, k]) for k in range(N_AGENTS)), strict=True)
        manager = fcl.DynamicAABBTreeCollisionManager()
        manager.registerObjects(list(objs))  # the manager keeps the objects alive
        manager.setup()
        managers.append(manager)
        agent_geoms.append(geoms)
    anchor_objs = [[fcl_object(a_np[i, t])[0] for t in range(N_STEPS)] for i in range(N_ANCHORS)]
    t_fcl_build = time.perf_counter() - t0

    def fcl_query() -> np.ndarray:
        hit = np.zeros((N_ANCHORS, N_STEPS), dtype=bool)
        for i in range(N_ANCHORS):
            for t in range(N_STEPS):
                data = fcl.CollisionData()
                managers[t].collide(anchor_objs[i][t], data, fcl.defaultCollisionCallback)
                hit[i, t] = data.result.is_collision
        return hit

    fcl_query()
    t_fcl = median_time(fcl_query, 7)
    fcl_any = fcl_query()

    # The cheapest way to give fcl new boxes (the next scene or edit): move the existing objects
    # (a Transform from each box row, setTransform) and refit each manager (update), instead of
    # building everything again.
    def fcl_update() -> None:
        for t in range(N_STEPS):
            for obj, b in zip(managers[t].getObjects(), g_np[t], strict=True):
                obj.setTransform(fcl_transform(b))
            managers[t].update()
        for i in range(N_ANCHORS):
            for t in range(N_STEPS):
                anchor_objs[i][t].setTransform(fcl_transform(a_np[i, t]))

    t_fcl_update = median_time(fcl_update, 7)
    assert (fcl_query() == fcl_any).all()

    # Per-pair fcl flags (untimed): contacts name the colliding geometries.
    geom_index = [{id(geom): k for k, geom in enumerate(geoms)} for geoms in agent_geoms]
    fcl_pairs = np.zeros_like(pairs)
    request = fcl.CollisionRequest(num_max_contacts=10_000, enable_contact=True)
    for i in range(N_ANCHORS):
        for t in range(N_STEPS):
            data = fcl.CollisionData(request=request)
            managers[t].collide(anchor_objs[i][t], data, fcl.defaultCollisionCallback)
            for c in data.result.contacts:
                for geom in (c.o1, c.o2):
                    k = geom_index[t].get(id(geom))
                    if k is not None:
                        fcl_pairs[i, t, k] = True

    # ---------------------------------------------------------------- report
    agree_pairs = int((pairs == fcl_pairs).sum())
    agree_any = int((pairs.any(-1) == fcl_any).sum())
    print(f"colliding pairs: torch {int(pairs.sum())}, fcl {int(fcl_pairs.sum())}")
    print(f"agreement per pair:        {agree_pairs} / {pairs.size}")
    print(f"agreement per anchor-step: {agree_any} / {fcl_any.size}")
    print(f"torch obb_overlap, {n_pairs} per-pair flags:      {t_torch * 1e3:9.3f} ms")
    print(f"torch obb_overlap + any(), per-anchor-step flags: {t_torch_any * 1e3:9.3f} ms")
    print(f"fcl manager.collide, per-anchor-step flags:       {t_fcl * 1e3:9.3f} ms")
    print(f"fcl build (managers + anchor objects, untimed above): {t_fcl_build * 1e3:9.3f} ms")
    print(
        f"fcl update (setTransform + manager.update, untimed above): {t_fcl_update * 1e3:9.3f} ms"
    )
    print(f"speed-up (fcl query / torch per-pair):          {t_fcl / t_torch:7.1f}x")
    print(
        f"speed-up (fcl update + query / torch per-pair): {(t_fcl_update + t_fcl) / t_torch:7.1f}x"
    )
    print(
        f"speed-up (fcl build + query / torch per-pair):  {(t_fcl_build + t_fcl) / t_torch:7.1f}x"
    )
    if agree_pairs != pairs.size or agree_any != fcl_any.size:
        raise SystemExit("torch and fcl disagree")
    if args.batch > 1:
        batched(args.batch, args.seed, dtype, device, sync)


def batched(batch: int, seed: int, dtype: torch.dtype, device: torch.device, sync) -> None:
    """The same workload for ``batch`` scenes at once (seeds seed .. seed + batch - 1), as the
    batched environment core runs it: one torch call vs fcl per scene (managers prebuilt)."""
    scenes = [road_scene(seed + k) for k in range(batch)]
    anchors = torch.stack([a for a, _ in scenes]).to(dtype).double()  # [S, A, T, 5]
    agents = torch.stack([g for _, g in scenes]).to(dtype).double()  # [S, T, N, 5]
    ta = anchors.to(device, dtype)[:, :, :, None]
    tb = agents.to(device, dtype)[:, None]
    for _ in range(3):
        obb_overlap(ta, tb)
    t_torch = median_time(lambda: obb_overlap(ta, tb), 20, sync)
    pairs = obb_overlap(ta, tb).cpu().numpy().any(-1)  # [S, A, T]
    managers, anchor_objs = [], []
    for k in range(batch):
        for t in range(N_STEPS):
            manager = fcl.DynamicAABBTreeCollisionManager()
            manager.registerObjects([fcl_object(b)[0] for b in agents[k, t].numpy()])
            manager.setup()
            managers.append(manager)
        anchor_objs.append([[fcl_object(b)[0] for b in a] for a in anchors[k].numpy()])

    def fcl_query() -> np.ndarray:
        hit = np.zeros((batch, N_ANCHORS, N_STEPS), dtype=bool)
        for k in range(batch):
            for i in range(N_ANCHORS):
                for t in range(N_STEPS):
                    data = fcl.CollisionData()
                    obj = anchor_objs[k][i][t]
                    managers[k * N_STEPS + t].collide(obj, data, fcl.defaultCollisionCallback)
                    hit[k, i, t] = data.result.is_collision
        return hit

    t_fcl = median_time(fcl_query, 3)
    agree = int((fcl_query() == pairs).sum())
    print(f"batched: {batch} scenes, {batch * N_ANCHORS * N_STEPS * N_AGENTS} pairs")
    print(f"  agreement per anchor-step: {agree} / {pairs.size}")
    print(f"  torch obb_overlap, per-pair flags:           {t_torch * 1e3:9.3f} ms")
    print(f"  fcl manager.collide, per-anchor-step flags:  {t_fcl * 1e3:9.3f} ms (prebuilt)")
    print(f"  speed-up (fcl query / torch per-pair): {t_fcl / t_torch:7.1f}x")
    if agree != pairs.size:
        raise SystemExit("torch and fcl disagree (batched)")


if __name__ == "__main__":
    main()
