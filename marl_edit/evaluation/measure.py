"""What a closed-loop drive of an edited scene shows: a drive's outcome row, the planner's drives
of the unedited bases, contact types, what a failing episode's AV hit and which edits made it
(:func:`hit_object`, :func:`failure_breakdown`), and the realism of edited scenes against their
bases (motion JSD, rule violations).

Rows are plain dicts (JSON as they are), so the chunks of a run merge exactly wherever they ran.
"""

from __future__ import annotations

import math

from marl_edit.evaluation.stats import share

BASE_CHUNK = 64
"""Scenarios driven or measured per batched call."""


def contacts(rows: list[dict]) -> dict[str, int]:
    """Contact type -> count over the collisions of valid drives."""
    from marl_edit.sim.contact import Contact

    out = {c.name.lower(): 0 for c in Contact if c != Contact.NONE}
    for r in rows:
        if r["collided"] and not r["invalid"]:
            out[r["contact"]] = out.get(r["contact"], 0) + 1
    return out


HIT_KINDS = ("region", "edited_car", "unedited_car")
"""What a failing drive's AV hit first (:func:`hit_object`)."""
EDIT_OPS = ("perturb", "add", "reconfigure", "undrivable")
"""The operations that change a scenario (Terminate does not)."""


def ops_accepted(ops: list[tuple[str, bool]]) -> dict[str, int]:
    """Accepted edits per operation of an episode's (name, accepted) list, Terminate left out;
    every name of :data:`EDIT_OPS` present (0 if unused), any other accepted name added."""
    out = dict.fromkeys(EDIT_OPS, 0)
    for name, accepted in ops:
        if accepted and name != "terminate":
            out[name] = out.get(name, 0) + 1
    return out


def changed_slots(base, final) -> tuple[list[bool], list[bool]]:
    """(agents [N], regions [R]) of two one-row scenarios: True where ``final``'s agent track
    (valid mask; xy / yaw / speed where both are valid; size and type where either is valid
    at some step) or region (valid flag; box where valid) is not ``base``'s."""
    if base.agent_valid.shape != final.agent_valid.shape or (
        base.region_valid.shape != final.region_valid.shape
    ):
        raise RuntimeError(
            f"stress: final scenario {tuple(final.agent_valid.shape)} agents / "
            f"{tuple(final.region_valid.shape)} regions does not match its base "
            f"{tuple(base.agent_valid.shape)} / {tuple(base.region_valid.shape)}"
        )
    bv, fv = base.agent_valid[0], final.agent_valid[0]  # [N, T]
    both = bv & fv
    agents = (bv != fv).any(-1)
    for name in ("agent_xy", "agent_yaw", "agent_speed"):
        diff = getattr(base, name)[0] != getattr(final, name)[0]
        diff = diff.any(-1) if diff.dim() == 3 else diff
        agents |= (diff & both).any(-1)
    present = (bv | fv).any(-1)
    agents |= present & (base.agent_size[0] != final.agent_size[0]).any(-1)
    agents |= present & (base.agent_type[0] != final.agent_type[0])
    brv, frv = base.region_valid[0], final.region_valid[0]  # [R]
    boxes = (base.region_box[0] != final.region_box[0]).any(-1)
    regions = (brv != frv) | (frv & boxes)
    return agents.tolist(), regions.tolist()


def hit_object(row: dict, base, final, log) -> dict:
    """What the AV of a failing episode (``row``: collided on a valid drive) hit first, from
    its ``collided_with`` code and the final scenario against the episode's base:

    - ``hit_kind``: ``region`` (an undrivable region, code -(1 + r)), ``edited_car`` (an agent
      whose track the accepted edits changed or added: it differs from the base's,
      :func:`changed_slots`) or ``unedited_car`` (its track as logged; in reactive traffic it
      may still react to the edited cars); None without a failure;
    - ``hit_edited``: the hit object is not as in the base (a region: added by Undrivable);
    - ``hit_ops``: the accepted operations the edit log names for it (a car: the edits whose
      slot is its slot, sorted; a region: ``["undrivable"]`` if added, the only operation that
      adds regions, the log naming no region slot), None without a failure.

    A code that names no agent or region of the final scenario is a RuntimeError: no guess."""
    from marl_edit.edits.base import Op

    none = {"hit_kind": None, "hit_edited": None, "hit_ops": None}
    if not row["collided"] or row["invalid"]:
        return none
    code = row["collided_with"]
    agents, regions = changed_slots(base, final)
    if code < 0:
        r = -code - 1
        if r >= len(regions) or not bool(final.region_valid[0, r]):
            raise RuntimeError(f"episode {row['episode']} hit region {r}, not in its scene")
        edited = regions[r]
        ops = ["undrivable"] if edited else []
        return {"hit_kind": "region", "hit_edited": edited, "hit_ops": ops}
    if not 1 <= code < len(agents) or not bool(final.agent_valid[0, code].any()):
        raise RuntimeError(f"episode {row['episode']} hit agent {code}, not in its scene")
    edited = agents[code]
    ops = sorted(
        {
            Op(r.op).name.lower() if 0 <= r.op < len(Op) else str(r.op)
            for r in log.records
            if r.accepted and r.slot == code and r.op != Op.TERMINATE
        }
    )
    kind = "edited_car" if edited else "unedited_car"
    return {"hit_kind": kind, "hit_edited": edited, "hit_ops": ops}


