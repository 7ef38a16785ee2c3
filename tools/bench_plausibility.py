"""Benchmark: plausibility scoring of 256 agents in one batched call (target < 20 ms).

Scores agent 0 of 256 NGSIM train windows (highway-env traffic when no NGSIM data exists) with
the shipped CVAE and AR models, and prints the median time per call after warm-up, next to a
baseline run in the same process: the same 256 agents scored one by one in a Python loop.
Also times ``sample`` (the AR model samples step by step).

    python tools/bench_plausibility.py [--n 256] [--repeats 20] [--threads N]

``--threads`` defaults to torch's own choice (all cores). On a busy 2-core machine a second
thread can stall badly; pass ``--threads 1`` there.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from marl_edit.plausibility import load_default


def timed(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def windows(n: int):
    from marl_edit.sources import commonroad, dataset
    from marl_edit.sources.highway import default_cache_dir, generate

    root = commonroad.default_data_dir()
    if root is not None:
        path = default_cache_dir() / "datasets" / "ngsim-train"
        ds, _ = dataset.build([root / "train"], path, split=dataset.Split.TRAIN)
        return ds.windows.index(list(range(n))), "NGSIM train windows"
    sc = generate("highway", n, 0, cache_dir=default_cache_dir() / "scenarios", workers=2)
    return sc, "highway-env scenarios (no NGSIM data)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sc, what = windows(args.n)
    singles = [sc.index([i]) for i in range(sc.batch_size)]
    print(f"{sc.batch_size} agents ({what}), torch threads = {torch.get_num_threads()}")
    print(
        f"{'model':<6} {'batched score':>14} {'per-agent loop':>15} {'speed-up':>9} {'sample':>10}"
    )
    for kind in ("cvae", "ar"):
        model = load_default(kind)
        with torch.no_grad():
            t_batch = timed(lambda m=model: m.score(sc, 0), args.repeats)
            t_loop = timed(
                lambda m=model: [m.score(s, 0) for s in singles], max(3, args.repeats // 5), 1
            )
            g = torch.Generator().manual_seed(0)
            t_sample = timed(
                lambda m=model, g=g: m.sample(sc, 0, generator=g), max(3, args.repeats // 2)
            )
        print(
            f"{kind:<6} {t_batch * 1e3:>11.1f} ms {t_loop * 1e3:>12.1f} ms {t_loop / t_batch:>8.0f}x"
            f" {t_sample * 1e3:>7.1f} ms"
        )


if __name__ == "__main__":
    main()
