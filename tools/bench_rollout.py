"""Benchmark: batched closed-loop rollout vs highway-env stepping the same vehicles.

Ours: 256 scenarios x 50 steps x 30 agents, the AV driven by the batched IDM/MOBIL planner,
(a) the other agents replaying their logs, (b) all agents reactive IDM/MOBIL drivers, (c) all
agents following their logs with IDM braking (replay-idm).
Baseline: highway-env's own ``Road.act(); Road.step(0.1)`` with 30 IDM/MOBIL vehicles (the same
work per vehicle as (b)), measured in the same process. Printed per scenario-step.

    python tools/bench_rollout.py [--batch 256] [--repeats 3] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from marl_edit.planners import IDMPlanner
from marl_edit.sim.rollout import rollout
from marl_edit.sources.highway import TrafficConfig, generate


def time_highway_env(n_vehicles: int, steps: int, scenes: int, seed: int) -> float:
    """Seconds per scenario-step of highway-env stepping n_vehicles IDM vehicles."""
    from highway_env.envs.highway_env import HighwayEnv

    per = []
    for i in range(scenes):
        env = HighwayEnv(
            config={
                "simulation_frequency": 10,
                "policy_frequency": 10,
                "vehicles_count": n_vehicles - 1,
                "lanes_count": 4,
            }
        )
        env.reset(seed=seed + i)
        road = env.road
        t0 = time.perf_counter()
        for _ in range(steps):
            road.act()
            road.step(0.1)
        per.append((time.perf_counter() - t0) / steps)
        env.close()
    return statistics.median(per)


def time_ours(batch: int, repeats: int, traffic: str, seed: int) -> float:
    cfg = TrafficConfig(n_agents=30, future_steps=50)
    base = generate("highway", 8, seed, config=cfg)
    sc = base.index([i % 8 for i in range(batch)])
    rollout(sc, IDMPlanner(), 50, traffic=traffic)  # warm-up
    per = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout(sc, IDMPlanner(), 50, traffic=traffic)
        per.append((time.perf_counter() - t0) / (batch * 50))
    return statistics.median(per)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, "
        "50 steps, 30 agents"
    )
    he = time_highway_env(30, 50, scenes=5, seed=args.seed)
    print(f"highway-env, 30 IDM vehicles      : {he * 1e6:9.1f} us per scenario-step")
    labels = {
        "replay": "AV IDM + log replay ",
        "idm": "reactive IDM traffic",
        "replay-idm": "replay-IDM traffic  ",
    }
    for traffic, label in labels.items():
        ours = time_ours(args.batch, args.repeats, traffic, args.seed)
        print(
            f"marl-edit, {label}   : {ours * 1e6:9.1f} us per scenario-step   "
            f"ratio {he / ours:7.1f}x"
        )


if __name__ == "__main__":
    main()
