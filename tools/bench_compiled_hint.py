"""Benchmark: compiled rollouts with the stepper's MOBIL hint against the always-deciding graph.

The compiled stepper (:func:`marl_edit.sim.compiled.stepper`) counts an aligned batch's step on
the host and sets ``SimState.decides``, so that the 9 of 10 steps on which no scenario takes a
MOBIL decision run a graph without that work. This tool drives the same scenes (the highway
pool of ``tools/bench_sim_step.py``) with the IDM planner, 50 steps, compiled, once with the
hint and once without it (the stepper given no aligned step: the decision runs masked on every
step), interleaved repeats under one thread, and prints the median seconds and the ratio, and
whether the two drives are bit for bit the same (they may differ by float32 rounding: the two
graphs fuse differently). The first calls compile (minutes on a cold inductor cache).

    python tools/bench_compiled_hint.py [--traffic idm] [--batch 64,256] [--repeats 5]
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_sim_step import scenes  # noqa: E402

from marl_edit.planners.idm import IDMPlanner  # noqa: E402
from marl_edit.sim import compiled  # noqa: E402

rollout_module = importlib.import_module("marl_edit.sim.rollout")


def drive(sc, traffic: str, hint: bool) -> tuple[float, object]:
    real = compiled.stepper

    def unhinted(planner, compile, device="cpu", common_step=None):
        return real(planner, compile, device, None)

    rollout_module.compiled.stepper = real if hint else unhinted
    try:
        t = time.perf_counter()
        out = rollout_module.rollout(sc, IDMPlanner(), 50, traffic=traffic, compile=True)
        return time.perf_counter() - t, out
    finally:
        rollout_module.compiled.stepper = real


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--traffic", default="idm", choices=("replay", "replay-idm", "idm"))
    ap.add_argument("--batch", default="64,256")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for batch in (int(b) for b in args.batch.split(",")):
        sc = scenes(batch, batch)
        t0 = time.perf_counter()
        _, a = drive(sc, args.traffic, True)
        _, b = drive(sc, args.traffic, False)
        print(f"B = {batch}: first calls {time.perf_counter() - t0:.1f} s, {compiled.STATS}")
        same = all(
            torch.equal(getattr(a, f), getattr(b, f))
            for f in ("agent_state", "collision", "first_collision", "collided_with")
        )
        flags = all(
            torch.equal(getattr(a, f), getattr(b, f))
            for f in ("collision", "offroad", "first_collision", "collided_with", "contact")
        )
        diff = (a.agent_state - b.agent_state).abs().max().item()
        hinted, plain = [], []
        for _ in range(args.repeats):
            plain.append(drive(sc, args.traffic, False)[0])
            hinted.append(drive(sc, args.traffic, True)[0])
        h, p = statistics.median(hinted), statistics.median(plain)
        print(
            f"B = {batch} {args.traffic}: hint {h:.4f} s   no hint {p:.4f} s   "
            f"hint/no-hint speed {p / h:.2f}x   flags same {flags}   bit for bit {same}   "
            f"max |d| {diff:.2e} m"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
