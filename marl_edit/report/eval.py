"""The evaluation's report: ``table.md`` / ``ablation.md`` (Markdown tables), ``bars.png``,
``histograms.png`` and ``budget.png``, and the CLI's lines, from the tables
(:func:`marl_edit.evaluation.tables.tables`) and cells."""

from __future__ import annotations

from pathlib import Path

from marl_edit.evaluation.comparison import ADVSIM_GENERATIONS


def _pct(x) -> str:
    return "-" if x is None else f"{x * 100:.1f} %"


def _pm(d: dict, scale: float = 1.0, nd: int = 1) -> str:
    if d["mean"] is None:
        return "-"
    return f"{d['mean'] * scale:.{nd}f} ± {d['sd'] * scale:.{nd}f}"


def _rate_ci(rate, ci) -> str:
    """A rate [%] and its interval over bases."""
    if rate is None:
        return "-"
    iv = "" if ci is None else f" [{ci[0] * 100:.1f}, {ci[1] * 100:.1f}]"
    return f"{rate * 100:.1f}{iv}"


def _of(share: dict) -> str:
    """A share of failures [%] with its counts."""
    x = "-" if share["share"] is None else f"{share['share'] * 100:.1f}"
    return f"{x} ({share['k']}/{share['n']})"


def _num(x, scale=1.0, nd=1) -> str:
    return "-" if x is None else f"{x * scale:.{nd}f}"


def _modes_md(t: dict, methods) -> list[str]:
    """Failures by mode per method (``marl_edit.sim.modes``), summed over the seeds and
    the blocks: at-fault failures / all failures per mode, beside each method's plain rate."""
    rows = {m: t["overall"][m].get("modes") or {} for m in methods}
    labels = sorted({k for r in rows.values() for k in r})
    if not labels:
        return []
    lines = [
        "",
        "## Failures by mode (all blocks; at fault / all failures, summed over the seeds)",
        "",
        "| method | at-fault % | " + " | ".join(labels) + " |",
        "|---|---|" + "---:|" * len(labels),
    ]
    for m in methods:
        o, r = t["overall"][m], rows[m]
        cells = [f"{r[k]['at_fault']}/{r[k]['failures']}" if k in r else "0/0" for k in labels]
        lines.append(
            f"| {m} | {_rate_ci(o['at_fault'], o['at_fault_ci'])} | " + " | ".join(cells) + " |"
        )
    return lines


