"""The stress test's claims, measured: for each frozen planner (idm, ppo, il) and scenario set
(held-out highway-env highway scenes; NGSIM ``heldout/`` windows), ``marl-edit stress`` with the
shipped editor and with a uniform-random editor at the same rollout budget (same base scenarios,
same number of episodes: one planner rollout each), against the unedited base rate.

    python tools/stress_study.py [--episodes 128] [--pool-size 128] [--seed 0]
                                 [--planners idm ppo il] [--sets highway ngsim] [--workers 1]

Per cell it prints the at-fault collision rates with 95 % Wilson intervals (base, shipped editor,
random editor), the ratio to the base rate, the solvable share of the editor's collisions (some
anchor still safe) with its interval, the rollouts each used, and whether each claim holds:

- stressed at-fault rate >= 3 x the base rate;
- above the random editor's at the same budget;
- >= 90 % of the collisions solvable.

Every cell's full stress report lands in ``OUT/<planner>_<set>_<editor>/`` (default OUT
``tools/out/stress_study``, not committed); a cell whose report exists is read back, not rerun
(the study resumes). ``OUT/study.md`` and ``OUT/study.json`` hold the table. NGSIM ``heldout/`` is
evaluation data: nothing here fits or tunes on it (the editor was trained on highway-env scenes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from marl_edit.jobs import stress
from marl_edit.metrics import wilson_interval
from marl_edit.record.policy import RecordMode
from marl_edit.sources.commonroad import default_data_dir

HIGHWAY_POOL_SEED = 1000
"""Held-out highway-env scenes (the shipped editor trained on pool seed 0)."""


def sets(names: list[str]) -> dict[str, dict]:
    out = {}
    if "highway" in names:
        out["highway"] = {"scenarios": "highway", "pool_seed": HIGHWAY_POOL_SEED}
    if "ngsim" in names:
        root = default_data_dir()
        held = root / "heldout" if root is not None else None
        if held is None or not held.is_dir():
            print(f"stress_study: NGSIM heldout/ absent ({held}): that set is skipped")
        else:
            files = ",".join(str(p) for p in sorted(held.glob("*.xml")))
            out["ngsim"] = {"scenarios": f"commonroad:{files}", "pool_seed": 0}
    return out


def cell(out: Path, planner: str, set_name: str, spec: dict, editor: str, args) -> dict:
    folder = out / f"{planner}_{set_name}_{editor}"
    if (folder / "report.json").is_file():
        s = json.loads((folder / "report.json").read_text())
        if not s["interrupted"]:
            return s
        raise SystemExit(f"stress_study: {folder} holds an interrupted run; delete it to rerun")
    cfg = stress.Config(
        planner=planner,
        scenarios=spec["scenarios"],
        pool_size=args.pool_size,
        pool_seed=spec["pool_seed"],
        episodes=args.episodes,
        seed=args.seed,
        out=str(folder),
        checkpoint="default" if editor == "editor" else "random",
        workers=args.workers,
        quiet=True,
        recording=stress.RecordConfig(mode=RecordMode.OFF),
    )
    t = time.perf_counter()
    s = stress.run(cfg)
    print(f"  {folder.name}: {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return s


def fmt(rate, ci) -> str:
    return "n/a" if rate is None else f"{rate:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


def row(planner: str, set_name: str, ed: dict, rnd: dict) -> dict:
    base, st, rs = ed["base"], ed["stressed"], rnd["stressed"]
    fails = [e for e in ed["episode_rows"] if e["collided"] and not e["invalid"]]
    k_solv = sum(e["n_safe_after"] > 0 for e in fails)
    solv_ci = wilson_interval(k_solv, len(fails)) if fails else None
    b, s, r = base["at_fault_rate"], st["at_fault_rate"], rs["at_fault_rate"]
    ratio = None if not b else (s / b if s is not None else None)
    return {
        "planner": planner,
        "set": set_name,
        "base": {k: base[k] for k in ("valid", "at_fault", "at_fault_rate", "at_fault_ci95")},
        "editor": {k: st[k] for k in ("valid", "at_fault", "at_fault_rate", "at_fault_ci95")},
        "random": {k: rs[k] for k in ("valid", "at_fault", "at_fault_rate", "at_fault_ci95")},
        "ratio_to_base": ratio,
        "solvable": {
            "collisions": len(fails),
            "solvable": k_solv,
            "share": k_solv / len(fails) if fails else None,
            "ci95": list(solv_ci) if solv_ci else None,
        },
        "rollouts": {
            "editor": ed["planner_rollouts"]["total"],
            "random": rnd["planner_rollouts"]["total"],
        },
        "invalid_episodes": {"editor": ed["invalid_episodes"], "random": rnd["invalid_episodes"]},
        "claims": {
            "3x_base": s is not None and b is not None and s >= 3 * b and s > 0,
            "above_random": s is not None and r is not None and s > r,
            "90pct_solvable": bool(fails) and k_solv / len(fails) >= 0.9,
        },
        "seconds": {"editor": ed["seconds"]["total"], "random": rnd["seconds"]["total"]},
    }


def table(rows: list[dict], args) -> str:
    lines = [
        f"# Stress study: {args.episodes} episodes per cell, pools of {args.pool_size}, seed {args.seed}",
        "",
        "At-fault collision rates [95 % Wilson]; random = uniform-random editor, same episodes.",
        "",
        "| planner | set | base | editor | random | x base | solvable | rollouts ed / rnd | "
        "3x base | > random | >= 90 % solvable |",
        "|---|---|---|---|---|---:|---|---|---|---|---|",
    ]
    for r in rows:
        sv = r["solvable"]
        solv = (
            "n/a"
            if sv["share"] is None
            else f"{sv['share']:.3f} [{sv['ci95'][0]:.3f}, {sv['ci95'][1]:.3f}]"
        )
        ratio = "inf" if r["ratio_to_base"] is None else f"{r['ratio_to_base']:.1f}"
        c = r["claims"]
        lines.append(
            f"| {r['planner']} | {r['set']} | {fmt(r['base']['at_fault_rate'], r['base']['at_fault_ci95'])} | "
            f"{fmt(r['editor']['at_fault_rate'], r['editor']['at_fault_ci95'])} | "
            f"{fmt(r['random']['at_fault_rate'], r['random']['at_fault_ci95'])} | {ratio} | {solv} | "
            f"{r['rollouts']['editor']} / {r['rollouts']['random']} | "
            + " | ".join(
                "yes" if c[k] else "NO" for k in ("3x_base", "above_random", "90pct_solvable")
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--pool-size", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planners", nargs="+", default=["idm", "ppo", "il"])
    ap.add_argument("--sets", nargs="+", default=["highway", "ngsim"], choices=["highway", "ngsim"])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "out" / "stress_study"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    for set_name, spec in sets(args.sets).items():
        for planner in args.planners:
            print(f"{planner} on {set_name}", file=sys.stderr)
            ed = cell(out, planner, set_name, spec, "editor", args)
            rnd = cell(out, planner, set_name, spec, "random", args)
            rows.append(row(planner, set_name, ed, rnd))
    text = table(rows, args)
    text += f"\nWall time {time.perf_counter() - t0:.0f} s (cells read back count 0).\n"
    (out / "study.md").write_text(text)
    (out / "study.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(text)


if __name__ == "__main__":
    main()
