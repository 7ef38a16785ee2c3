"""The ``marl-edit`` command."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

from marl_edit.config import (
    ConfigError,
    DataBuildConfig,
    DataSource,
    PlannerKind,
    SimulateConfig,
    World,
    load_config,
    to_dict,
)


def _simulate_config(args) -> SimulateConfig:
    cfg = load_config(args.config, SimulateConfig) if args.config else SimulateConfig()
    overrides = {}
    for key in ("n", "seed", "horizon", "device", "workers"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.world is not None:
        overrides["world"] = World(args.world)
    if args.reactive:
        overrides["reactive"] = True
    if args.no_cache:
        overrides["cache"] = False
    try:
        return dataclasses.replace(cfg, **overrides)
    except ValueError as e:
        raise ConfigError(f"command line: {e}") from None


def _planner(kind: PlannerKind):
    from marl_edit.planners import IDMPlanner

    if kind is PlannerKind.IDM:
        return IDMPlanner()
    raise ConfigError(f"planner: unknown planner {kind!r}")


def cmd_simulate(args) -> int:
    import torch
    from tqdm import tqdm

    from marl_edit.metrics.collision_rate import collision_rate
    from marl_edit.sim.rollout import rollout
    from marl_edit.sources.highway import default_cache_dir, generate

    cfg = _simulate_config(args)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    with tqdm(
        total=cfg.n,
        desc=f"recording {cfg.world.value} traffic",
        unit="scn",
        file=sys.stderr,
        disable=args.quiet,
    ) as bar:

        def progress(done, total):
            bar.update(done - bar.n)

        scenarios = generate(
            cfg.world.value,
            cfg.n,
            cfg.seed,
            config=cfg.traffic,
            device=cfg.device,
            workers=cfg.workers,
            cache_dir=default_cache_dir() / "scenarios" if cfg.cache else None,
            progress=progress,
        )
    t1 = time.perf_counter()
    result = rollout(scenarios, _planner(cfg.planner), cfg.horizon, reactive=cfg.reactive)
    t2 = time.perf_counter()
    valid = torch.ones_like(result.collided)
    coll_rate, coll_count = collision_rate(result.collided, valid)
    off_rate, off_count = collision_rate(result.went_offroad, valid)
    summary = {
        "world": cfg.world.value,
        "scenarios": cfg.n,
        "seed": cfg.seed,
        "planner": cfg.planner.value,
        "reactive": cfg.reactive,
        "horizon_steps": int(result.ego_action.shape[1]),
        "collision_rate": round(float(coll_rate), 4),
        "collisions": int(coll_count),
        "offroad_rate": round(float(off_rate), 4),
        "offroad": int(off_count),
        "record_s": round(t1 - t0, 2),
        "rollout_s": round(t2 - t1, 3),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{summary['world']}: {cfg.n} scenarios, seed {cfg.seed}, planner {cfg.planner.value}"
            f"{' (reactive traffic)' if cfg.reactive else ''}, {summary['horizon_steps']} steps"
        )
        print(f"  collision rate {coll_rate:.3f} ({coll_count}/{cfg.n})")
        print(f"  off-road rate  {off_rate:.3f} ({off_count}/{cfg.n})")
        print(f"  recorded in {summary['record_s']} s, rolled out in {summary['rollout_s']} s")
    return 0


def cmd_data_build(args) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from marl_edit.sources import dataset
    from marl_edit.sources.commonroad import default_data_dir
    from marl_edit.sources.highway import default_cache_dir

    cfg = load_config(args.config, DataBuildConfig) if args.config else DataBuildConfig()
    overrides = {}
    if args.source is not None:
        overrides["source"] = DataSource(args.source)
    if args.path:
        overrides["paths"] = tuple(args.path)
    for key in ("split", "out", "n", "seed", "workers"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.world is not None:
        overrides["world"] = World(args.world)
    try:
        cfg = dataclasses.replace(cfg, **overrides)
    except ValueError as e:
        raise ConfigError(f"command line: {e}") from None
    t0 = time.perf_counter()
    bar = tqdm(desc="building dataset", unit="file", file=sys.stderr, disable=args.quiet)

    def progress(done, total, name):
        bar.total = total
        bar.set_postfix_str(name)
        bar.update(done - bar.n)

    with bar:
        if cfg.source is DataSource.HIGHWAY:
            name = f"highway-{cfg.world.value}-n{cfg.n}-s{cfg.seed}"
            out = Path(cfg.out) if cfg.out else default_cache_dir() / "datasets" / name
            ds, hit = dataset.build_highway(
                out,
                world=cfg.world.value,
                n=cfg.n,
                seed=cfg.seed,
                window=cfg.window,
                force=args.force,
                workers=cfg.workers,
                progress=progress,
            )
        else:
            paths = [Path(p) for p in cfg.paths]
            if not paths:
                root = default_data_dir()
                if root is None:
                    raise ConfigError(
                        "paths: no data given and none found; set MARL_EDIT_DATA to the "
                        "commonroad-ngsim folder or pass --path (or use --source highway)"
                    )
                paths = [root / "train"]
            split = (
                dataset.Split(cfg.split)
                if cfg.split
                else dataset.Split.HELDOUT
                if any(dataset.split_of(p) is dataset.Split.HELDOUT for p in paths)
                else dataset.Split.TRAIN
            )
            name = "-".join(p.stem for p in paths)[:60] + f"-{split.value}"
            out = Path(cfg.out) if cfg.out else default_cache_dir() / "datasets" / name
            ds, hit = dataset.build(
                paths,
                out,
                split=split,
                window=cfg.window,
                loader=cfg.source.value,
                force=args.force,
                progress=progress,
            )
    summary = {
        "path": str(ds.path),
        "split": ds.split.value,
        "windows": len(ds),
        "sources": len(ds.manifest["sources"]),
        "cache_hit": hit,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        state = "cache hit (nothing changed)" if hit else "built"
        print(
            f"{state}: {summary['windows']} windows from {summary['sources']} sources "
            f"({summary['split']}) -> {summary['path']} in {summary['seconds']} s"
        )
    return 0


def _train_windows(args):
    """The train dataset (built or cached) from NGSIM train/, else the highway-env fallback."""
    from marl_edit.sources import dataset
    from marl_edit.sources.commonroad import default_data_dir
    from marl_edit.sources.highway import default_cache_dir

    if args.dataset:
        return dataset.load(args.dataset, split=dataset.Split.TRAIN)
    root = default_data_dir()
    if root is not None:
        out = default_cache_dir() / "datasets" / "ngsim-train"
        return dataset.build([root / "train"], out, split=dataset.Split.TRAIN)[0]
    out = default_cache_dir() / "datasets" / "highway-highway-n64-s0"
    return dataset.build_highway(out, n=64, seed=0, workers=2)[0]


def cmd_pretrain_anchors(args) -> int:
    from marl_edit.risk import default_prototypes_path, fit_prototypes, save_prototypes

    ds = _train_windows(args)
    t0 = time.perf_counter()
    result = fit_prototypes(ds.windows, args.k, seed=args.seed)
    out = args.out or default_prototypes_path()
    save_prototypes(out, result, fitted_on=f"{ds.path.name} ({len(ds)} windows)", seed=args.seed)
    print(
        f"{args.k} anchor prototypes from {int(result.counts.sum())} real futures of "
        f"{ds.path.name} -> {out} in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_pretrain_plausibility(args) -> int:
    import os
    import shutil

    import yaml

    from marl_edit.plausibility import base
    from marl_edit.plausibility.base import ModelKind
    from marl_edit.plausibility.train import pretrain, resolve_config

    overrides = {}
    for item in args.overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not key=value (e.g. epochs=5)")
        key, value = item.split("=", 1)
        overrides[key] = yaml.safe_load(value)
    cfg = resolve_config(args.config, overrides)
    t0 = time.perf_counter()
    paths = pretrain(cfg)
    for kind, path in paths.items():
        line = f"{kind.value}: {path}"
        if args.install:
            dest = base.default_model_path(ModelKind(kind))
            tmp = dest.with_name(dest.name + ".tmp")
            shutil.copyfile(path, tmp)
            os.replace(tmp, dest)
            line += f" -> installed as {dest}"
        print(line)
    print(f"trained in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_config(args) -> int:
    cfg = load_config(args.path, SimulateConfig)
    print(json.dumps(to_dict(cfg), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="marl-edit", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "simulate", help="roll the IDM planner out on generated highway-env scenarios"
    )
    s.add_argument("--config", help="YAML config (configs/simulate.yaml); flags override it")
    s.add_argument("--world", choices=[w.value for w in World])
    s.add_argument("--n", type=int)
    s.add_argument("--seed", type=int)
    s.add_argument("--horizon", type=int)
    s.add_argument("--device")
    s.add_argument("--workers", type=int)
    s.add_argument("--reactive", action="store_true", help="other agents drive IDM/MOBIL")
    s.add_argument("--no-cache", action="store_true", help="always record fresh traffic")
    s.add_argument("--json", action="store_true", help="print one JSON line")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    d = sub.add_parser("data", help="datasets")
    dsub = d.add_subparsers(dest="data_command", required=True)
    b = dsub.add_parser("build", help="cut recordings into cached window datasets")
    b.add_argument("--config", help="YAML config (configs/data.yaml); flags override it")
    b.add_argument("--source", choices=[x.value for x in DataSource])
    b.add_argument("--path", action="append", help="file or folder (repeatable)")
    b.add_argument("--split", choices=["train", "heldout"])
    b.add_argument("--out", help="dataset folder")
    b.add_argument("--world", choices=[w.value for w in World], help="--source highway only")
    b.add_argument("--n", type=int, help="--source highway: scenarios to record")
    b.add_argument("--seed", type=int)
    b.add_argument("--workers", type=int)
    b.add_argument("--force", action="store_true", help="rebuild even if nothing changed")
    b.add_argument("--json", action="store_true")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_data_build)

    pt = sub.add_parser("pretrain", help="fit the models the editor's reward needs")
    ptsub = pt.add_subparsers(dest="pretrain_command", required=True)
    a = ptsub.add_parser("anchors", help="k-means anchor prototypes of real train futures")
    a.add_argument("--k", type=int, default=9)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--dataset", help="a built train dataset folder (default: NGSIM train/)")
    a.add_argument("--out", help="output file (default: the package's shipped prototypes)")
    a.set_defaults(func=cmd_pretrain_anchors)

    pp = ptsub.add_parser("plausibility", help="train the CVAE and autoregressive models")
    pp.add_argument("--config", help="YAML config (default: configs/plausibility.yaml values)")
    pp.add_argument(
        "--install",
        action="store_true",
        help="copy the trained model files over the package's shipped defaults",
    )
    pp.add_argument("overrides", nargs="*", help="dotted key=value overrides, e.g. epochs=5")
    pp.set_defaults(func=cmd_pretrain_plausibility)

    c = sub.add_parser("check-config", help="validate a simulate config and print it resolved")
    c.add_argument("path")
    c.set_defaults(func=cmd_config)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"marl-edit: config error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # ScenarioError and friends carry a message naming the bad input
        print(f"marl-edit: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