def markdown(t: dict, methods, ablation: bool = False) -> str:
    """``table.md`` (or ``ablation.md``): one block per (set, planner), then the average."""
    head = (
        "| method | at-fault % [95 % CI] | collision % [95 % CI] | L2 to IL [m] (n finals) "
        "| JSD v | JSD a | JSD j | violations % | Undrivable finals % (n) "
        "| region hits: at fault % (k/n) | region hits: all % (k/n) | infeasible | rollouts "
        "| wall s |"
    )
    sep = "|" + "---|" * 14
    title = "Ablation" if ablation else "Scenario search"
    lines = [
        f"# {title}: {t['n_bases']} bases per set, {t['budget']} planner rollouts per base, "
        f"seeds {t['seeds']}",
        "",
        "At-fault and collision rates: pooled over the seeds, [95 % Wilson interval over the "
        "bases: each base's outcome averaged over the seeds, n = the block's bases; in the "
        "average, the bases of all the blocks]. L2 to IL: over the finals that changed a "
        "vehicle (n: how many, summed over the seeds). Region hits: the share of the at-fault "
        "failures (and of all collisions) whose first hit is an Undrivable region, pooled over "
        "the seeds. The other columns: mean ± sd over the seeds; in the average, the mean over "
        "the blocks.",
        "",
    ]
    for b in t["blocks"].values():
        base = b["base"]
        l2b = next(iter(b["methods"].values()))["l2_il_base"]["mean"]
        l2b = "-" if l2b is None else f"{l2b:.2f} m"
        lines += [
            f"## {b['set']}, planner {b['planner']}",
            "",
            f"Unedited bases: at fault {_pct(base['at_fault_rate'])} ({base['at_fault']}/"
            f"{base['valid']}), all collisions {_pct(base['collision_rate'])}; their own "
            f"vehicles' L2 to IL {l2b}.",
            "",
            head,
            sep,
        ]
        for m in methods:
            r = b["methods"][m]
            lines.append(
                f"| {m} | {_rate_ci(r['at_fault']['pooled'], r['at_fault_ci'])} "
                f"| {_rate_ci(r['collision']['pooled'], r['collision_ci'])} "
                f"| {_pm(r['l2_il'], 1, 2)} ({r['l2_il_finals']} of {r['finals']}) "
                f"| {_pm(r['jsd_speed'], 1, 3)} "
                f"| {_pm(r['jsd_accel'], 1, 3)} | {_pm(r['jsd_jerk'], 1, 3)} "
                f"| {_pm(r['violations'], 100)} "
                f"| {_pm(r['region_finals'], 100)} ({r['region_finals_n']}) "
                f"| {_of(r['at_fault_region'])} | {_of(r['collision_region'])} "
                f"| {_pm(r['infeasible'], 1, 1)} "
                f"| {_pm(r['rollouts'], 1, 0)} | {_pm(r['wall_s'], 1, 1)} |"
            )
        lines.append("")
    lines += ["## Average over the blocks", "", head, sep]
    for m in methods:
        o = t["overall"][m]
        lines.append(
            f"| {m} | {_rate_ci(o['at_fault'], o['at_fault_ci'])} "
            f"| {_rate_ci(o['collision'], o['collision_ci'])} "
            f"| {_num(o['l2_il'], 1, 2)} ({o['l2_il_finals']} of {o['finals']}) "
            f"| {_num(o['jsd_speed'], 1, 3)} | {_num(o['jsd_accel'], 1, 3)} "
            f"| {_num(o['jsd_jerk'], 1, 3)} | {_num(o['violations'], 100)} "
            f"| {_num(o['region_finals'], 100)} ({o['region_finals_n']}) "
            f"| {_of(o['at_fault_region'])} | {_of(o['collision_region'])} | - "
            f"| {_num(o['rollouts'], 1, 0)} | {_num(o['wall_s'], 1, 1)} |"
        )
    lines += _modes_md(t, methods)
    notes = []
    for m in methods:
        o = t["overall"][m]
        if "generations" not in o:
            continue
        gens, pops = o["generations"], o["population"]
        notes.append(
            f"- {m}: population {', '.join(map(str, pops))} x {', '.join(map(str, gens))} "
            f"generations per base (budget {t['budget']})"
        )
        if min(gens) < ADVSIM_GENERATIONS:
            notes.append(
                f"- {m}: fewer than {ADVSIM_GENERATIONS} generations in some cells (a budget of "
                f"{t['budget']} rollouts per base buys {min(gens)}): its cross-entropy search "
                "never refits there, its finals are one draw of random perturbations"
            )
    if not ablation:
        for lead, o in t["ordering"].items():
            what = "the same operations" if lead == "editor" else "agent edits only"
            yes = {True: "yes", False: "no"}
            notes.append(
                f"- {lead} vs {', '.join(o['against'])} ({what}): highest at-fault rate "
                f"{yes[o['highest_at_fault']]}; lowest summed JSD {yes[o['lowest_jsd']]}; "
                f"lowest L2 to IL {yes[o['lowest_l2']]}"
            )
    if ablation and t.get("ablation_ordering"):
        o = t["ablation_ordering"]
        steps = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in o["steps"].items())
        notes.append(f"- each rung finds more at-fault collisions than the last: {steps}")
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def plots(t: dict, cells: list[dict], out: Path) -> None:
    """``bars.png`` (at-fault % per block and method, 95 % Wilson interval over the bases), ``budget.png`` (at-fault
    share vs rollouts per base) and ``histograms.png`` (speed / accel / jerk of each method's
    finals against the bases, the first seed of the first planner per set)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from marl_edit.files import atomic_with

    methods = list(next(iter(t["blocks"].values()))["methods"])
    blocks = list(t["blocks"].values())
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(blocks) * len(methods) / 3), 4))
    w = 0.8 / len(methods)
    for j, m in enumerate(methods):
        xs = [i + j * w for i in range(len(blocks))]
        rows = [b["methods"][m] for b in blocks]
        ys = [(r["at_fault"]["pooled"] or 0) * 100 for r in rows]
        cis = [r["at_fault_ci"] or [0.0, 0.0] for r in rows]
        es = [  # the 95 % Wilson interval over the bases
            [max(0.0, y - lo * 100) for y, (lo, _) in zip(ys, cis, strict=True)],
            [max(0.0, hi * 100 - y) for y, (_, hi) in zip(ys, cis, strict=True)],
        ]
        ax.bar(xs, ys, w, yerr=es, capsize=3, label=m)
    ax.set_xticks([i + 0.4 - w / 2 for i in range(len(blocks))])
    ax.set_xticklabels([f"{b['set']}\n{b['planner']}" for b in blocks], fontsize=8)
    ax.set_ylabel("at-fault collisions [% of bases, 95 % CI over bases]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_with(out / "bars.png", lambda p: fig.savefig(p, format="png", dpi=110))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        curves = [b["methods"][m]["budget_curve"] for b in blocks]
        mean = [sum(v) / len(v) * 100 for v in zip(*curves, strict=True)]
        ax.plot(range(1, len(mean) + 1), mean, marker="o", label=m)
    ax.set_xlabel("planner rollouts per base")
    ax.set_ylabel("bases with an at-fault collision found [%]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_with(out / "budget.png", lambda p: fig.savefig(p, format="png", dpi=110))
    plt.close(fig)

    sets = list(dict.fromkeys(b["set"] for b in blocks))
    qs = ("speed", "accel", "jerk")
    fig, axes = plt.subplots(len(sets), 3, figsize=(12, 3 * len(sets)), squeeze=False)
    for i, s in enumerate(sets):
        first = [c for c in cells if c["set"] == s and c["histograms"]]
        for k, q in enumerate(qs):
            ax = axes[i][k]
            drawn_base = False
            for m in methods:
                cs = [c for c in first if c["method"] == m]
                if not cs:
                    continue
                h = cs[0]["histograms"][q]
                e = h["edges"]
                mids = [(a + b) / 2 for a, b in zip(e[:-1], e[1:], strict=True)]
                if not drawn_base:
                    ax.plot(mids, _norm(h["base"]), "k--", label="bases")
                    drawn_base = True
                ax.plot(mids, _norm(h["final"]), label=m)
            ax.set_title(f"{s}: {q}", fontsize=9)
            ax.set_yscale("log")
            if i == 0 and k == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_with(out / "histograms.png", lambda p: fig.savefig(p, format="png", dpi=100))
    plt.close(fig)


def _norm(h: list) -> list:
    tot = sum(h) or 1
    return [max(x / tot, 1e-6) for x in h]


def report(t: dict) -> str:
    main = t if "blocks" in t else t["ablation"]  # an ablation-only config has no main table
    lines = [
        f"eval: {len(main['blocks'])} blocks, budget {main['budget']}, {t['seconds']} s "
        f"({t['resumed_cells']} cells resumed); {t['out']}/"
        f"{'table.md' if 'blocks' in t else 'ablation.md'}"
    ]
    overall = dict(t.get("overall", {}))
    overall.update((t.get("ablation") or {}).get("overall", {}))
    for m, o in overall.items():
        af = "-" if o["at_fault"] is None else f"{o['at_fault'] * 100:.1f} %"
        lines.append(f"  {m:<13} at fault {af}, rollouts {o['rollouts']}")
    for c in t.get("stale_cells", []):
        lines.append(f"  rerun stale cell {c['cell']} (changed: {', '.join(c['changed'])})")
    return "\n".join(lines)