def failure_breakdown(rows: list[dict]) -> dict:
    """What the failing episodes of ``rows`` (collisions on valid drives; their at-fault subset
    apart) hit, how, with which accepted edits, from how many bases (``report.json``
    ``"failures"``): counts from the rows' ``hit_kind``, ``contact``, ``hit_ops``,
    ``ops_accepted`` and ``base_id``. Per subset: ``hit`` (kind -> failures, summing to
    ``episodes``), ``hit_x_contact`` (kind -> contact -> failures), ``regions_added_by_edits``,
    ``edited_car_hits_by_op`` (operation -> failures whose hit car that operation edited;
    ``none logged`` if the log names none), ``operations`` (operation -> accepted edits and the
    failures with at least one), ``no_accepted_edit``, ``bases`` (distinct base ids, the most
    failures from one and its id)."""
    from marl_edit.sim.contact import Contact

    fails = [r for r in rows if r["collided"] and not r["invalid"]]
    names = [c.name.lower() for c in Contact if c != Contact.NONE]

    def subset(eps: list[dict]) -> dict:
        n = len(eps)
        contact_names = names + sorted({e["contact"] for e in eps} - set(names))
        hit = dict.fromkeys(HIT_KINDS, 0)
        cross = {k: dict.fromkeys(contact_names, 0) for k in HIT_KINDS}
        hit_ops: dict[str, int] = {}
        for e in eps:
            kind = e["hit_kind"]
            if kind not in hit:  # not expected (a failing row has one): shown as it is
                hit[str(kind)], cross[str(kind)] = 0, dict.fromkeys(contact_names, 0)
            hit[str(kind)] += 1
            cross[str(kind)][e["contact"]] += 1
            if kind == "edited_car":
                for op in e["hit_ops"] or ["none logged"]:
                    hit_ops[op] = hit_ops.get(op, 0) + 1
        ops: dict[str, dict[str, int]] = {o: {"accepted": 0, "episodes": 0} for o in EDIT_OPS}
        for e in eps:
            for op, c in e["ops_accepted"].items():
                o = ops.setdefault(op, {"accepted": 0, "episodes": 0})
                o["accepted"] += c
                o["episodes"] += c > 0
        per_base: dict[str, int] = {}
        for e in eps:
            per_base[e["base_id"]] = per_base.get(e["base_id"], 0) + 1
        top = min(per_base.items(), key=lambda kv: (-kv[1], kv[0]), default=(None, 0))
        return {
            "episodes": n,
            "hit": hit,
            "hit_share": {k: share(v, n) for k, v in hit.items()},
            "hit_x_contact": cross,
            "regions_added_by_edits": sum(
                bool(e["hit_edited"]) for e in eps if e["hit_kind"] == "region"
            ),
            "edited_car_hits_by_op": dict(sorted(hit_ops.items())),
            "operations": ops,
            "no_accepted_edit": sum(not any(e["ops_accepted"].values()) for e in eps),
            "bases": {
                "distinct": len(per_base),
                "max_failures_per_base": top[1],
                "max_base_id": top[0],  # ties: the first id in sort order
            },
        }

    return {
        "definition": "failing episode = a collision on a valid drive; at_fault = its subset "
        "with the AV at fault",
        "all": subset(fails),
        "at_fault": subset([e for e in fails if e["at_fault"]]),
    }


def drive_row(out, k: int, dt: float) -> dict:
    """Outcome of row ``k`` of a :class:`~marl_edit.sim.rollout.Rollout` (``clipped_actions``:
    the steps whose continuous action was clipped to the vehicle bounds)."""
    from marl_edit.sim.contact import Contact

    invalid = bool(out.invalid[k])
    first = int(out.first_collision[k])
    collided = first >= 0 and not invalid
    return {
        "collided": collided,
        "at_fault": collided and bool(out.at_fault[k]),
        "invalid": invalid,
        "first_collision": first,
        "collided_with": int(out.collided_with[k]),
        "contact": Contact(int(out.contact[k])).name.lower(),
        "time_to_collision_s": round((first + 1) * dt, 6) if first >= 0 else None,
        "clipped_actions": int(out.clipped_actions[k]),
    }


