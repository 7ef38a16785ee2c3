"""One failure taken apart: its mode, the party hit and the edits that made it, the edits it
needs, and the smallest sub-log that still fails the same way.

Given a suite scenario's base, edit log and planner (:func:`analyze`):

- **mode**: the final scene re-driven closed loop and classified (:func:`.modes.classify`);
- **primary adversary**: the party the AV hit first, and the applied edits that changed it
  (its agent slot's rows, or the region's): read off the log's replay, no drive;
- **necessary edits**: the log replayed without each applied edit in turn and re-driven; an edit
  is necessary where its removal loses the failure (no collision of the same mode with the
  same fault: an at-fault failure stays at fault);
- **minimal log**: delta debugging (Zeller and Hildebrandt's ``ddmin``, 2002) over the applied
  edits finds a 1-minimal sub-log that still fails the same way (removing any one of its edits
  loses it). The minimal log is re-recorded as it applies (the records' acceptance, reasons and
  slots are those of the sub-log's own replay), so it replays bit for bit like any edit log.

Sub-logs are applied in batches (:func:`replay_subsets`: one scene row per sub-log, one
``apply_edit`` call per edit position) and driven in one batched ``sim.rollout`` each: the cost
is counted in calls (``rollout_calls``) and in scenes driven (``drives``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import torch

from marl_edit.analysis.counterfactual import counterfactuals
from marl_edit.analysis.modes import Mode, Modes, classify
from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.edits.apply import EditConfig, apply_edit
from marl_edit.edits.base import Op, Reason
from marl_edit.edits.latent import LATENT_OP
from marl_edit.edits.log import EditLog, EditRecord, replay_steps
from marl_edit.scenario import Scenario
from marl_edit.sim.rollout import rollout

AGENT_FIELDS = ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type")


def applied(log: EditLog) -> list[int]:
    """Indices of the records that changed the scene: accepted, not Terminate, not refused by
    the environment after the edit (``Reason.NO_SAFE_ANCHOR``), up to the first Terminate."""
    out = []
    for i, r in enumerate(log.records):
        if r.op == int(Op.TERMINATE):
            break
        if r.accepted and r.reason != int(Reason.NO_SAFE_ANCHOR):
            out.append(i)
    return out


def replay_subsets(
    base: Scenario,
    log: EditLog,
    subsets: Sequence[Sequence[int]],
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
) -> tuple[Scenario, list[EditLog]]:
    """``base`` (B = 1) edited by each sub-log (record indices of ``log``, in order), in one
    batch of ``len(subsets)`` rows: one ``apply_edit`` per edit position (a row whose sub-log
    is shorter plays Terminate); returns the scenes and each sub-log re-recorded as it applied
    (its records' acceptance, reason and slot are its own; reward terms dropped). A log with
    latent edits is replayed row by row (``edits.log.replay_steps``)."""
    S = len(subsets)
    recs = [[log.records[i] for i in sub] for sub in subsets]
    if any(r.op == LATENT_OP for rows in recs for r in rows):
        scenes, logs = [], []
        for rows in recs:
            sub = EditLog(log.base_id, tuple(rows))
            scenes.append(replay_steps(base, sub, cfg, model=model)[-1])
            logs.append(sub)
        return Scenario.stack(scenes), logs
    sc = base.index([0] * S) if S else base.index([])
    out: list[list[EditRecord]] = [[] for _ in range(S)]
    depth = max((len(r) for r in recs), default=0)
    for k in range(depth):
        here = [rows[k] if k < len(rows) else None for rows in recs]
        ops = [r.op if r is not None else int(Op.TERMINATE) for r in here]
        agents = [r.agent if r is not None else 0 for r in here]
        params = [_params(r) if r is not None else [0.0] * NUM_PARAMS for r in here]
        seeds = [r.seed if r is not None else 0 for r in here]
        action = HybridAction(
            torch.tensor(ops, dtype=torch.long),
            torch.tensor(agents, dtype=torch.long),
            torch.tensor(params, dtype=torch.float32),
        )
        res = apply_edit(sc, action, cfg, seed=torch.tensor(seeds), model=model)
        sc = res.scenario
        acc, why, slot = (t.tolist() for t in (res.accepted, res.reason, res.agent))
        for b, r in enumerate(here):
            if r is not None:
                out[b].append(
                    dataclasses.replace(
                        r, accepted=bool(acc[b]), reason=int(why[b]), slot=int(slot[b]), rewards={}
                    )
                )
    logs = [EditLog(log.base_id, tuple(rows)) for rows in out]
    return sc, logs


def _params(r: EditRecord) -> list[float]:
    p = list(r.params)[:NUM_PARAMS]
    return p + [0.0] * (NUM_PARAMS - len(p))


def made_by(
    base: Scenario,
    log: EditLog,
    modes: Modes,
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
) -> list[int]:
    """The applied records of ``log`` that changed the party hit (``modes``, one row): its agent
    slot's rows or its region's box and validity, before and after each record."""
    party = int(modes.party[0])
    if party < 0:
        return []
    region = bool(modes.region[0])
    steps = replay_steps(base, log, cfg, model=model)
    out = []
    for i in applied(log):
        a, b = steps[i], steps[i + 1]
        if region:
            fields = ("region_box", "region_valid")
            same = all(
                getattr(a, f).shape[1] > party
                and getattr(b, f).shape[1] > party
                and torch.equal(getattr(a, f)[0, party], getattr(b, f)[0, party])
                for f in fields
            )
        else:
            same = all(
                torch.equal(getattr(a, f)[0, party], getattr(b, f)[0, party]) for f in AGENT_FIELDS
            )
        if not same:
            out.append(i)
    return out


def ddmin(n: int, fails: Callable[[list[list[int]]], list[bool]]) -> tuple[list[int], int]:
    """A 1-minimal subset of ``range(n)`` for which ``fails`` holds (``fails(range(n))`` is
    assumed), by ddmin; ``fails`` tests a batch of subsets at once (each round's subsets and
    complements in one call). Returns (subset, calls)."""
    current = list(range(n))
    parts, calls = 2, 0
    while len(current) >= 2:
        size = -(-len(current) // parts)
        chunks = [current[i : i + size] for i in range(0, len(current), size)]
        complements = [[x for x in current if x not in c] for c in chunks]
        tests = chunks + (complements if len(chunks) > 2 else [])
        result = fails(tests)
        calls += 1
        hit = next((t for t, ok in zip(tests, result, strict=True) if ok), None)
        if hit is not None and len(hit) < len(current):
            current = hit
            parts = 2 if hit in chunks else max(parts - 1, 2)
            continue
        if parts >= len(current):
            break
        parts = min(len(current), parts * 2)
    if len(current) == 1:  # is the empty log enough? (a base that fails on its own)
        calls += 1
        if fails([[]])[0]:
            current = []
    return current, calls


@dataclasses.dataclass
class Analysis:
    """One failure taken apart (module docstring). Edit references are record indices."""

    mode: Mode
    evidence: dict
    party: dict
    """kind (agent / region), index, type, made_by (record indices)."""
    applied: list[int]
    necessary: list[int]
    minimal: list[int]
    minimal_log: EditLog
    counterfactuals: dict
    """Still fails without the party / braking harder / kept in lane (.counterfactual)."""
    pose_now: list[float] | None
    """The party's position at t_now in the AV's frame: (ahead, right) [m]."""
    av_speed_now: float
    """The AV's speed at t_now [m/s]."""
    rollout_calls: int
    drives: int

    def to_json(self) -> dict:
        out = dataclasses.asdict(self) | {"mode": self.mode.label}
        out.pop("minimal_log")
        return out


def analyze(
    base: Scenario,
    log: EditLog,
    final: Scenario,
    planner,
    traffic: str = "replay",
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
    minimise: bool = True,
) -> Analysis:
    """Take one failure apart (module docstring): ``base`` (B = 1) and ``log`` give ``final``;
    ``planner`` drives it in ``traffic``. Cost: 1 drive of the final scene, one batched drive
    of the leave-one-out sub-logs, ddmin's rounds (one batched drive each) and up to three
    counterfactual drives (:mod:`.counterfactual`)."""
    calls, drives = 0, 0

    def drive(scenes: Scenario):
        nonlocal calls, drives
        calls += 1
        drives += scenes.batch_size
        with torch.no_grad():
            d = rollout(scenes, planner, traffic=traffic)
        return d, classify(scenes, d)

    d, m = drive(final)
    mode = Mode(int(m.mode[0]))
    edits = applied(log)
    kind = "region" if bool(m.region[0]) else ("agent" if int(m.party[0]) >= 0 else "none")
    party = {"kind": kind, "index": int(m.party[0])}
    if kind == "agent":
        from marl_edit.scenario import AgentType

        party["type"] = AgentType(int(final.agent_type[0, int(m.party[0])])).name.lower()
    party["made_by"] = made_by(base, log, m, cfg, model=model) if kind != "none" else []
    collided = bool(d.collided[0]) and not bool(d.invalid[0])
    at_fault = collided and bool(d.collided_at_fault[0])

    def same_failure(subsets: list[list[int]]) -> list[bool]:
        if not subsets:
            return []
        scenes, _ = replay_subsets(
            base, log, [[edits[i] for i in s] for s in subsets], cfg, model=model
        )
        dd, mm = drive(scenes)
        ok = dd.collided & ~dd.invalid & (dd.collided_at_fault == at_fault)
        return (ok & (mm.mode == int(mode))).tolist()

    necessary: list[int] = []
    minimal = list(range(len(edits)))
    if collided and edits:
        leave_one_out = [[k for k in range(len(edits)) if k != i] for i in range(len(edits))]
        kept = same_failure(leave_one_out)
        necessary = [edits[i] for i, still in enumerate(kept) if not still]
        if minimise:
            minimal, _ = ddmin(len(edits), same_failure)
    chosen = [edits[i] for i in minimal]
    _, logs = replay_subsets(base, log, [chosen], cfg, model=model)
    cf = {"without_party": None, "harder_braking": None, "lane_keeping": None}
    if collided:
        cf = counterfactuals(final, planner, traffic, int(m.party[0]), bool(m.region[0]), at_fault)
        n_cf = sum(v is not None for v in cf.values())
        calls, drives = calls + n_cf, drives + n_cf
    return Analysis(
        mode,
        m.row(0),
        party,
        edits,
        necessary,
        chosen,
        logs[0],
        cf,
        party_pose_now(final, int(m.party[0]), bool(m.region[0])),
        round(float(final.agent_speed[0, 0, final.t_now]), 2),
        calls,
        drives,
    )


def party_pose_now(sc: Scenario, party: int, region: bool) -> list[float] | None:
    """Where the party is at t_now (its first logged step if later) in the AV's frame:
    (ahead, right) [m]; None where there is no party."""
    if party < 0:
        return None
    from marl_edit.geometry import to_local

    t = sc.t_now
    if region:
        xy = sc.region_box[0, party, :2]
    else:
        ok = sc.agent_valid[0, party, t:]
        k = t + int(ok.long().argmax()) if ok.any() else t
        xy = sc.agent_xy[0, party, k]
    p = to_local(xy, sc.agent_xy[0, 0, t], sc.agent_yaw[0, 0, t])
    return [round(float(p[0]), 2), round(float(p[1]), 2)]
