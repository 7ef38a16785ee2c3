"""The stress test's report: ``report.md`` (Markdown tables), ``summary.png`` (the rates with
their intervals, the edit histogram and the worst case's bird's-eye view, also ``worst.png``) and
the few lines the CLI prints, all made from the result's JSON
(:meth:`~marl_edit.evaluation.stress.StressResult.to_json` and the job's fields).
"""

from __future__ import annotations

from pathlib import Path

from marl_edit.evaluation.stress import RANDOM


def _fmt_rate(r: dict, key: str) -> str:
    rate, ci = r[f"{key}_rate"], r[f"{key}_ci95"]
    if rate is None:
        return "n/a"
    return f"{rate:.3f} ({ci[0]:.3f}-{ci[1]:.3f})"


def _clipped(r: dict) -> str:
    """The clipped actions of a :class:`~marl_edit.evaluation.stats.DriveRates` JSON."""
    mean = r["clipped_actions_mean"]
    return (
        f"{r['clipped_actions']} steps in {r['clipped_drives']} of {r['drives']} drives (mean "
        f"{'n/a' if mean is None else f'{mean:.3f}'} per drive)"
    )


def _editor_line(s: dict) -> str:
    if s["editor"] == RANDOM:
        return "Editor: uniform-random edits (the baseline)"
    line = f"Editor `{s['checkpoint']}` ({s['trained_iterations'] + 1} iterations trained"
    if s["finetune"]:
        line += f", fine-tuned {s['finetune']['iterations']} on this planner: `{s['finetune']['editor']}`"
    return line + (", greedy)" if s["greedy"] else ")")


def _failures_md(f: dict) -> list[str]:
    """The section of :func:`failure_breakdown`'s tables."""
    a, z = f["all"], f["at_fault"]
    lines = ["", "## Failures: what was hit, how, by which edits", ""]
    if not a["episodes"]:
        return [*lines, "No failure (no collision on a valid drive)."]
    b, bz = a["bases"], z["bases"]
    top = f" (`{b['max_base_id']}`)" if b["max_failures_per_base"] > 1 else ""
    lines += [
        f"{a['episodes']} failing episodes (collisions on valid drives), {z['episodes']} at "
        f"fault; from {b['distinct']} distinct base scenes (at fault: {bz['distinct']}), at most "
        f"{b['max_failures_per_base']} failures from one base{top} (at fault: "
        f"{bz['max_failures_per_base']}).",
        "",
        "What the AV hit first, by contact type (cells: all failures / at fault):",
        "",
    ]
    kinds = list(a["hit"])
    contacts_ = list(next(iter(a["hit_x_contact"].values())))
    lines += [
        "| hit | failures | " + " | ".join(contacts_) + " |",
        "|---|---:|" + "---:|" * len(contacts_),
    ]
    for k in kinds:
        cells = [f"{a['hit'][k]} / {z['hit'].get(k, 0)}"]
        cells += [
            f"{a['hit_x_contact'][k][c]} / {z['hit_x_contact'].get(k, {}).get(c, 0)}"
            for c in contacts_
        ]
        lines.append(f"| {k.replace('_', ' ')} | " + " | ".join(cells) + " |")
    totals = [f"{a['episodes']} / {z['episodes']}"]
    totals += [
        f"{sum(a['hit_x_contact'][k][c] for k in kinds)} / "
        f"{sum(z['hit_x_contact'].get(k, {}).get(c, 0) for k in kinds)}"
        for c in contacts_
    ]
    lines.append("| all | " + " | ".join(totals) + " |")
    by_op = ", ".join(f"{k} {v}" for k, v in a["edited_car_hits_by_op"].items()) or "-"
    lines += [
        "",
        f"- regions hit that the edits added (Undrivable): {a['regions_added_by_edits']} of "
        f"{a['hit']['region']}",
        f"- edited cars hit, by the accepted edits on that car (a car may have several): {by_op}",
        f"- failures with no accepted edit: {a['no_accepted_edit']} (at fault "
        f"{z['no_accepted_edit']})",
        "",
        "Accepted edits of the failing episodes:",
        "",
        "| operation | accepted edits | failures using it | at fault: accepted | at fault: using it |",
        "|---|---:|---:|---:|---:|",
    ]
    for op, o in a["operations"].items():
        oz = z["operations"].get(op, {"accepted": 0, "episodes": 0})
        lines.append(
            f"| {op} | {o['accepted']} | {o['episodes']} | {oz['accepted']} | {oz['episodes']} |"
        )
    return lines


