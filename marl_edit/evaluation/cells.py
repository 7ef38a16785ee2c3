"""Running an evaluation's cells: each cell (set, planner, method, seed) searched, measured and
written atomically (``cells/<name>.json`` last, its suite folder first), resumed from the cells a
folder holds, stale ones rerun, in this process or in ``jobs`` worker processes."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.errors import short_repr
from marl_edit.evaluation.comparison import (
    EDITOR_METHODS,
    FORMAT,
    VERSION,
    ComparisonConfig,
    Context,
    base_rate,
    op_names,
    search_cell,
)
from marl_edit.evaluation.fingerprints import changed_dependencies, fingerprints, shared_digest
from marl_edit.evaluation.measure import measure_cell
from marl_edit.record.policy import sanitise
from marl_edit.sim.modes import counts as mode_counts


def cell_name(set_spec: str, planner: str, method: str, seed: int) -> str:
    return f"{sanitise(set_spec)}__{sanitise(planner)}__{sanitise(method)}__s{seed}"


def _write_suite(folder: Path, res, edits, env_cfg, pool, planner: str, method: str) -> int:
    """Each collision of the cell as a replayable suite scenario (:mod:`marl_edit.suite`);
    returns how many."""
    from marl_edit import suite

    n = 0
    env_config = to_dict(dataclasses.replace(env_cfg, edits=edits))
    drive = res.drive
    for b in range(res.final.batch_size):
        if not bool(drive.collided[b]) or bool(drive.invalid[b]):
            continue
        log = res.logs[b]
        info = {
            "base_id": log.base_id,
            "pool": str(pool.spec),
            "base_index": b,
            "planner": planner,
            "method": method,
            "collided": True,
            "at_fault": bool(drive.at_fault[b]),
            "first_collision": int(drive.first_collision[b]),
            "collided_with": int(drive.collided_with[b]),
            "invalid": False,
            "env_config": env_config,
            "traffic": env_cfg.traffic_mode.value,
        }
        suite.write(
            folder, suite.folder_name(b, log.base_id), info, log.to_json(), res.final.index([b])
        )
        n += 1
    return n


@dataclasses.dataclass(frozen=True)
class CellRun:
    """An evaluation's cells (in ``todo`` order: set, planner, method, seed), its base rates
    (``"set|planner"`` -> the planner's unedited drives), and how many were resumed / stale."""

    cells: list[dict]
    base: dict[str, dict]
    resumed: int
    stale: list[dict]
    """Each stale cell rerun: its name and the dependencies that changed."""


def check_folder(cfg: ComparisonConfig, out: Path) -> None:
    """Refuse an ``out`` that holds eval outputs without their cells, or a cell of another
    evaluation (n_bases, pool_seed or budget differ, or an older cell format): nothing of
    another run is overwritten."""
    shared = shared_digest(cfg)
    cells_dir = out / "cells"
    made = ("table.json", "table.md", "ablation.md", "bars.png", "budget.png", "histograms.png")
    if not cells_dir.is_dir() and any((out / f).exists() for f in (*made, "suites")):
        raise ConfigError(
            f"out: {out} holds eval outputs without their cells/ (not this job's to overwrite); "
            "give a new folder"
        )
    for f in sorted(cells_dir.glob("*.json")) if cells_dir.is_dir() else []:
        if read_cell(f).get("shared") != shared:
            raise ConfigError(
                f"out: {f} holds a cell of another evaluation (n_bases, pool_seed or budget "
                "differ, or an older cell format); give a new folder (nothing is overwritten)"
            )


def run_cells(cfg: ComparisonConfig, out: Path) -> CellRun:
    """Run (or resume) every cell of ``cfg`` into ``out`` (:func:`check_folder` first), then the
    base rates."""
    from tqdm import tqdm

    check_folder(cfg, out)
    cells_dir = out / "cells"
    set_threads(cfg)
    ctx = Context(cfg)
    todo = [
        (s, p, m, seed)
        for s in cfg.sets
        for p in cfg.planners
        for m in cfg.methods_on(s)
        for seed in cfg.seeds
    ]
    shared, deps = fingerprints(ctx, todo)
    done, resumed, stale = {}, 0, {}
    cells_dir.mkdir(parents=True, exist_ok=True)
    with tqdm(total=len(todo), desc="eval", unit="cell", file=sys.stderr, disable=cfg.quiet) as bar:
        left = []
        for key in todo:
            s, p, m, seed = key
            path = cells_dir / f"{cell_name(*key)}.json"
            if not path.is_file():
                left.append(key)
                continue
            got = read_cell(path, cfg.budget)
            if m == "strive" and got.get("proxy") != cfg.strive_proxy(s, p):
                raise ConfigError(
                    f"out: {path} was searched with STRIVE's {got.get('proxy')!r} proxy, this "
                    f"config asks for {cfg.strive_proxy(s, p)!r} (strive_il_proxy_sets); give "
                    "a new folder (nothing is overwritten)"
                )
            if got.get("fingerprint") != deps[key][0]:  # stale: rerun it, never reuse it
                stale[key] = got
                left.append(key)
                continue
            done[key] = got
            resumed += 1
            bar.update()
        stale_report = [
            {"cell": cell_name(*k), "changed": changed_dependencies(c.get("depends"), deps[k][1])}
            for k, c in stale.items()
        ]
        replace = {k: c.get("fingerprint") for k, c in stale.items()}
        if cfg.jobs == 1 or len(left) <= 1:
            for key in left:
                bar.set_postfix_str(cell_name(*key))
                done[key] = run_cell(ctx, key, out, shared, deps[key], replace.get(key))
                bar.update()
        else:
            _run_on_workers(cfg, left, out, shared, deps, replace, done, bar)
    base = {f"{s}|{p}": base_rate(ctx, s, p) for s in cfg.sets for p in cfg.planners}
    return CellRun([done[key] for key in todo], base, resumed, stale_report)


def _run_on_workers(cfg, left, out, shared, deps, replace, done, bar) -> None:
    """The cells ``left`` in ``cfg.jobs`` spawned processes, into ``done`` as they finish."""
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(
        max_workers=min(cfg.jobs, len(left)),
        mp_context=mp.get_context("spawn"),
        initializer=_worker_init,
        initargs=(cfg,),
    ) as pool:
        futures = {
            pool.submit(_worker_cell, key, str(out), shared, deps[key], replace.get(key)): key
            for key in left
        }
        try:
            for fut in cf.as_completed(futures):
                key = futures[fut]
                done[key] = fut.result()  # a worker's error is raised here
                bar.set_postfix_str(cell_name(*key))
                bar.update()
        except BaseException:  # the finished cells stay; the queued ones are dropped
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def set_threads(cfg: ComparisonConfig, share: int = 1) -> None:
    import os

    import torch

    n = cfg.threads or (max(1, (os.cpu_count() or 1) // share) if share > 1 else 0)
    if n:
        torch.set_num_threads(n)


def run_cell(
    ctx: Context, key: tuple, out: Path, shared: str, dep: tuple, replace: str | None = None
) -> dict:
    """Search, measure and write one cell (``cells/<name>.json`` last, atomically; its suite
    folder emptied first). ``dep``: its (fingerprint, dependencies); ``replace``: the
    fingerprint of the stale cell it replaces. A cell that another process into the same folder
    finished meanwhile is read, not run again."""
    import shutil

    from marl_edit.files import atomic_text

    s, p, m, seed = key
    fp, deps = dep
    name = cell_name(*key)
    path = out / "cells" / f"{name}.json"
    if path.is_file():
        got = read_cell(path)
        if got.get("shared") == shared and got.get("fingerprint") == fp:
            if m != "strive" or got.get("proxy") == ctx.cfg.strive_proxy(s, p):
                return got
        if replace is None or got.get("fingerprint") != replace:
            raise ConfigError(
                f"out: {path} appeared meanwhile from another evaluation; give a new folder"
            )
    t = time.perf_counter()
    res, edits, env_cfg, pool = search_cell(ctx, s, p, m, seed)
    cell = measure_cell(pool.scenarios, res, ctx.il_model(), edits.undrivable)
    cell.update(set=s, planner=p, method=m, seed=seed, wall_s=round(time.perf_counter() - t, 3))
    cell["modes"] = mode_counts(res.final, res.drive)  # failures by mode (marl_edit.analysis)
    if m == "strive":
        cell["proxy"] = ctx.cfg.strive_proxy(s, p)
    if m == "advsim":
        from marl_edit.search.advsim import split_budget

        P, G = split_budget(ctx.cfg.budget, deps["method"]["config"]["population"])
        cell.update(population=P, generations=G)
    if m in EDITOR_METHODS or m in ctx.editors:
        cell["ops"] = op_names(env_cfg)
    shutil.rmtree(out / "suites" / name, ignore_errors=True)  # a stale cell's old entries
    cell["suite"] = _write_suite(out / "suites" / name, res, edits, env_cfg, pool, p, m)
    cell.update(format=FORMAT, version=VERSION, shared=shared, fingerprint=fp, depends=deps)
    atomic_text(path, json.dumps(cell, indent=1))  # done only now
    return cell


_WORKER: dict = {}


def _worker_init(cfg: ComparisonConfig) -> None:
    """A ``jobs`` worker: its own threads share of the cores and its own context."""
    set_threads(cfg, share=cfg.jobs)
    _WORKER["ctx"] = Context(cfg)


def _worker_cell(key: tuple, out: str, shared: str, dep: tuple, replace: str | None) -> dict:
    return run_cell(_WORKER["ctx"], key, Path(out), shared, dep, replace)


CELL_FIELDS = (
    *("set", "planner", "method", "seed", "wall_s", "suite", "shared", "fingerprint", "depends"),
    *("bases", "at_fault", "at_fault_n", "at_fault_region_n", "collision", "collision_n"),
    *("collision_region_n", "region_finals", "region_finals_n", "infeasible", "l2_il"),
    *("l2_il_rows", "jsd", "violations", "rollouts", "budget_curve", "histograms"),
)
"""What a cell file of this version holds and the tables read (:func:`read_cell` checks)."""


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and v >= 0


def _rate(v) -> bool:
    return _number(v) and v <= 1


def _numbers(v) -> bool:
    return isinstance(v, list) and all(_number(x) for x in v)


def _histograms(v) -> bool:
    """``{quantity: {"edges": [...], "base": [...], "final": [...]}}`` of numbers."""
    return isinstance(v, dict) and all(
        isinstance(h, dict) and all(isinstance(x, list) for x in h.values()) for h in v.values()
    )


CELL_KINDS: dict[str, tuple[str, object]] = {
    "count": ("an int >= 0", _count),
    "rate": ("a rate in [0, 1]", _rate),
    "rate?": ("a rate in [0, 1] or null", lambda v: v is None or _rate(v)),
    "number": ("a number >= 0", _number),
    "number?": ("a number >= 0 or null", lambda v: v is None or _number(v)),
    "interval": (
        "a [low, high] pair of rates",
        lambda v: isinstance(v, list) and len(v) == 2 and all(map(_rate, v)),
    ),
    "counts": ("a list of ints >= 0", lambda v: isinstance(v, list) and all(map(_count, v))),
    "rates": ("a list of rates", lambda v: isinstance(v, list) and all(map(_rate, v))),
    "numbers?": (
        "a mapping of numbers or null",
        lambda v: v is None or (isinstance(v, dict) and all(map(_number, v.values()))),
    ),
    "histograms?": ("a mapping of histograms or null", lambda v: v is None or _histograms(v)),
    "mapping": ("a mapping", lambda v: isinstance(v, dict)),
    "names": (
        "a list of names",
        lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
    ),
    "name?": ("a name or null", lambda v: v is None or isinstance(v, str)),
    "string": ("a string", lambda v: isinstance(v, str)),
}
"""Kind -> (what a value of it must be, its check)."""
CELL_TYPES: dict[str, str] = {
    **dict.fromkeys(("bases", "seed", "suite", "rollouts", "infeasible", "invalid"), "count"),
    **dict.fromkeys(("collision_n", "at_fault_n", "region_finals_n", "l2_il_rows"), "count"),
    **dict.fromkeys(("at_fault_region_n", "collision_region_n"), "count"),
    **dict.fromkeys(("population", "generations"), "count"),
    **dict.fromkeys(("collision", "at_fault", "region_finals"), "rate"),
    **dict.fromkeys(("at_fault_region", "collision_region", "violations"), "rate?"),
    **dict.fromkeys(("l2_il", "l2_il_base", "l2_av_il"), "number?"),
    "wall_s": "number",
    **dict.fromkeys(("collision_ci", "at_fault_ci"), "interval"),
    **dict.fromkeys(("collision_per_base", "at_fault_per_base"), "counts"),
    "budget_curve": "rates",
    "jsd": "numbers?",
    "histograms": "histograms?",
    "depends": "mapping",
    "ops": "names",
    "proxy": "name?",
    **dict.fromkeys(("set", "planner", "method", "shared", "fingerprint"), "string"),
}
"""Field -> its kind (:data:`CELL_KINDS`): every field a cell may hold that the tables, the
report or a resumed run read (:func:`read_cell` checks those present)."""


def _non_finite(v, key: str = "") -> str | None:
    """The dotted key of the first NaN or infinite number in JSON data ``v``, else None."""
    if isinstance(v, float) and not math.isfinite(v):
        return key or "<top level>"
    items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
    for k, x in items:
        bad = _non_finite(x, f"{key}.{k}" if key else str(k))
        if bad is not None:
            return bad
    return None


def read_cell(path: Path, budget: int | None = None) -> dict:
    """A cell file: readable JSON of this format, every field of :data:`CELL_FIELDS` there, each
    field of :data:`CELL_TYPES` of its type, no NaN or infinite number anywhere (a cell's
    measures write null where they have no value), and (``budget`` given) a budget curve of
    ``budget`` points. Else a ConfigError naming the file and field.

    A damaged cell is refused, not recomputed: cells are written atomically, so a damaged one was
    changed by something else, and the eval never replaces what it cannot recognise as its own
    output (the one a stale cell's fingerprint names); removing the file reruns that cell."""
    try:
        d = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as e:
        why = " ".join(str(e).split())
        raise ConfigError(
            f"out: {path} is not a readable cell ({why}); remove it to rerun it"
        ) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ConfigError(f"out: {path} is not an eval cell (format {FORMAT!r} expected)")
    if d.get("version") != VERSION:  # an older version is another evaluation's: refused apart
        return d
    missing = [k for k in CELL_FIELDS if k not in d]
    if missing:
        raise ConfigError(
            f"out: {path}: field {missing[0]!r} is missing (a damaged cell); remove it to rerun it"
        )
    bad = _non_finite(d)
    if bad is not None:
        raise ConfigError(
            f"out: {path}: field {bad!r} is not a finite number (a damaged cell); remove it to "
            "rerun it"
        )
    for key, kind in CELL_TYPES.items():
        want, ok = CELL_KINDS[kind]
        if key in d and not ok(d[key]):
            raise ConfigError(
                f"out: {path}: field {key!r} is {short_repr(d[key], 60)}, expected {want} (a "
                "damaged cell); remove it to rerun it"
            )
    for key in ("collision_n", "at_fault_n", "region_finals_n", "infeasible", "invalid"):
        if d[key] > d["bases"]:
            raise ConfigError(
                f"out: {path}: field {key!r} is {d[key]}, more than its {d['bases']} bases (a "
                "damaged cell); remove it to rerun it"
            )
    for key in ("collision_per_base", "at_fault_per_base"):
        if key in d and len(d[key]) != d["bases"]:
            raise ConfigError(
                f"out: {path}: field {key!r} has {len(d[key])} entries, expected one per base "
                f"({d['bases']}) (a damaged cell); remove it to rerun it"
            )
    if budget is not None and len(d["budget_curve"]) != budget:
        raise ConfigError(
            f"out: {path}: field 'budget_curve' has {len(d['budget_curve'])} points, expected "
            f"{budget} (the budget; a damaged cell); remove it to rerun it"
        )
    return d
