"""An evaluation's tables from its cells: per (set, planner) block one row per method (rates
pooled over the seeds with a 95 % Wilson interval over the bases, the other numbers' mean and
sample spread over the seeds), every method averaged over the blocks (the paper's Table I), and
the like-for-like ordering checks."""

from __future__ import annotations

import math

from marl_edit.evaluation.comparison import LIKE_FOR_LIKE, ComparisonConfig
from marl_edit.sim.modes import merge_counts


def _mean_sd(xs: list) -> tuple[float | None, float | None]:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return None, None
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return m, sd


def _wilson_over_bases(rate: float | None, n: int) -> list[float] | None:
    """95 % Wilson interval of a rate over ``n`` bases (each base's outcome may be a mean over
    seeds, in [0, 1]: the interval of k = rate n of n), rounded; None without a rate."""
    from marl_edit.metrics import wilson_interval

    if rate is None or n <= 0:
        return None
    return [round(x, 6) for x in wilson_interval(rate * n, n)]


def _share(k: int, n: int) -> dict:
    return {"share": k / n if n else None, "k": k, "n": n}


def _summary(group: list[dict]) -> dict:
    """One (set, planner, method) over its seeds: the at-fault and collision rates pooled over
    the seeds with a Wilson interval over the bases (module docstring), the other numbers'
    mean and sample spread over the seeds, the counts summed."""
    keys = {
        "at_fault": lambda c: c["at_fault"],
        "collision": lambda c: c["collision"],
        "l2_il": lambda c: c["l2_il"],
        "l2_il_rows": lambda c: c.get("l2_il_rows"),
        "l2_il_base": lambda c: c.get("l2_il_base"),
        "l2_av_il": lambda c: c.get("l2_av_il"),
        "jsd_speed": lambda c: (c["jsd"] or {}).get("speed"),
        "jsd_accel": lambda c: (c["jsd"] or {}).get("accel"),
        "jsd_jerk": lambda c: (c["jsd"] or {}).get("jerk"),
        "violations": lambda c: c["violations"],
        "region_finals": lambda c: c["region_finals"],
        "rollouts": lambda c: c["rollouts"],
        "wall_s": lambda c: c["wall_s"],
        "infeasible": lambda c: c["infeasible"],
    }
    out = {"seeds": len(group)}
    for k, f in keys.items():
        m, sd = _mean_sd([f(c) for c in group])
        out[k] = {"mean": m, "sd": sd}
    finals = sum(c["bases"] for c in group)
    bases = max((c["bases"] for c in group), default=0)  # every seed edits the same bases
    out.update(bases=bases, finals=finals)
    for k in ("at_fault", "collision"):
        n = sum(c[f"{k}_n"] for c in group)
        out[f"{k}_n"] = n
        out[k]["pooled"] = n / finals if finals else None
        out[f"{k}_ci"] = _wilson_over_bases(out[k]["pooled"], bases)
        out[f"{k}_region"] = _share(sum(c[f"{k}_region_n"] for c in group), n)
    out["region_finals_n"] = sum(c["region_finals_n"] for c in group)
    out["l2_il_finals"] = sum(c["l2_il_rows"] for c in group)
    gens = sorted({c["generations"] for c in group if "generations" in c})
    if gens:
        out["generations"] = gens
        out["population"] = sorted({c["population"] for c in group})
    curves = [c["budget_curve"] for c in group]
    out["budget_curve"] = [sum(v) / len(v) for v in zip(*curves, strict=True)]
    out["modes"] = merge_counts(c.get("modes") for c in group)  # summed over the seeds
    return out


