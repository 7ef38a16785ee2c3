"""A suite's failures analysed: each scenario of ``DIR/suite`` taken apart
(:func:`marl_edit.analysis.failures.analyze_batch`), and the suite's mode table.

    marl-edit analyze DIR            # every failing scenario of DIR/suite (or DIR)

Each scenario is rebuilt as ``marl-edit replay`` does (its pool, ``base_index`` and edit log;
the final scene must equal ``final.scn.safetensors`` bit for bit), then re-driven by its
recorded planner in its recorded traffic mode; the failure it is analysed for is the one it
reproduces (at fault or not). The table counts each mode with its share, a Wilson 95 % interval,
its at-fault count and its median edits, full and minimised.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from pathlib import Path

from marl_edit import suite
from marl_edit.analysis.clusters import clusters, diversity
from marl_edit.analysis.failures import Analysis, Case, analyze_batch
from marl_edit.errors import MarlEditError
from marl_edit.sim.modes import Mode
from marl_edit.suite import SuiteError


def load_case(folder: Path, pools: dict, planners: dict, device: str = "cpu"):
    """(entry, base, log, final, planner, env config) of one suite scenario, its files, pool
    and planner checked as ``marl-edit replay`` checks them: a :class:`SuiteError` names the
    file, field and value. (That the log replays to the final scene is checked by the
    analysis itself: ``Analysis.log_replays``.)"""
    from marl_edit.planners import load

    scn = suite.read(folder)
    final = scn.final(device)
    log = scn.log(final.num_agents)
    info = scn.entry
    where = folder / suite.SCENARIO_FILE
    pool, env_cfg = suite.pool_for(info["env_config"], where, pools)
    if info["base_index"] >= pool.scenarios.batch_size:
        raise SuiteError(f"{where}: field 'base_index' is {info['base_index']}: not in the pool")
    base = pool.scenarios.index([info["base_index"]])
    if base.num_agents != final.num_agents:
        raise SuiteError(
            f"{where}: field 'env_config.max_agents' gives base scenes of {base.num_agents} "
            f"agent slots, but {suite.FINAL_FILE} has {final.num_agents}"
        )
    spec = info["planner"]
    if spec not in planners:
        try:
            planners[spec] = load(spec, device)
        except MarlEditError as e:
            planners[spec] = SuiteError(f"{where}: field 'planner': {e}")
    if isinstance(planners[spec], SuiteError):
        raise planners[spec]
    return info, base, log, final, planners[spec], env_cfg


def analyze_suite(path: str | Path, *, minimise: bool = True, progress=None) -> dict:
    """Every scenario of a suite (``DIR``, ``DIR/suite`` or one scenario folder) taken apart;
    returns ``{"scenarios": [rows], "modes": table, "clusters", "diversity", "cost"}``. The
    scenarios of one pool, planner and traffic mode are analysed in one batch
    (:func:`~marl_edit.analysis.failures.analyze_batch`). A scenario whose files do not check,
    or whose edit log does not replay to its final scene, is listed under ``refused`` with its
    one-line reason."""
    path = Path(path)
    folders = [path] if (path / suite.SCENARIO_FILE).is_file() else suite.folders(path)
    pools, planners = {}, {}
    refused = []
    groups: dict[tuple, list] = {}
    t0 = time.perf_counter()
    for folder in folders:
        try:
            info, base, log, final, planner, env_cfg = load_case(folder, pools, planners)
        except MarlEditError as e:
            refused.append({"scenario": folder.name, "error": " ".join(str(e).split())})
            continue
        shape = tuple(tuple(getattr(base, k).shape) for k in ("agent_xy", "lane_xy", "region_box"))
        key = (info["planner"], info["traffic"], repr(env_cfg.edits), repr(env_cfg.pool), shape)
        groups.setdefault(key, []).append((folder, info, Case(base, log, final), planner, env_cfg))
    rows, calls = [], 0
    for members in groups.values():
        _, _, _, planner, env_cfg = members[0]
        traffic = members[0][1]["traffic"]
        found = analyze_batch(
            [m[2] for m in members], planner, traffic, env_cfg.edits, minimise=minimise
        )
        calls += max(a.rollout_calls for a in found)
        for (folder, info, case, _, _), a in zip(members, found, strict=True):
            if not a.log_replays:
                refused.append(
                    {
                        "scenario": folder.name,
                        "error": f"{folder / suite.LOG_FILE}: the edit log replayed on its base "
                        f"does not give {suite.FINAL_FILE}",
                    }
                )
                continue
            rows.append(row(folder, info, a, case.base.dt))
            if progress is not None:
                progress(len(rows), len(folders), rows[-1])
    rows.sort(key=lambda r: r["scenario"])
    groups_ = clusters(rows)
    return {
        "suite": str(path),
        "scenarios": rows,
        "refused": refused,
        "modes": mode_table(rows),
        "clusters": groups_,
        "diversity": diversity(rows, groups_),
        "cost": {
            "rollout_calls": calls,
            "drives": sum(r["drives"] for r in rows),
            "seconds": round(time.perf_counter() - t0, 2),
        },
    }


def row(folder: Path, info: dict, a: Analysis, dt: float) -> dict:
    """One scenario's line of the analysis: the recorded outcome, :class:`Analysis`, the
    effect of every applied edit (:func:`~marl_edit.analysis.effects.effect`, by record
    index) and the minimal log's JSON text."""
    return {
        "scenario": folder.name,
        "base_id": info["base_id"],
        "planner": info["planner"],
        "at_fault": bool(info["at_fault"]),
        "contact": info.get("contact", ""),
        "dt": dt,
        **a.to_json(),
        "edit_effects": {str(k): v for k, v in a.effects.items()},
        "minimal_log": a.minimal_log.to_json(),
    }


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of k successes in n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5 / d
    return max(0.0, c - h), min(1.0, c + h)


