"""The trained editor against a random and a Perturb-only editor, with learning curves.

Reads a ``marl-edit train`` output folder (``summary.json``: the per-iteration history, and
``editor.pt``), draws the learning curves (risk reward, collision rate, n_safe, plausibility
reward per iteration) to ``<train>/curves.png``, then evaluates three editors on the same seeded
episodes of two held-out sets:

- highway-env highway scenarios of another pool seed than training's (``--pool-seed``);
- NGSIM ``heldout/`` windows (AV-centric, replay-idm traffic; skipped if the data is absent).

Editors: the trained one (sampling its policy), uniform random over the valid actions, and
Perturb-only (the paper's M0 operation set, random parameters). Rewards are reported at unit
weights (w_plaus = w_risk = w_col = 1) whatever the training used, so the terms read as: the
plausibility reward summed over an episode's edits (each in [0, 1]), the risk reward, and the
at-fault collision rate. Prints a markdown table and writes ``<train>/study.json``.

    python tools/editor_study.py --train /path/to/train/output [--episodes 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from marl_edit.edits.action import NUM_PARAMS
from marl_edit.env import EditorVecEnv, EnvConfig, RewardConfig
from marl_edit.evaluation.editors import editor_statistics
from marl_edit.models import editor_weights
from marl_edit.planners import IDMPlanner
from marl_edit.search.editors import actor_editor, perturb_only_editor, random_editor

NGSIM_HELDOUT = Path("/work/shared/data/commonroad-ngsim/heldout")


def curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [h["iteration"] for h in history]
    panels = (
        ("term_risk", "risk reward (per episode)"),
        ("collision", "collision rate (final drive)"),
        ("n_safe", "n_safe (final scene)"),
        ("term_plausibility", "plausibility reward (per episode, weighted)"),
    )
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, (key, title) in zip(axes, panels, strict=True):
        ax.plot(it, [h.get(key) for h in history], lw=1.5)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("PPO iteration")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate_set(name: str, env_cfg: EnvConfig, ckpt: Path, episodes: int, seed: int) -> dict:
    env = EditorVecEnv(env_cfg, IDMPlanner())
    actor, _ = editor_weights.load_actor(ckpt, env.get_observations())
    editors = {
        "trained": actor_editor(actor),
        "random": random_editor(NUM_PARAMS),
        "perturb-only (M0)": perturb_only_editor(NUM_PARAMS),
    }
    out = {}
    for label, editor in editors.items():
        t0 = time.perf_counter()
        r = editor_statistics(env, editor, episodes, seed)
        r["seconds"] = round(time.perf_counter() - t0, 1)
        out[label] = r
        print(f"  {name} / {label}: {r['seconds']} s", flush=True)
    return out


def table(results: dict) -> str:
    head = (
        "| set | editor | collision (95% CI) | at fault (95% CI) | n_safe before -> after | "
        "solvable | plausibility | risk | acceptance |"
    )
    lines = [head, "|" + "---|" * 9]
    for set_name, editors in results.items():
        for label, r in editors.items():
            lo, hi = r["collision_ci95"]
            flo, fhi = r["at_fault_ci95"]
            lines.append(
                f"| {set_name} | {label} | {r['collision_rate']:.3f} ({lo:.3f}-{hi:.3f}) | "
                f"{r['at_fault_rate']:.3f} ({flo:.3f}-{fhi:.3f}) | "
                f"{r['mean_n_safe_before']:.2f} -> {r['mean_n_safe_after']:.2f} | "
                f"{r['solvable_share']:.2f} | {r['mean_plausibility']:.3f} | {r['mean_risk']:.3f} | "
                f"{r['acceptance_all']:.2f} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", required=True, help="a marl-edit train output folder")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pool-seed", type=int, default=1000, help="held-out highway pool seed")
    ap.add_argument("--num-envs", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train = Path(args.train)
    summary = json.loads((train / "summary.json").read_text())
    curves(summary["history"], train / "curves.png")
    print(f"learning curves: {train / 'curves.png'}")
    ck = editor_weights.load(train / "editor.pt")
    unit = RewardConfig(w_plaus=1.0, w_risk=1.0, w_col=1.0)
    common = {
        "num_envs": args.num_envs,
        "max_edits": int(ck["env"]["max_edits"]),
        "edits": EnvConfig().edits,
        "reward": unit,
        "seed": args.seed,
        "keep_logs": True,  # the editor statistics count the edits from the logs
    }
    sets = {
        f"highway (pool seed {args.pool_seed})": EnvConfig(
            pool="highway", pool_size=64, pool_seed=args.pool_seed, **common
        )
    }
    if NGSIM_HELDOUT.is_dir():
        files = ",".join(str(p) for p in sorted(NGSIM_HELDOUT.glob("*.xml")))
        sets["NGSIM heldout"] = EnvConfig(pool=f"commonroad:{files}", pool_size=64, **common)
    else:
        print(f"NGSIM heldout/ absent ({NGSIM_HELDOUT}): that set is skipped")
    results = {}
    t0 = time.perf_counter()
    for name, cfg in sets.items():
        results[name] = evaluate_set(name, cfg, train / "editor.pt", args.episodes, args.seed)
    print(table(results))
    print(
        f"trained {summary['iterations']} iterations in {summary['seconds']} s "
        f"({summary['edits_per_second']} edits/s); evaluation {time.perf_counter() - t0:.0f} s"
    )
    (train / "study.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
