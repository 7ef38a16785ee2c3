"""Benchmark: the wall time of ``marl-edit --help`` and ``marl-edit stress --help``.

Runs each command as a fresh subprocess (``python -m marl_edit.cli ...``, the interpreter this
script runs under) ``--repeat`` times after one warm-up run (so the file cache is warm), and
prints the median wall time [s] of each, with its ratio to ``python -c pass`` measured the same
way in the same process (the interpreter's own start-up: the baseline). Target: each help under
2 s on the 2-core dev machine.

    python tools/bench_cli_help.py [--repeat 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

COMMANDS: dict[str, list[str]] = {
    "python -c pass": ["-c", "pass"],
    "marl-edit --help": ["-m", "marl_edit.cli", "--help"],
    "marl-edit stress --help": ["-m", "marl_edit.cli", "stress", "--help"],
}
"""Label -> arguments of ``sys.executable``; the first entry is the baseline."""


def wall(args: list[str]) -> float:
    """Wall time [s] of one ``sys.executable *args`` run; exits naming the command and its last
    stderr line if it fails."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [""])[-1]
        sys.exit(f"python {' '.join(args)} exited {r.returncode}: {last}")
    return dt


def medians(repeat: int) -> dict[str, float]:
    """Label -> median wall time [s] over ``repeat`` runs, each command warmed up once first.

    The commands take turns run by run, so a drift of the machine's speed hits them all."""
    for args in COMMANDS.values():
        wall(args)
    times: dict[str, list[float]] = {k: [] for k in COMMANDS}
    for _ in range(repeat):
        for k, args in COMMANDS.items():
            times[k].append(wall(args))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per command")
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    args = ap.parse_args()
    med = medians(args.repeat)
    base = med[next(iter(COMMANDS))]
    if args.json:
        print(json.dumps({k: {"median_s": v, "ratio": v / base} for k, v in med.items()}))
        return
    print(f"median of {args.repeat} runs after one warm-up ({sys.executable})")
    for k, v in med.items():
        print(f"  {k:<26}{v:7.3f} s  {v / base:6.1f}x baseline")


if __name__ == "__main__":
    main()