def tables(cfg: ComparisonConfig, cells: list[dict], base: dict) -> dict:
    """Per (set, planner): every method's summary and the base rate; plus every method averaged
    over the (set, planner) blocks (the paper's Table I shape) and the ordering checks."""
    blocks = {}
    for s in cfg.sets:
        for p in cfg.planners:
            key = f"{s}|{p}"
            rows = {}
            for m in cfg.all_methods:
                group = [c for c in cells if (c["set"], c["planner"], c["method"]) == (s, p, m)]
                rows[m] = _summary(group)
            blocks[key] = {"set": s, "planner": p, "base": base[key], "methods": rows}
    overall = {}
    for m in cfg.all_methods:
        rows = [b["methods"][m] for b in blocks.values()]
        o = overall[m] = {}
        for k in (
            "at_fault",
            "collision",
            "l2_il",
            "jsd_speed",
            "jsd_accel",
            "jsd_jerk",
            "violations",
            "region_finals",
            "rollouts",
            "wall_s",
        ):
            o[k] = _mean_sd([r[k]["mean"] for r in rows])[0]
        o["bases"] = sum(r["bases"] for r in rows)  # over all blocks' bases
        o["finals"] = sum(r["finals"] for r in rows)
        for k in ("at_fault", "collision"):
            o[f"{k}_n"] = sum(r[f"{k}_n"] for r in rows)
            pooled = sum(r[k]["pooled"] * r["bases"] for r in rows if r[k]["pooled"] is not None)
            o[f"{k}_ci"] = _wilson_over_bases(
                pooled / o["bases"] if o["bases"] else None, o["bases"]
            )
            o[f"{k}_region"] = {
                "share": _mean_sd([r[f"{k}_region"]["share"] for r in rows])[0],
                "k": sum(r[f"{k}_region"]["k"] for r in rows),
                "n": sum(r[f"{k}_region"]["n"] for r in rows),
            }
        o["region_finals_n"] = sum(r["region_finals_n"] for r in rows)
        o["l2_il_finals"] = sum(r["l2_il_finals"] for r in rows)
        o["modes"] = merge_counts(r["modes"] for r in rows)
        gens = sorted({g for r in rows for g in r.get("generations", [])})
        if gens:
            o["generations"] = gens
            o["population"] = sorted({x for r in rows for x in r["population"]})
    return {
        "budget": cfg.budget,
        "n_bases": cfg.n_bases,
        "seeds": list(cfg.seeds),
        "intervals": (
            "at_fault_ci / collision_ci: 95 % Wilson over the bases, each base's outcome "
            "averaged over the seeds (n = a block's bases; overall: all its blocks' bases)"
        ),
        "blocks": blocks,
        "overall": overall,
        "ordering": ordering(overall, cfg.main_methods),
        "ablation_ordering": ablation_ordering(overall, cfg.rungs),
    }


def ordering(overall: dict, methods: tuple[str, ...]) -> dict:
    """Like with like (:data:`LIKE_FOR_LIKE`): does the editor find more at-fault collisions,
    with more plausible finals (lower summed JSD, lower L2), than ``random`` (the same
    operations); does ``editor-agents`` than ``random-agents``, BO, AdvSim and STRIVE (agent
    edits only)? Only the methods among ``methods``."""

    def jsd(m):
        v = [overall[m][k] for k in ("jsd_speed", "jsd_accel", "jsd_jerk")]
        return None if any(x is None for x in v) else sum(v)

    out = {}
    for lead, rivals in LIKE_FOR_LIKE.items():
        others = [m for m in rivals if m in methods]
        if lead not in methods or not others:
            continue
        af = overall[lead]["at_fault"]
        j = jsd(lead)
        l2 = overall[lead]["l2_il"]
        out[lead] = {
            "against": others,
            "highest_at_fault": all(
                af is not None and (overall[m]["at_fault"] or 0.0) < af for m in others
            ),
            "lowest_jsd": j is not None and all(jsd(m) is None or j < jsd(m) for m in others),
            "lowest_l2": l2 is not None
            and all(overall[m]["l2_il"] is None or l2 < overall[m]["l2_il"] for m in others),
        }
    return out


def ablation_ordering(overall: dict, rungs: tuple[str, ...]) -> dict:
    """Does each rung of the ablation (in the config's order) find more at-fault collisions
    than the one before it?"""
    if len(rungs) < 2:
        return {}
    af = [overall[r]["at_fault"] for r in rungs]
    steps = {
        f"{a}->{b}": x is not None and y is not None and y > x
        for a, b, x, y in zip(rungs, rungs[1:], af, af[1:], strict=False)
    }
    return {"steps": steps, "each_step_helps": all(steps.values())}


def evaluation_table(cfg: ComparisonConfig, cells: list[dict], base: dict) -> dict:
    """``table.json`` of a run (but its resume counts and wall time): the main table of
    ``cfg.main_methods`` and, with ``ablation``, the ablation's table (``"ablation"``) of the
    rungs and the full editor on ``ablation_sets``."""
    import dataclasses

    table: dict = {}
    if cfg.main_methods:
        table = tables(dataclasses.replace(cfg, ablation=(), ablation_sets=None), cells, base)
    if cfg.ablation:
        sub = dataclasses.replace(
            cfg,
            sets=cfg.ablation_sets or cfg.sets,
            methods=("editor",) if "editor" in cfg.methods else (),
            agent_editor_checkpoint=None,
            ablation_sets=None,
        )
        table["ablation"] = tables(sub, cells, base)
    return table