def base_drives(pool, planner, traffic) -> list[dict]:
    """The planner's unedited drive of every base scenario of ``pool`` (batched), one row each."""
    import torch

    from marl_edit.sim.rollout import rollout

    rows = []
    sc = pool.scenarios
    for s in range(0, pool.size, BASE_CHUNK):
        idx = torch.arange(s, min(s + BASE_CHUNK, pool.size), device=sc.agent_xy.device)
        with torch.no_grad():
            out = rollout(sc.index(idx), planner, traffic=traffic)
        rows += [drive_row(out, k, sc.dt) for k in range(idx.numel())]
    return rows


def vehicle_tracks(sc):
    """(xy [B, N-1, T, 2], valid [B, N-1, T]) of the vehicles other than the AV."""
    from marl_edit.scenario import AgentType

    veh = sc.agent_type <= int(AgentType.MOTORCYCLE)
    return sc.agent_xy[:, 1:].double(), (sc.agent_valid & veh[..., None])[:, 1:]


def realism(base, finals, undrivable=None) -> dict:
    """Speed / accel / jerk JSD [bits] of the finals' other vehicles against the bases' (edges
    fitted on the bases), and rule-violation rates (share of agents and of undrivable regions
    breaking each rule at least once) of both. ``undrivable``: the env's
    :class:`~marl_edit.edits.undrivable.UndrivableConfig`, whose gates are the region rules
    (its limits, and whether the traffic reacts to regions); None: the defaults, replay."""
    from marl_edit.geometry.motion import smoothed_motion
    from marl_edit.metrics import rule_violation_rate
    from marl_edit.metrics.histogram import motion_edges_of, motion_jsd_of

    out: dict = {"jsd": None, "rule_violations": None}
    if finals is None:
        return out
    bxy, bvalid = vehicle_tracks(base)
    fxy, fvalid = vehicle_tracks(finals)
    try:  # motion_jsd on edges fitted on the bases, the bases' motion smoothed once
        kin = smoothed_motion(bxy, bvalid, base.dt)
        edges = motion_edges_of(kin, fitted_on="stress base scenarios")
        jsd = motion_jsd_of(kin, smoothed_motion(fxy, fvalid, base.dt), edges)
        out["jsd"] = {k: round(v, 6) for k, v in jsd.items()}
    except ValueError as e:  # too few valid samples (tiny pools)
        out["jsd_error"] = str(e)

    region_kw = {}
    if undrivable is not None:
        region_kw = {
            "regions": undrivable.rules(),
            "reacts_to_regions": bool(undrivable.reacting_traffic),
        }

    def violations(sc) -> dict:
        tot = None
        for s in range(0, sc.batch_size, BASE_CHUNK):
            r = rule_violation_rate(
                sc.index(list(range(s, min(s + BASE_CHUNK, sc.batch_size)))), **region_kw
            )
            tot = r if tot is None else {k: tot[k] + r[k] for k in r}
        return {
            k: (None if math.isnan(v.agent_rate) else round(v.agent_rate, 6))
            for k, v in tot.items()
        }

    out["rule_violations"] = {"base": violations(base), "stressed": violations(finals)}
    return out


def _nanmean(x) -> float | None:
    import torch

    x = x[torch.isfinite(x)]
    return float(x.mean()) if x.numel() else None


def edited_agents_l2(il_model, bases, final, every_vehicle: bool = False):
    """Per row, the mean over its edited vehicles (a future or a validity that differs from
    the base's; added ones) of their L2 to the IL model's plan for them
    (:func:`~marl_edit.planners.imitation.agent_l2_to_il`); NaN for a row with none.
    ``every_vehicle``: every vehicle valid at now but the AV (the bases' own traffic). [B]."""
    import torch

    from marl_edit.planners.imitation import agent_l2_to_il
    from marl_edit.scenario import AgentType

    t0 = int(final.t_now)
    B = final.batch_size
    vf = final.agent_valid
    if every_vehicle:
        pick = vf[:, :, t0].clone()
    else:
        vb = bases.agent_valid.to(vf.device)
        moved = (final.agent_xy - bases.agent_xy.to(final.agent_xy)).norm(dim=-1) > 1e-3
        pick = ((vb != vf) | (moved & vf))[:, :, t0 + 1 :].any(-1) & vf[:, :, t0]
    pick &= AgentType.vehicle_mask(final.agent_type)
    pick[:, 0] = False
    rows, agents = pick.nonzero(as_tuple=True)
    out = torch.full((B,), math.nan, dtype=torch.float64)
    if rows.numel() == 0:
        return out
    per = agent_l2_to_il(il_model, final.index(rows), agents)
    fin = torch.isfinite(per)
    rows = rows.cpu()[fin]
    s = torch.zeros(B, dtype=torch.float64).index_add_(0, rows, per[fin])
    n = torch.zeros(B, dtype=torch.float64).index_add_(0, rows, torch.ones_like(per[fin]))
    return torch.where(n > 0, s / n.clamp(min=1), out)


