"""Duplicate failures merged: clusters over what an engineer would call "the same failure".

A failure's key (:func:`key`) is:

- its mode (:class:`~marl_edit.sim.modes.Mode`) and whether the AV is at fault;
- the kind of party hit: ``region``, or the agent's type (``car``, ``truck``, ``static``, ...);
- where the party was at t_now relative to the AV (:func:`~marl_edit.env.novelty.where_bin`:
  ahead / beside / behind and its lane offset);
- the AV's speed band at t_now (:func:`~marl_edit.env.novelty.speed_band`);
- the counterfactual signature (:mod:`.counterfactual`): still fails without the party, with
  harder braking, kept in lane (``y`` / ``n`` / ``-`` not applicable).

Failures with equal keys form one cluster; its representative is the member with the fewest
minimal edits (then the first). Diversity: distinct clusters, the fewest clusters that hold
80 % of the failures, and the entropy of the mode shares in bits.
"""

from __future__ import annotations

import math
from collections import Counter

from marl_edit.env.novelty import speed_band, where_bin

COVER = 0.8
"""The share of failures the ``cover`` figure counts clusters for."""


def _flag(v) -> str:
    return "-" if v is None else ("y" if v else "n")


def key(row: dict) -> tuple:
    """The cluster key of one analysed failure (module docstring)."""
    party = row["party"]
    kind = "region" if party["kind"] == "region" else party.get("type", party["kind"])
    pose = row.get("pose_now")
    where = "none" if pose is None else where_bin(*pose)
    cf = row.get("counterfactuals", {})
    signature = "".join(
        _flag(cf.get(k)) for k in ("without_party", "harder_braking", "lane_keeping")
    )
    return (
        row["mode"],
        "at fault" if row["at_fault"] else "not at fault",
        kind,
        where,
        speed_band(row.get("av_speed_now", 0.0)),
        signature,
    )


def clusters(rows: list[dict]) -> list[dict]:
    """The clusters of ``rows`` (analysed failures), largest first: key, count, members and
    the representative."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(key(r), []).append(r)
    out = []
    for k, members in sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        rep = min(members, key=lambda r: (len(r["minimal"]), r["scenario"]))
        out.append(
            {
                "key": dict(
                    zip(
                        ("mode", "fault", "party", "where", "av_speed", "counterfactual"),
                        k,
                        strict=True,
                    )
                ),
                "count": len(members),
                "members": [r["scenario"] for r in members],
                "representative": rep["scenario"],
            }
        )
    return out


def diversity(rows: list[dict], groups: list[dict]) -> dict:
    """Distinct clusters, clusters holding ``COVER`` of the failures, mode entropy [bits]."""
    n = len(rows)
    cover, held = 0, 0
    for g in groups:  # largest first
        if held >= COVER * n:
            break
        held += g["count"]
        cover += 1
    modes = Counter(r["mode"] for r in rows)
    entropy = -sum(k / n * math.log2(k / n) for k in modes.values()) if n else 0.0
    return {
        "failures": n,
        "clusters": len(groups),
        "clusters_for_80_percent": cover,
        "modes": len(modes),
        "mode_entropy_bits": round(entropy + 0.0, 4),
    }
