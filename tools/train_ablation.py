"""Train the ablation editors M0-M3 (``configs/editor_m0.yaml`` .. ``editor_m3.yaml``) with the
shipped editor's two-stage recipe, for ``marl-edit eval``'s ablation table.

    python tools/train_ablation.py [--out tools/out/ablation] [--variants M0 M1 M2 M3] [--jobs 1]

The ladder (``configs/ablation_m*.yaml`` describe it; the paper's ablation): M0 PerturbAgent
only, no risk model in the reward; M1 + AddAgent; M2 + Reconfigure; M3 + the anchor risk model.
The full method (the shipped editor, ``eval``'s ``editor``) is M3 + Undrivable.

Each rung trains as the shipped editor does (``configs/editor_highway_explore.yaml`` then
``configs/editor_highway.yaml``): stage 1, 80 iterations without the solvability rules
(``env.keep_solvable=false``, ``edits.perturb.check_road=false``, ``edits.undrivable.av_brake=0``,
``reward.col_if_solvable=false``); stage 2, 60 iterations from stage 1 under the default rules.
Written to ``OUT/<rung>_stage1`` and ``OUT/<rung>``; a stage whose ``editor.pt`` holds all
its iterations is skipped, one a killed run left part way is resumed from it. ``--jobs 2`` trains two rungs at once (one thread each). The
editors are then ``OUT/<rung>/editor.pt`` (``configs/eval_paper.yaml``'s ``ablation``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("M0", "M1", "M2", "M3")
EXPLORE = [  # stage 1: the rules off, as configs/editor_highway_explore.yaml
    "iterations=80",
    "env.keep_solvable=false",
    "env.edits.perturb.check_road=false",
    "env.edits.undrivable.av_brake=0.0",
    "env.reward.col_if_solvable=false",
    "threads=1",
]


def _iterations(overrides: list[str]) -> int:
    return int(next(o for o in overrides if o.startswith("iterations=")).partition("=")[2])


def stage(config: str, out: Path, overrides: list[str], log: Path) -> None:
    """One ``marl-edit train`` stage into ``out``: skipped if its ``editor.pt`` has every
    iteration, resumed from it if a killed run left one part way (train saves it every
    ``save_interval`` iterations)."""
    from marl_edit.models import editor_weights

    want = _iterations(overrides)
    ck = out / "editor.pt"
    if ck.is_file():
        done = editor_weights.load(ck)["iteration"] + 1
        if done >= want:
            print(f"  {out.name}: done already")
            return
        rest = [o for o in overrides if not o.startswith(("iterations=", "init="))]
        overrides = [*rest, f"iterations={want - done}", f"resume={ck}"]
        print(f"  {out.name}: resuming after iteration {done}")
    cmd = [sys.executable, "-m", "marl_edit.cli", "train", "--config", str(ROOT / config)]
    cmd += [f"output={out}", "progress=false", *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with log.open("w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    if rc != 0:
        raise SystemExit(f"train_ablation: {out.name} failed (exit {rc}); see {log}")
    print(f"  {out.name}: {(out / 'editor.pt')}")


def variant(name: str, out: Path) -> Path:
    config = f"configs/editor_{name.lower()}.yaml"
    s1 = out / f"{name}_stage1"
    stage(config, s1, EXPLORE, out / f"{name}_stage1.log")
    s2 = out / name
    stage(
        config, s2, ["iterations=60", "threads=1", f"init={s1 / 'editor.pt'}"], out / f"{name}.log"
    )
    return s2 / "editor.pt"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "tools" / "out" / "ablation"))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        done = list(pool.map(lambda v: variant(v, out), args.variants))
    print("ablation editors (configs/eval_paper.yaml ablation):")
    for v, path in zip(args.variants, done, strict=True):
        print(f"  {v}={path}")


if __name__ == "__main__":
    main()
