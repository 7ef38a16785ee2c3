"""Duplicate failures merged: clusters over what an engineer would call "the same failure".

A failure's key (:func:`key`) is:

- its mode (:class:`~.modes.Mode`) and whether the AV is at fault;
- the kind of party hit: ``region``, or the agent's type (``car``, ``truck``, ``static``, ...);
- where the party was at t_now relative to the AV: ``ahead`` / ``beside`` / ``behind``
  (more than ``BESIDE_M`` ahead or behind, else beside) and its lane offset, the lateral offset
  over ``LANE_M`` rounded to a whole lane (-2..2: left to right);
- the AV's speed band at t_now (``SPEED_BANDS`` edges, m/s);
- the counterfactual signature (:mod:`.counterfactual`): still fails without the party, with
  harder braking, kept in lane (``y`` / ``n`` / ``-`` not applicable).

Failures with equal keys form one cluster; its representative is the member with the fewest
minimal edits (then the first). Diversity: distinct clusters, the fewest clusters that hold
80 % of the failures, and the entropy of the mode shares in bits.
"""

from __future__ import annotations

import math
from collections import Counter

BESIDE_M = 5.0
"""Within this distance ahead or behind the AV at t_now the party is beside it [m]."""
LANE_M = 4.0
"""Lateral offset of one lane [m] (highway-env's lane width)."""
SPEED_BANDS = (10.0, 20.0, 30.0)
"""Edges of the AV's speed bands at t_now [m/s]."""
COVER = 0.8
"""The share of failures the ``cover`` figure counts clusters for."""


def _flag(v) -> str:
    return "-" if v is None else ("y" if v else "n")


def speed_band(v: float) -> str:
    lo = 0.0
    for edge in SPEED_BANDS:
        if v < edge:
            return f"{lo:g}-{edge:g} m/s"
        lo = edge
    return f">= {lo:g} m/s"


def key(row: dict) -> tuple:
    """The cluster key of one analysed failure (module docstring)."""
    party = row["party"]
    kind = "region" if party["kind"] == "region" else party.get("type", party["kind"])
    pose = row.get("pose_now")
    if pose is None:
        where = "none"
    else:
        ahead, right = pose
        side = "ahead" if ahead > BESIDE_M else ("behind" if ahead < -BESIDE_M else "beside")
        lane = max(-2, min(2, round(right / LANE_M)))
        where = f"{side}, lane {lane:+d}"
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