def mode_table(rows: list[dict]) -> list[dict]:
    """One line per mode found: count, share with its 95 % interval, at fault, median edits
    (applied and minimised); most frequent first."""
    n = len(rows)
    counts = Counter(r["mode"] for r in rows)
    out = []
    for label, k in counts.most_common():
        mine = [r for r in rows if r["mode"] == label]
        lo, hi = wilson(k, n)
        out.append(
            {
                "mode": label,
                "description": Mode.of_label(label).description,
                "count": k,
                "share": round(k / n, 4),
                "interval": [round(lo, 4), round(hi, 4)],
                "at_fault": sum(r["at_fault"] for r in mine),
                "median_edits": statistics.median(len(r["applied"]) for r in mine),
                "median_minimal": statistics.median(len(r["minimal"]) for r in mine),
                "example": mine[0]["scenario"],
            }
        )
    return out


def mode_table_md(modes: list[dict]) -> list[str]:
    """The mode table (:func:`mode_table`) as Markdown lines."""
    lines = [
        "| mode | failures | share (95 % CI) | at fault | median edits | minimised | example |",
        "|---|---:|---|---:|---:|---:|---|",
    ]
    for m in modes:
        lo, hi = m["interval"]
        lines.append(
            f"| {m['mode']}: {m['description']} | {m['count']} | {m['share']:.0%} "
            f"({lo:.0%}-{hi:.0%}) | {m['at_fault']} | {m['median_edits']:g} | "
            f"{m['median_minimal']:g} | {m['example']} |"
        )
    return lines


def markdown(s: dict) -> str:
    """The analysis as a report: the mode table, then one line per scenario."""
    lines = [f"# Failure analysis of {s['suite']}", ""]
    n = len(s["scenarios"])
    lines.append(f"{n} failing scenarios analysed, {len(s['refused'])} refused.")
    lines += ["", *mode_table_md(s["modes"])]
    d = s["diversity"]
    lines += [
        "",
        f"Diversity: {d['clusters']} distinct clusters of {d['failures']} failures; "
        f"{d['clusters_for_80_percent']} clusters hold 80 %; {d['modes']} modes, mode entropy "
        f"{d['mode_entropy_bits']:.2f} bits.",
        "",
        "| cluster (mode, fault, party, where at t_now, AV speed, still fails without party /"
        " braking harder / in lane) | count | representative |",
        "|---|---:|---|",
    ]
    for g in s["clusters"]:
        k = g["key"]
        lines.append(
            f"| {k['mode']}, {k['fault']}, {k['party']}, {k['where']}, {k['av_speed']}, "
            f"{k['counterfactual']} | {g['count']} | {g['representative']} |"
        )
    c = s["cost"]
    lines += [
        "",
        f"Cost: {c['rollout_calls']} batched planner rollouts for the {n} failures, "
        f"{c['drives']} scenes driven ({c['drives'] / max(1, n):.1f} per failure), "
        f"{c['seconds']:.1f} s.",
    ]
    return "\n".join(lines) + "\n"
