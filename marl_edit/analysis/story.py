"""A failure's story in plain text: what happened, who did it, which edits it takes (each
told by its effect, :mod:`.effects`)."""

from __future__ import annotations

from marl_edit.sim.contact import LANE_CHANGE_YAW, SIDE_SPEED
from marl_edit.sim.modes import Mode


def _edit_line(i: int, e: dict) -> str:
    if e["op"] == "undrivable":
        if "region" not in e:
            return f"edit {i}: undrivable region"
        (ln, wd), (ah, rt) = e["size_m"], e["at_m"]
        return (
            f"edit {i}: undrivable region {e['region']}, {ln} x {wd} m, {ah:+.1f} m ahead and "
            f"{rt:+.1f} m to the right of the AV at t_now"
        )
    ah, rt = e["at_m"]
    v0, v1 = e["speed_now_mps"]
    what = "added agent" if e["added"] else f"{e['op']} of agent"
    shift = "" if e["max_shift_m"] is None else f", track moved up to {e['max_shift_m']:.1f} m"
    m0, m1 = e.get("min_future_speed_mps", [None, None])
    if e["added"]:
        speed = f"speed at t_now {v1:.1f} m/s"
    else:
        speed = f"speed at t_now {v0:.1f} -> {v1:.1f} m/s"
    if m1 is not None:
        speed += (
            f", lowest later {m1:.1f} m/s"
            if m0 is None
            else f", lowest later {m0:.1f} -> {m1:.1f} m/s"
        )
    return (
        f"edit {i}: {what} {e['agent']} ({speed}{shift}), starting {ah:+.1f} m ahead and "
        f"{rt:+.1f} m to the right of the AV"
    )


def fault_reason(row: dict) -> str:
    """Why the AV is (not) at fault, by the contact rules of :mod:`marl_edit.sim.contact`
    (read at the contact: its side, the AV's heading to its lane, its lateral speed)."""
    ev, contact = row["evidence"], row.get("contact", "")
    if row["at_fault"]:
        if ev["static"]:
            return "at fault: it drove into a static obstacle"
        if contact == "front":
            return "at fault: a front contact (it ran into the other)"
        if contact == "rear":
            return (
                "at fault: a rear contact while it reversed or was changing lanes (heading more "
                f"than {LANE_CHANGE_YAW} rad off its lane)"
            )
        return (
            f"at fault: a side contact with the AV moving sideways towards the other at more "
            f"than {SIDE_SPEED} m/s"
        )
    if contact == "rear":
        return (
            "not at fault: hit from behind while it drove forward with its heading within "
            f"{LANE_CHANGE_YAW} rad of its lane"
        )
    return (
        f"not at fault: a side contact, the AV not moving sideways towards the other at more "
        f"than {SIDE_SPEED} m/s at that moment"
    )


def story(row: dict, effects: dict[int, dict] | None = None) -> str:
    """The plain-text story of one analysed failure (an :func:`~.suite.analyze_suite` row)."""
    ev = row["evidence"]
    mode = Mode.of_label(row["mode"])
    party = row["party"]
    who = (
        f"undrivable region {party['index']}"
        if party["kind"] == "region"
        else f"agent {party['index']} ({party.get('type', 'agent')})"
    )
    t = ev["contact_step"] * row.get("dt", 0.1)
    lines = [
        f"{row['scenario']}: {mode.label} - {mode.description}.",
        f"At {t:.1f} s after t_now the AV (at {ev['av_speed']:.1f} m/s) hit {who}"
        + ("" if ev["static"] else f", moving at {ev['party_speed']:.1f} m/s")
        + f"; the AV had moved {ev['av_lateral']:.1f} m sideways in the last 3 s, the other "
        f"{ev['party_lateral']:.1f} m (the gap between them closed {ev['lateral_closing']:.1f} m"
        f" sideways), heading difference {ev['yaw_at_contact']:.2f} rad.",
        f"The AV is {fault_reason(row)}.",
    ]
    made = party.get("made_by", [])
    lines.append(
        f"Primary adversary: {who}, "
        + (f"made what it is by edits {made}." if made else "not edited (as logged).")
    )
    n = len(row["applied"])
    lines.append(
        f"Edits: {n} applied; necessary (the failure is lost without it): "
        f"{row['necessary'] or 'none alone'}; the smallest sub-log that fails the same way: "
        f"{row['minimal']} ({len(row['minimal'])} of {n})."
    )
    effects = effects if effects is not None else row.get("edit_effects", {})
    for i in row["minimal"]:
        e = effects.get(i, effects.get(str(i)))
        if e is not None:
            lines.append("  " + _edit_line(i, e))
    cf = row.get("counterfactuals", {})
    told = {
        "without_party": f"without {who}",
        "harder_braking": "with the planner braking twice as hard",
        "lane_keeping": "with the AV kept in its lane",
    }
    said = [
        f"{text}: {'still fails' if cf[k] else 'no failure'}"
        for k, text in told.items()
        if cf.get(k) is not None
    ]
    if said:
        lines.append("Counterfactuals: " + "; ".join(said) + ".")
    lines.append(
        f"Cost: {row['drives']} drives of its scenes, in {row['rollout_calls']} batched planner "
        "rollouts shared with the suite's other failures."
    )
    return "\n".join(lines)
