"""Training curves of ``marl-edit pretrain planner-ppo`` as a PNG (not committed).

    python tools/plot_planner_ppo.py [SUMMARY.json] [--out tools/out/planner_ppo_curves.png]

Reads the run's ``summary.json`` (default ``$MARL_EDIT_CACHE/train/planner-ppo/summary.json``)
and plots, per iteration: the collision rate of the drives that ended in it (stochastic policy,
with a 10-iteration moving mean), the mean AV speed [m/s] and the mean reward per decision.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def moving(xs, k=10):
    out = []
    for i in range(len(xs)):
        w = [x for x in xs[max(0, i - k + 1) : i + 1] if x is not None]
        out.append(sum(w) / len(w) if w else float("nan"))
    return out


def main(argv=None) -> int:
    from marl_edit.sources.highway import default_cache_dir

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "summary",
        nargs="?",
        default=str(default_cache_dir() / "train" / "planner-ppo" / "summary.json"),
    )
    p.add_argument("--out", default=str(Path(__file__).parent / "out" / "planner_ppo_curves.png"))
    a = p.parse_args(argv)
    path = Path(a.summary)
    if not path.is_file():
        print(f"plot_planner_ppo: no such summary {path}", file=sys.stderr)
        return 2
    h = json.loads(path.read_text())["history"]
    it = [r["iteration"] for r in h]
    col = [r["collision"] for r in h]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(
        it, [float("nan") if c is None else c for c in col], ".", alpha=0.4, label="per iteration"
    )
    ax[0].plot(it, moving(col), "-", label="10-iteration mean")
    ax[0].set(title="collision rate of ended drives", xlabel="iteration", ylim=(0, 1))
    ax[0].legend()
    ax[1].plot(it, [r["speed"] for r in h])
    ax[1].axhline(22.0, ls="--", c="grey")
    ax[1].set(title="mean AV speed [m/s]", xlabel="iteration")
    ax[2].plot(it, [r["reward"] for r in h])
    ax[2].set(title="mean reward per decision", xlabel="iteration")
    fig.tight_layout()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
