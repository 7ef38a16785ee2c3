"""Report of the ``il`` planner on NGSIM ``heldout/`` (evaluation only: nothing here fits or tunes).

1. Open loop: ADE / FDE of the IL waypoints against the logged AV future (agent 0 of each
   window) and of constant velocity on the same targets (``training.imitation.evaluate``).
2. Closed loop on the unedited windows: collision rate (all and AV at fault), off-road rate and
   the share that left the recorded map, for the IL planner next to the IDM planner (and the
   log-following sanity check), same windows, same simulator, per traffic mode; 95 % Wilson
   intervals (``marl_edit.metrics.wilson_interval``).

Usage::

    python tools/eval_planner_il.py [--weights marl_edit/assets/planner_il.pt] [--threads 1]
        [--batch 128] [--max-windows 0] [--traffic replay replay-idm] [--planners il idm log ppo]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from marl_edit.jobs import pretrain_planner_il as J
from marl_edit.metrics import wilson_interval
from marl_edit.planners import IDMPlanner, LogFollowingPlanner, load
from marl_edit.planners import imitation as IL
from marl_edit.scenario import Scenario
from marl_edit.sim import TrafficMode, rollout
from marl_edit.training import imitation
from marl_edit.training.windows import ngsim_heldout


def closed_loop(sc: Scenario, make, traffic: TrafficMode, batch: int) -> dict:
    n = coll = fault = off = left = 0
    for lo in range(0, sc.batch_size, batch):
        part = sc.index(torch.arange(lo, min(lo + batch, sc.batch_size)))
        r = rollout(part, make(), traffic=traffic)
        if not torch.isfinite(r.ego).all():
            raise SystemExit("eval_planner_il: non-finite AV state in a rollout")
        n += part.batch_size
        coll += int(r.collided.sum())
        fault += int(r.collided_at_fault.sum())
        off += int(r.went_offroad.sum())
        left += int(r.left_map.sum())
    return {"n": n, "collision": coll, "at_fault": fault, "offroad": off, "left_map": left}


def cell(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:5.1f} % [{100 * lo:4.1f}, {100 * hi:4.1f}] ({k:>3})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=IL.SHIPPED_WEIGHTS)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--max-windows", type=int, default=0, help="first N heldout windows (0 = all)")
    ap.add_argument("--traffic", nargs="+", default=["replay", "replay-idm"])
    ap.add_argument("--planners", nargs="+", default=["il", "idm", "log"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    model = IL.load_weights(args.weights)
    meta = IL.load_meta(args.weights)
    held = ngsim_heldout(lambda s: None)
    if held is None:
        raise SystemExit("eval_planner_il: no NGSIM heldout data (set MARL_EDIT_DATA)")
    sc, desc = held
    if args.max_windows:
        sc = sc.index(torch.arange(min(args.max_windows, sc.batch_size)))
        desc += f"; first {sc.batch_size}"
    print(f"weights: {args.weights} (trained on {meta.get('trained_on', '?')}, "
          f"{meta.get('epochs', '?')} epochs, seed {meta.get('seed', '?')})")  # fmt: skip
    print(f"data: {desc}")
    cfg = J.Config(planner=model.cfg, eval_batch_size=args.batch)
    t1 = time.perf_counter()
    m = imitation.evaluate(model, sc, cfg)
    print(f"\nopen loop, AV future over {m['horizon_s']} s, {m['targets']} targets "
          f"({time.perf_counter() - t1:.1f} s):")  # fmt: skip
    print(f"  {'':<18} {'ADE [m]':>8} {'FDE [m]':>8}")
    print(f"  {'IL planner':<18} {m['ADE']:>8.3f} {m['FDE']:>8.3f}")
    print(f"  {'const. velocity':<18} {m['cv_ADE']:>8.3f} {m['cv_FDE']:>8.3f}")
    makers = {
        "il": lambda: IL.ILPlanner(model),
        "idm": IDMPlanner,
        "log": LogFollowingPlanner,
        "ppo": lambda: load("ppo"),
    }
    print(
        "\nclosed loop on the unedited windows (to the window's end), rate [95 % Wilson] (count):"
    )
    head = f"  {'traffic':<11} {'planner':<7} {'n':>4} {'collision':>27} {'at fault':>27} "
    print(head + f"{'off road':>27} {'left map':>27} {'time':>6}")
    for traffic in args.traffic:
        mode = TrafficMode(traffic)
        for name in args.planners:
            t1 = time.perf_counter()
            r = closed_loop(sc, makers[name], mode, args.batch)
            n = r["n"]
            cells = " ".join(f"{cell(r[k], n):>27}" for k in ("collision", "at_fault", "offroad", "left_map"))  # fmt: skip
            print(f"  {traffic:<11} {name:<7} {n:>4} {cells} {time.perf_counter() - t1:5.0f}s")
    print(f"\n(wall time {time.perf_counter() - t0:.0f} s, {args.threads} thread(s))")


if __name__ == "__main__":
    main()
