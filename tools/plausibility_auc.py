"""Held-out evaluation of the plausibility models: corruption ROC AUC and sample realism.

1. On NGSIM ``heldout/`` windows, score each window's real future (agent 0) and the same future
   corrupted (teleport 3 m, lateral zig-zag 1 m at 1 Hz, speed x1.8, reversed; see
   ``marl_edit.plausibility.evaluation``) and print the ROC AUC (Mann-Whitney U) of
   "corrupted scores higher" per corruption and model. Column "changed" uses only the windows the
   corruption moved by >= --min-change somewhere (a stopped car's future is unchanged by x1.8 or
   by reversal, so those pairs are identical and no model can tell them apart); "all" uses every
   window.
2. Realism: futures sampled from the CVAE prior on the held-out contexts vs the real held-out
   futures, JSD of smoothed speed / accel / jerk histograms on the edges fitted on the train
   dataset; next to highway-env IDM/MOBIL traffic (future part of every vehicle of
   ``generate("highway", 64, 0)``) vs the same real futures.

Held-out data is only evaluated here; nothing is fitted on it.

    python tools/plausibility_auc.py [--cvae PATH] [--ar PATH] [--min-change 0.5] [--seed 0]
    python tools/plausibility_auc.py --validation    # tuning check on train/ validation files
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from marl_edit.metrics.histogram import motion_jsd
from marl_edit.plausibility import default_model_path, load_model
from marl_edit.plausibility.evaluation import CORRUPTIONS, max_change, roc_auc, scores_in_batches
from marl_edit.scenario import AgentType
from marl_edit.sources import commonroad, dataset
from marl_edit.sources.highway import default_cache_dir, generate


def sample_in_batches(model, sc, generator, batch: int = 256) -> torch.Tensor:
    out = []
    with torch.no_grad():
        for lo in range(0, sc.batch_size, batch):
            idx = list(range(lo, min(lo + batch, sc.batch_size)))
            out.append(model.sample(sc.index(idx), 0, generator=generator))
    return torch.cat(out)


def validation_table(args) -> None:
    """Corruption AUCs on the train/ validation files that the pretraining holds out."""
    from marl_edit.jobs.pretrain_plausibility import resolve_config, validation_windows
    from marl_edit.plausibility.evaluation import corruption_aucs

    win = validation_windows(resolve_config(None, {"dataset": str(args.train_dataset)}))
    models = {"CVAE": load_model(args.cvae), "AR": load_model(args.ar)}
    res = {k: corruption_aucs(m, win, args.seed, args.min_change) for k, m in models.items()}
    print(
        f"ROC AUC, real vs corrupted futures of agent 0, train/ validation files ({win.batch_size} windows)"
    )
    print(f"{'corruption':<20} {'changed':>8} {'CVAE':>7} {'AR':>7}")
    for name in CORRUPTIONS:
        n = res["CVAE"][name][1]
        print(f"{name:<20} {n:>8d} {res['CVAE'][name][0]:>7.3f} {res['AR'][name][0]:>7.3f}")
    print(f"('changed': windows moved by >= {args.min_change} m by the corruption)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cvae", type=Path, default=default_model_path("cvae"))
    ap.add_argument("--ar", type=Path, default=default_model_path("ar"))
    ap.add_argument("--data", type=Path, default=None, help="commonroad-ngsim folder")
    cache = default_cache_dir() / "datasets"
    ap.add_argument("--heldout", type=Path, default=cache / "ngsim-heldout")
    ap.add_argument("--train-dataset", type=Path, default=cache / "ngsim-train")
    ap.add_argument("--min-change", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--validation",
        action="store_true",
        help="tuning check: the same AUCs on the validation files of train/ (no heldout/ read)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.validation:
        validation_table(args)
        return
    root = args.data or commonroad.default_data_dir()
    if root is None:
        raise SystemExit("NGSIM data not found; pass --data or set MARL_EDIT_DATA")
    held, _ = dataset.build([root / "heldout"], args.heldout, split=dataset.Split.HELDOUT)
    train, _ = dataset.build([root / "train"], args.train_dataset, split=dataset.Split.TRAIN)
    edges = train.edges()
    win = held.windows
    models = {"CVAE": load_model(args.cvae), "AR": load_model(args.ar)}
    t0 = time.perf_counter()
    real = {k: scores_in_batches(m, win) for k, m in models.items()}
    gen = torch.Generator().manual_seed(args.seed)
    rows = []
    for name, corrupt in CORRUPTIONS.items():
        bad_sc = corrupt(win, gen)
        keep = max_change(win, bad_sc) >= args.min_change
        row = [name, int(keep.sum())]
        bad = {k: scores_in_batches(m, bad_sc) for k, m in models.items()}
        row += [roc_auc(bad[k][keep], real[k][keep]) for k in models]
        row += [roc_auc(bad[k], real[k]) for k in models]
        rows.append(row)
    n = win.batch_size
    print(f"ROC AUC, real vs corrupted futures of agent 0, NGSIM heldout/ ({n} windows)")
    print(f"{'corruption':<20} {'changed':>8} {'CVAE':>7} {'AR':>7}   {'all: CVAE':>9} {'AR':>7}")
    for name, k, a1, a2, b1, b2 in rows:
        print(f"{name:<20} {k:>8d} {a1:>7.3f} {a2:>7.3f}   {b1:>9.3f} {b2:>7.3f}")
    print(f"('changed': windows moved by >= {args.min_change} m by the corruption)")

    # realism of samples: speed / accel / jerk JSD vs the real held-out futures
    tn = win.t_now
    real_xy, real_valid = win.agent_xy[:, 0, tn:], win.agent_valid[:, 0, tn:]
    rows = []
    for label, key in (("CVAE prior samples", "CVAE"), ("AR samples", "AR")):
        g = torch.Generator().manual_seed(args.seed)
        s = sample_in_batches(models[key], win, g)
        gen_xy = torch.cat([win.agent_xy[:, 0, tn : tn + 1], s[..., :2]], 1)
        gen_valid = torch.ones(gen_xy.shape[:2], dtype=torch.bool)
        rows.append((label, motion_jsd(real_xy, real_valid, gen_xy, gen_valid, win.dt, edges)))
    hw = generate("highway", 64, 0, cache_dir=default_cache_dir() / "scenarios", workers=2)
    veh = (hw.agent_type <= int(AgentType.MOTORCYCLE))[..., None] & hw.agent_valid
    rows.append(
        (
            "highway-env IDM traffic",
            motion_jsd(
                real_xy,
                real_valid,
                hw.agent_xy[:, :, hw.t_now :].double(),
                veh[:, :, hw.t_now :],
                win.dt,
                edges,
            ),
        )
    )
    print()
    print("JSD [bits] to real heldout/ futures (edges fitted on train/)")
    print(f"{'source':<26} {'speed':>7} {'accel':>7} {'jerk':>7}")
    for label, j in rows:
        print(f"{label:<26} {j['speed']:>7.3f} {j['accel']:>7.3f} {j['jerk']:>7.3f}")
    print(f"(evaluated in {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
