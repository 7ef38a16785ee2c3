"""Benchmark: the cost of recording every episode in the AEC env (B = 1), and the file size.

Plays the same seeded episodes twice in one process, on the highway pool with the random
editor of ``marl-edit play`` and the IDM planner: once with recording off, once with
``RecordingPolicy(EVERY)`` into a temporary folder (alternating per episode, so drifts of the
machine's speed hit both). Prints the mean episode time of each, the recording's overhead as a
share of the unrecorded episode time (target <= 25 %), and the mean / max file size (target
under 300 kB for a typical highway episode).

    python tools/bench_record.py [--episodes 20] [--seed 0] [--threads 1] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import tempfile
import time

import torch

from marl_edit.edits.action import NUM_PARAMS
from marl_edit.env import EnvConfig, PlannerPolicy, aec_env, load_pool
from marl_edit.env.aec import PLANNER
from marl_edit.planners import IDMPlanner
from marl_edit.record import RecordingPolicy, RecordMode
from marl_edit.search.aec import RandomEditor, RandomEditorConfig


def episode(env, editor, seed: int) -> float:
    """Play one episode from ``reset(seed)``; returns its wall time [s] (recording included)."""
    t0 = time.perf_counter()
    env.reset(seed=seed)
    policy = PlannerPolicy(IDMPlanner(), env)
    while env.phase != "done":
        if env.agent_selection == PLANNER:
            env.step(policy(None))
        else:
            env.step(editor(env.infos["editor"]["action_mask"]))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", action="store_true", help="cProfile of the recorded episodes")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = EnvConfig(pool="highway", pool_size=16)
    pool = load_pool(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        envs = {
            "off": aec_env(cfg, IDMPlanner(), pool=pool),
            "every": aec_env(
                cfg,
                IDMPlanner(),
                pool=pool,
                record=RecordingPolicy(RecordMode.EVERY),
                record_dir=tmp,
            ),
        }
        times: dict[str, list[float]] = {k: [] for k in envs}
        prof = cProfile.Profile() if args.profile else None
        for k in envs:  # warm-up: model loads, first-call costs
            episode(envs[k], RandomEditor(RandomEditorConfig(), 32, NUM_PARAMS, 99), 99)
        for i in range(args.episodes):
            for k, env in envs.items():
                editor = RandomEditor(
                    RandomEditorConfig(), env.num_slots, NUM_PARAMS, args.seed + i
                )
                if prof is not None and k == "every":
                    prof.enable()
                times[k].append(episode(env, editor, args.seed + i))
                if prof is not None and k == "every":
                    prof.disable()
        sizes = [p.stat().st_size for p in envs["every"].recorder.written[1:]]
    off, on = statistics.mean(times["off"]), statistics.mean(times["every"])
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.episodes} highway "
        f"episodes (random editor, IDM planner), AEC env B = 1"
    )
    print(f"episode, recording off  : {off * 1000:8.1f} ms")
    print(f"episode, recording every: {on * 1000:8.1f} ms")
    print(
        f"recording overhead      : {(on - off) / off * 100:8.1f} % of the episode (target <= 25 %)"
    )
    print(
        f"file size               : mean {statistics.mean(sizes) / 1e3:.0f} kB, "
        f"max {max(sizes) / 1e3:.0f} kB over {len(sizes)} files (target < 300 kB)"
    )
    if prof is not None:
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


if __name__ == "__main__":
    main()