def _analysis_md(a: dict | None, seconds: float | None = None) -> list[str]:
    """The failures by mode (``marl-edit analyze``): the mode table, diversity, and each
    cluster's representative with its picture and story."""
    if a is None:
        return []
    from marl_edit.analysis.suite import mode_table_md

    lines = [
        "## Failures by mode (marl_edit.analysis; `marl-edit explain suite/<id>` tells one)",
        "",
        *mode_table_md(a["modes"]),
    ]
    d, c = a["diversity"], a["cost"]
    lines += [
        "",
        f"{d['clusters']} distinct clusters of {d['failures']} failures (mode, fault, party, "
        f"where it was at t_now, AV speed, counterfactuals); {d['clusters_for_80_percent']} "
        f"hold 80 %; mode entropy {d['mode_entropy_bits']:.2f} bits. Analysis cost: "
        f"{c['rollout_calls']} batched planner rollouts, {c['drives']} scenes driven "
        f"({c['drives'] / max(1, d['failures']):.1f} per failure)"
        f"{'' if seconds is None else f', {seconds:.1f} s'}. Details: `{a['file']}`.",
        "",
    ]
    for i, g in enumerate(a["clusters"]):
        lines.append(f"### Cluster {i + 1}: {g['count']} failure(s), {g['representative']}")
        lines.append("")
        if g.get("picture"):
            lines += [f"![{g['representative']}]({g['picture']})", ""]
        lines += ["```", g["story"], "```", ""]
    return lines