def measure_cell(bases, res, il_model, undrivable=None) -> dict:
    """The cell's numbers (module docstring) from its bases and a SearchResult."""

    import torch

    from marl_edit.evaluation.measure import realism, vehicle_tracks
    from marl_edit.evaluation.stats import Rate
    from marl_edit.metrics import fit_motion_edges, l2_to_reference, motion_histograms
    from marl_edit.planners.imitation import reference_trajectory
    from marl_edit.sim import rules

    final, drive = res.final, res.drive
    B = final.batch_size
    infeasible = (
        rules.kinematic_infeasibility(final).any & ~rules.kinematic_infeasibility(bases).any
    ).any(-1)
    invalid = drive.invalid.cpu()
    infeasible = infeasible.cpu()
    keep = ~invalid & ~infeasible
    collided = drive.collided.cpu() & keep
    at_fault = drive.collided_at_fault.cpu() & keep
    ref, ok = reference_trajectory(il_model, final)
    H = min(ref.shape[1], drive.ego.shape[1] - 1)
    l2, l2_ok = l2_to_reference(drive.ego[:, 1 : H + 1, :2].to(ref), ref[:, :H], ok[:, :H])
    l2_ok = l2_ok.cpu() & ~invalid
    l2_edit = edited_agents_l2(il_model, bases, final)  # [B], NaN where nothing was edited
    l2_base = edited_agents_l2(il_model, bases, bases, every_vehicle=True)
    real = realism(bases, final, undrivable)  # the region rules: the env's Undrivable gates
    hist = None
    try:
        bxy, bvalid = vehicle_tracks(bases)
        edges = fit_motion_edges(bxy, bvalid, bases.dt, fitted_on="eval base scenarios")
        fxy, fvalid = vehicle_tracks(final)
        hb = motion_histograms(bxy, bvalid, bases.dt, edges)
        hf = motion_histograms(fxy, fvalid, bases.dt, edges)
        hist = {
            q: {"edges": edges.edges[q].tolist(), "base": hb[q].tolist(), "final": hf[q].tolist()}
            for q in hf
        }
    except ValueError:  # too few valid samples (tiny pools)
        pass
    n_col, n_fault = int(collided.sum()), int(at_fault.sum())
    region_final = final.region_valid.any(-1).cpu()
    hit_region = drive.collided_with.cpu() < 0  # the first hit is region -(1 + r)
    n_region = int(region_final.sum())
    n_fault_region = int((at_fault & hit_region).sum())
    n_col_region = int((collided & hit_region).sum())
    viol = (real.get("rule_violations") or {}).get("stressed") or {}
    return {
        "bases": B,
        "collision": n_col / B,
        "collision_n": n_col,
        "collision_ci": Rate(n_col, B).ci95_rounded(),
        "collision_per_base": collided.int().tolist(),
        "at_fault": n_fault / B,
        "at_fault_n": n_fault,
        "at_fault_ci": Rate(n_fault, B).ci95_rounded(),
        "at_fault_per_base": at_fault.int().tolist(),
        "region_finals": n_region / B,
        "region_finals_n": n_region,
        "at_fault_region": n_fault_region / n_fault if n_fault else None,
        "at_fault_region_n": n_fault_region,
        "collision_region": n_col_region / n_col if n_col else None,
        "collision_region_n": n_col_region,
        "infeasible": int(infeasible.sum()),
        "invalid": int(invalid.sum()),
        "l2_il": _nanmean(l2_edit[keep]),
        "l2_il_rows": int(torch.isfinite(l2_edit[keep]).sum()),
        "l2_il_base": _nanmean(l2_base),
        "l2_av_il": float(l2.double()[l2_ok].mean()) if l2_ok.any() else None,
        "jsd": real.get("jsd"),
        "violations": viol.get("any"),
        "rollouts": int(res.rollouts.sum()),
        "budget_curve": res.best_so_far.cpu().double().mean(0).tolist(),
        "histograms": hist,
    }
