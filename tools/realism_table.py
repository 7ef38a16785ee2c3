"""Realism table: speed / accel / jerk JSD between traffic sources, on edges fitted on train/.

Rows: (a) US-101 train vs US-101 heldout, (b) US-101 train vs Lankershim train, (c) highway-env
IDM/MOBIL traffic vs US-101 heldout, plus (d) Lankershim train vs Lankershim heldout. Kinematics
come from positions with the project's one smoothing step (Savitzky-Golay, see
``marl_edit.geometry.motion``), for every vehicle of every recording. Histogram edges are those
stored with the train dataset build (fitted on train/ windows only).

    python tools/realism_table.py [--data PATH] [--highway-n 64] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from marl_edit.geometry.motion import QUANTITIES
from marl_edit.metrics.histogram import js_divergence, motion_histograms
from marl_edit.scenario import AgentType
from marl_edit.sources import commonroad, dataset
from marl_edit.sources.highway import default_cache_dir, generate


def tracks(files: list[Path]) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(xy [N, T, 2], valid [N, T]) of the vehicles of each recording, float64."""
    out = []
    for f in files:
        sc = commonroad.load(f, ego="longest", dtype=torch.float64)
        keep = sc.agent_type[0] <= int(AgentType.MOTORCYCLE)
        out.append((sc.agent_xy[0, keep], sc.agent_valid[0, keep]))
    return out


def pooled_hist(groups, dt, edges) -> dict[str, torch.Tensor]:
    """Counts-weighted pooling: histogram of all samples of all recordings together."""
    from marl_edit.geometry.motion import smoothed_motion
    from marl_edit.metrics.histogram import histogram_counts

    total = {q: torch.zeros(len(edges[q]) - 1, dtype=torch.float64) for q in QUANTITIES}
    for xy, valid in groups:
        kin = smoothed_motion(xy, valid, dt)
        for q in QUANTITIES:
            v, m = kin.get(q)
            if m.any():
                total[q] += histogram_counts(v, m, edges[q]).double()
    return {q: c / c.sum() for q, c in total.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="commonroad-ngsim folder")
    ap.add_argument("--highway-n", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--dataset", type=Path, default=default_cache_dir() / "datasets" / "ngsim-train"
    )
    args = ap.parse_args()
    root = args.data or commonroad.default_data_dir()
    if root is None:
        raise SystemExit("NGSIM data not found; pass --data or set MARL_EDIT_DATA")
    train = dataset.build([root / "train"], args.dataset, split=dataset.Split.TRAIN)[0]
    edges = train.edges()
    dt = 0.1
    groups = {
        "US-101 train": sorted((root / "train").glob("USA_US101-*.xml")),
        "US-101 heldout": sorted((root / "heldout").glob("USA_US101-*.xml")),
        "Lankershim train": sorted((root / "train").glob("USA_Lanker-*.xml")),
        "Lankershim heldout": sorted((root / "heldout").glob("USA_Lanker-*.xml")),
    }
    hists = {name: pooled_hist(tracks(files), dt, edges) for name, files in groups.items()}
    sc = generate(
        "highway",
        args.highway_n,
        args.seed,
        dtype=torch.float64,
        cache_dir=default_cache_dir() / "scenarios",
        workers=2,
    )
    hists["highway-env IDM"] = motion_histograms(sc.agent_xy, sc.agent_valid, dt, edges)
    rows = [
        ("(a)", "US-101 train", "US-101 heldout"),
        ("(b)", "US-101 train", "Lankershim train"),
        ("(c)", "highway-env IDM", "US-101 heldout"),
        ("(d)", "Lankershim train", "Lankershim heldout"),
        ("(e)", "highway-env IDM", "Lankershim heldout"),
    ]
    print(
        f"edges: {edges.fitted_on}; highway-env: {args.highway_n} highway scenarios, seed {args.seed}"
    )
    print(f"{'':4}{'P':<20}{'Q':<20}{'speed':>8}{'accel':>8}{'jerk':>8}")
    for tag, a, b in rows:
        jsd = {q: float(js_divergence(hists[a][q], hists[b][q])) for q in QUANTITIES}
        print(f"{tag:4}{a:<20}{b:<20}{jsd['speed']:8.4f}{jsd['accel']:8.4f}{jsd['jerk']:8.4f}")

    # Rule-violation rates, same definitions for every source: the share of vehicles breaking
    # a rule at least once, and the share of checked vehicle-steps that break it.
    from marl_edit.metrics.rule_violations import RULES, rule_violation_rate

    print()
    print("rule violations: vehicles ever / steps (%)")
    print(f"{'':<22}" + "".join(f"{r:>20}" for r in RULES))
    sets = {
        name: [commonroad.load(f, ego="longest") for f in files]
        for name, files in groups.items()
        if "heldout" in name
    }
    sets["highway-env IDM"] = [sc.index(i) for i in range(sc.batch_size)]
    for name, scenes in sets.items():
        tot = None
        for scene in scenes:
            r = rule_violation_rate(scene, t_first=0)
            tot = r if tot is None else {k: tot[k] + r[k] for k in r}
        cells = "".join(
            f"{100 * tot[k].agent_rate:10.1f} /{100 * tot[k].step_rate:7.2f}" for k in RULES
        )
        print(f"{name:<22}{cells}")


if __name__ == "__main__":
    main()