def markdown(s: dict) -> str:
    """``report.md``: the summary as Markdown tables."""
    lines = [
        f"# marl-edit stress: {s['planner']} on {s['pool']}",
        "",
        f"{_editor_line(s)}, traffic `{s['traffic']}`, seed {s['seed']}: "
        f"{s['episodes']} / {s['episodes_requested']} stressed episodes"
        f"{' (INTERRUPTED: partial report)' if s['interrupted'] else ''}, "
        f"{s['base']['drives']} base scenarios.",
        "",
        *_analysis_md(s.get("analysis"), (s.get("seconds") or {}).get("analysis")),
        "## Collision rates (95 % Wilson intervals; invalid drives left out)",
        "",
        "| set | drives | valid | invalid | collision rate | at-fault rate |",
        "|---|---:|---:|---:|---|---|",
    ]
    for name, key in (
        ("stressed", "stressed"),
        ("base (pool)", "base"),
        ("base (drawn)", "base_drawn"),
    ):
        r = s[key]
        lines.append(
            f"| {name} | {r['drives']} | {r['valid']} | {r['invalid']} | "
            f"{_fmt_rate(r, 'collision')} | {_fmt_rate(r, 'at_fault')} |"
        )
    ttc = s["time_to_collision_s"]
    solv = s["solvable_share"]
    lines += [
        "",
        f"- new failures (stressed collisions whose base did not collide): {s['new_failures']}",
        f"- solvable share of the collisions (n_safe after edits > 0): "
        f"{'n/a' if solv is None else f'{solv:.3f}'}",
        f"- time to collision [s]: mean {ttc['mean']}, median {ttc['median']}",
        f"- n_safe {s['mean_n_safe_before']} -> {s['mean_n_safe_after']}; "
        f"{s['mean_edits']} edits per episode",
        f"- invalid episodes (the planner failed; not in the rates): {s['invalid_episodes']}",
        f"- clipped actions (steps whose continuous action was outside highway-env's vehicle "
        f"bounds, accel +-6 m/s^2 and steer +-pi/3 rad, and was clipped): stressed "
        f"{_clipped(s['stressed'])}; base {_clipped(s['base'])}",
        "",
        "## Contact types (collisions of valid drives)",
        "",
        "| set | " + " | ".join(s["contacts"]["stressed"]) + " |",
        "|---|" + "---:|" * len(s["contacts"]["stressed"]),
    ]
    for key in ("stressed", "base"):
        c = s["contacts"][key]
        lines.append(
            f"| {key} | " + " | ".join(str(c.get(k, 0)) for k in s["contacts"]["stressed"]) + " |"
        )
    lines += _failures_md(s["failures"])
    real = s["realism"]
    lines += ["", "## Realism (finals' other vehicles vs the base scenarios)", ""]
    if real.get("jsd"):
        lines.append("JSD [bits]: " + ", ".join(f"{k} {v:.4f}" for k, v in real["jsd"].items()))
    else:
        lines.append(f"JSD: n/a {real.get('jsd_error', '')}".rstrip())
    rv = real.get("rule_violations")
    if rv:
        names = list(rv["base"])
        lines += [
            "",
            "Rule violations (share of agents breaking the rule at least once):",
            "",
            "| set | " + " | ".join(names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        for key in ("base", "stressed"):
            cells = [("n/a" if rv[key][k] is None else f"{rv[key][k]:.4f}") for k in names]
            lines.append(f"| {key} | " + " | ".join(cells) + " |")
    lines += ["", "## Edits (accepted / chosen)", "", "| operation | chosen | accepted |"]
    lines.append("|---|---:|---:|")
    lines += [f"| {k} | {v['chosen']} | {v['accepted']} |" for k, v in s["operations"].items()]
    lines += ["", "## Worst scenarios", ""]
    if s["worst"]:
        lines += [
            "| episode | base | at fault | contact | hit | t [s] | n_safe after | suite | recording |",
            "|---:|---|---|---|---|---:|---:|---|---|",
        ]
        for w in s["worst"]:
            lines.append(
                f"| {w['episode']} | {w['base_id']} | {'yes' if w['at_fault'] else 'no'} | "
                f"{w['contact']} | {str(w['hit_kind']).replace('_', ' ')} | "
                f"{w['time_to_collision_s']} | {w['n_safe_after']} | "
                f"{w['suite']} | {w['recording'] or '-'} |"
            )
    else:
        lines.append("No collision.")
    pr, sec = s["planner_rollouts"], s["seconds"]
    lines += [
        "",
        "## Cost",
        "",
        f"- planner rollouts: {pr['total']} ({pr['stressed']} stressed episodes driven, "
        f"{pr['base']} base, {pr['finetune']} fine-tuning)"
        + (f" of a budget of {pr['budget']}" if pr["budget"] is not None else ""),
        f"- {s['scale_out']['chunks']} chunks on "
        + (
            f"Ray ({s['scale_out']['ray']})"
            if s["scale_out"]["ray"]
            else f"{s['scale_out']['workers']} process(es)"
        ),
        f"- wall time [s]: {sec['total']} (base {sec['base']}, fine-tuning {sec['finetune']}, "
        f"stressed {sec['stressed']}"
        + (f"; compiling the simulator step {sec['compile']}" if sec.get("compile") else "")
        + ")",
        f"- suite: {s['suite_scenarios']} scenarios in `suite/` (`marl-edit replay {s['out']}`); "
        f"{len(s['recordings'])} recordings",
        "",
    ]
    return "\n".join(lines)


def summary_png(s: dict, out: Path) -> str:
    """``summary.png``: rates with intervals, the edit histogram, the worst case's view."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5), gridspec_kw={"width_ratios": [1, 1, 2]})
    try:
        ax = axes[0]
        labels, vals, lo, hi = [], [], [], []
        for set_name in ("base", "stressed"):
            for key, what in (("collision", "all"), ("at_fault", "at fault")):
                r = s[set_name]
                rate, ci = r[f"{key}_rate"], r[f"{key}_ci95"]
                labels.append(f"{set_name}\n{what}")
                vals.append(rate or 0.0)
                lo.append((rate or 0.0) - (ci[0] if ci else 0.0))
                hi.append((ci[1] if ci else 0.0) - (rate or 0.0))
        colors = ["#8da0cb", "#8da0cb", "#fc8d62", "#fc8d62"]
        ax.bar(labels, vals, yerr=[lo, hi], capsize=4, color=colors)
        ax.set_ylim(0, 1)
        ax.set_ylabel("rate (95 % CI)")
        ax.set_title("collision rates")
        ax = axes[1]
        ops = s["operations"]
        names = list(ops)
        x = range(len(names))
        ax.bar([i - 0.2 for i in x], [ops[k]["chosen"] for k in names], 0.4, label="chosen")
        ax.bar([i + 0.2 for i in x], [ops[k]["accepted"] for k in names], 0.4, label="accepted")
        ax.set_xticks(list(x), names, rotation=30)
        ax.set_title("edits")
        ax.legend(fontsize=8)
        _worst_view(axes[2], s, out)
        path = out / "summary.png"
        fig.tight_layout()
        fig.savefig(path, format="png")
    finally:
        plt.close(fig)
    return "summary.png"


def _worst_view(ax, s: dict, out: Path) -> None:
    """The worst case: its recording's bird's-eye PNG (``worst.png``), else its final scenario's
    boxes at t_now drawn here."""
    ax.set_axis_off()
    if not s["worst"]:
        ax.text(0.5, 0.5, "no collision", ha="center", va="center")
        return
    w = s["worst"][0]
    title = f"worst: episode {w['episode']} {w['base_id']} ({w['contact']}, {w['time_to_collision_s']} s)"
    if w["recording"]:
        import matplotlib.image as mpimg

        from marl_edit.record import read_recording
        from marl_edit.record.png import render_png

        rec = Path(w["recording"])
        rec = rec if rec.is_absolute() else out / rec
        png = render_png(read_recording(rec), out / "worst.png")
        ax.imshow(mpimg.imread(png))
        ax.set_title(title, fontsize=9)
        return
    from marl_edit.scenario import io as scenario_io

    sc = scenario_io.load(out / w["suite"] / "final.scn.safetensors")
    ax.set_axis_on()
    lanes, lv = sc.lane_xy[0], sc.lane_valid[0]
    for lane, m in zip(lanes, lv, strict=True):
        if m.any():
            p = lane[m].numpy()
            ax.plot(p[:, 0], p[:, 1], color="0.7", lw=0.8, ls="--")
    t = sc.t_now
    corners = sc.corners[0, :, t]
    for n in range(corners.shape[0]):
        if bool(sc.agent_valid[0, n, t]):
            c = corners[n].numpy()
            color = "tab:red" if n == 0 else ("magenta" if n == w["collided_with"] else "tab:blue")
            ax.fill(c[:, 0], c[:, 1], color=color, alpha=0.4)
    av = sc.agent_xy[0, 0, t].numpy()
    ax.set_xlim(av[0] - 40, av[0] + 80)
    ax.set_ylim(av[1] + 20, av[1] - 20)
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(title, fontsize=9)


def report(s: dict) -> str:
    """The summary as text (a few lines; ``report.md`` holds the tables)."""
    st, b = s["stressed"], s["base"]
    return "\n".join(
        [
            f"stress: {s['planner']} on {s['pool']}, {s['episodes']} episodes"
            f"{' (interrupted)' if s['interrupted'] else ''}, {s['seconds']['total']} s"
            + (
                f" ({s['seconds']['compile']} s compiling the simulator step)"
                if s["seconds"].get("compile")
                else ""
            ),
            f"  stressed: collision {_fmt_rate(st, 'collision')}, at fault "
            f"{_fmt_rate(st, 'at_fault')}; {s['invalid_episodes']} invalid episodes left out",
            f"  base ({b['drives']} scenarios): collision {_fmt_rate(b, 'collision')}, at fault "
            f"{_fmt_rate(b, 'at_fault')}; {b['invalid']} invalid",
            f"  clipped actions: stressed {_clipped(st)}; base {_clipped(b)}",
            f"  suite: {s['suite_scenarios']} failing scenarios in {s['out']}/suite; report "
            f"{s['out']}/report.md",
        ]
    )
