"""One failure taken apart: its mode, the party hit and the edits that made it, the edits it
needs, and the smallest sub-log that still fails the same way.

Given suite scenarios' bases, edit logs and planner (:func:`analyze_batch`, or :func:`analyze`
for one):

- **mode**: the final scene re-driven closed loop and classified (:func:`marl_edit.sim.modes.classify`);
- **primary adversary**: the party the AV hit first, and the applied edits that changed it
  (its agent slot's rows, or the region's): read off the log's replay, no drive;
- **necessary edits**: the log replayed without each applied edit in turn and re-driven; an edit
  is necessary where its removal loses the failure (no collision of the same mode with the
  same fault: an at-fault failure stays at fault);
- **minimal log**: delta debugging (Zeller and Hildebrandt's ``ddmin``, 2002) over the applied
  edits finds a 1-minimal sub-log that still fails the same way (removing any one of its edits
  loses it). The minimal log is re-recorded as it applies (the records' acceptance, reasons and
  slots are those of the sub-log's own replay), so it replays bit for bit like any edit log.

Sub-logs are applied in batches (:func:`replay_rows`: one scene row per sub-log, one
``apply_edit`` call per edit position) and driven in one batched ``sim.rollout`` each, every
failure's at once: the cost is counted in calls (``rollout_calls``) and in scenes driven
(``drives``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import torch

from marl_edit.analysis.counterfactual import HarderBraking, LaneKeeping, without_party
from marl_edit.analysis.effects import AGENT_FIELDS, applied, effect
from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.edits.apply import EditConfig, apply_edit
from marl_edit.edits.base import Op
from marl_edit.edits.latent import LATENT_OP
from marl_edit.edits.log import EditLog, EditRecord, replay_steps
from marl_edit.scenario import AgentType, Scenario
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim.modes import Mode, classify
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import rollout


def replay_rows(
    bases: Scenario,
    recs: Sequence[Sequence[EditRecord]],
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
    snapshots: bool = False,
) -> tuple[Scenario, list[EditLog], list[Scenario] | None]:
    """Row i of ``bases`` ([S] scenes of one shape) edited by the records ``recs[i]`` in order,
    all rows at once: one ``apply_edit`` per edit position (a row whose list is shorter plays
    Terminate; rows are independent, as in the editing env). Returns the scenes, each row's
    records re-recorded as they applied (acceptance, reason and slot their own, reward terms
    dropped; ``base_id`` empty: set it) and, with ``snapshots``, the batch after each position
    (``[bases, after 1 edit, ...]``). Latent edits are replayed row by row
    (``edits.log.replay_steps``)."""
    S = len(recs)
    if any(r.op == LATENT_OP for rows in recs for r in rows):
        return _replay_rows_one_by_one(bases, recs, cfg, model, snapshots)
    sc = bases
    snaps = [sc] if snapshots else None
    out: list[list[EditRecord]] = [[] for _ in range(S)]
    depth = max((len(r) for r in recs), default=0)
    for k in range(depth):
        here = [rows[k] if k < len(rows) else None for rows in recs]
        action = HybridAction(
            torch.tensor(
                [r.op if r is not None else int(Op.TERMINATE) for r in here], dtype=torch.long
            ),
            torch.tensor([r.agent if r is not None else 0 for r in here], dtype=torch.long),
            torch.tensor(
                [_params(r) if r is not None else [0.0] * NUM_PARAMS for r in here],
                dtype=torch.float32,
            ),
        )
        seeds = torch.tensor([r.seed if r is not None else 0 for r in here])
        res = apply_edit(sc, action, cfg, seed=seeds, model=model)
        sc = res.scenario
        if snaps is not None:
            snaps.append(sc)
        acc, why, slot = (t.tolist() for t in (res.accepted, res.reason, res.agent))
        for b, r in enumerate(here):
            if r is not None:
                out[b].append(
                    dataclasses.replace(
                        r, accepted=bool(acc[b]), reason=int(why[b]), slot=int(slot[b]), rewards={}
                    )
                )
    return sc, [EditLog("", tuple(rows)) for rows in out], snaps


def _replay_rows_one_by_one(bases, recs, cfg, model, snapshots):
    rows, logs, steps = [], [], []
    for i, rr in enumerate(recs):
        sub = EditLog("", tuple(rr))
        scenes = replay_steps(bases.index([i]), sub, cfg, model=model)
        rows.append(scenes[-1])
        logs.append(sub)
        steps.append(scenes)
    snaps = None
    if snapshots:
        depth = max(len(x) for x in steps)
        snaps = [Scenario.stack([x[min(k, len(x) - 1)] for x in steps]) for k in range(depth)]
    return Scenario.stack(rows), logs, snaps


def replay_subsets(
    base: Scenario,
    log: EditLog,
    subsets: Sequence[Sequence[int]],
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
) -> tuple[Scenario, list[EditLog]]:
    """``base`` (B = 1) edited by each sub-log (record indices of ``log``, in order), one row
    each (:func:`replay_rows`); the sub-logs re-recorded, with ``log``'s ``base_id``."""
    recs = [[log.records[i] for i in sub] for sub in subsets]
    sc, logs, _ = replay_rows(base.index([0] * len(recs)), recs, cfg, model=model)
    return sc, [dataclasses.replace(g, base_id=log.base_id) for g in logs]


def _params(r: EditRecord) -> list[float]:
    p = list(r.params)[:NUM_PARAMS]
    return p + [0.0] * (NUM_PARAMS - len(p))


def changed_party(a: Scenario, b: Scenario, party: int, region: bool) -> bool:
    """Whether the party (agent slot or region ``party``) differs between scenes ``a`` and
    ``b`` (B = 1 each): its rows of every agent field, or its region box and validity."""
    if region:
        for f in ("region_box", "region_valid"):
            x, y = getattr(a, f), getattr(b, f)
            if x.shape[1] <= party or y.shape[1] <= party:
                return True
            if not torch.equal(x[0, party], y[0, party]):
                return True
        return False
    return not all(
        torch.equal(getattr(a, f)[0, party], getattr(b, f)[0, party]) for f in AGENT_FIELDS
    )


def ddmin_steps(n: int):
    """ddmin (Zeller and Hildebrandt, 2002) over ``range(n)`` as a generator: it yields a batch
    of subsets to test (each round's chunks and complements), receives their outcomes (a list
    of bools: the failure holds) and returns a 1-minimal failing subset (``fails(range(n))`` is
    assumed)."""
    current = list(range(n))
    parts = 2
    while len(current) >= 2:
        size = -(-len(current) // parts)
        chunks = [current[i : i + size] for i in range(0, len(current), size)]
        complements = [[x for x in current if x not in c] for c in chunks]
        tests = chunks + (complements if len(chunks) > 2 else [])
        result = yield tests
        hit = next((t for t, ok in zip(tests, result, strict=True) if ok), None)
        if hit is not None and len(hit) < len(current):
            current = hit
            parts = 2 if hit in chunks else max(parts - 1, 2)
            continue
        if parts >= len(current):
            break
        parts = min(len(current), parts * 2)
    if len(current) == 1:  # is the empty log enough? (a base that fails on its own)
        if (yield [[]])[0]:
            current = []
    return current


def ddmin(n: int, fails: Callable[[list[list[int]]], list[bool]]) -> tuple[list[int], int]:
    """:func:`ddmin_steps` driven by ``fails`` (a batch of subsets -> outcomes); returns (the
    1-minimal subset, the number of batches tested)."""
    gen, calls = ddmin_steps(n), 0
    try:
        tests = next(gen)
        while True:
            calls += 1
            tests = gen.send(fails(tests))
    except StopIteration as stop:
        return stop.value, calls


@dataclasses.dataclass(frozen=True)
class Case:
    """One failure to take apart: its base (B = 1), edit log and final scene (B = 1)."""

    base: Scenario
    log: EditLog
    final: Scenario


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
    log_replays: bool
    """The applied edits replayed on the base give the final scene bit for bit."""
    rollout_calls: int
    """Batched planner rollouts this failure's scenes were driven in (shared with the other
    failures analysed in the same batch)."""
    drives: int
    """Scenes of this failure driven."""
    effects: dict = dataclasses.field(default_factory=dict)
    """Record index -> the applied edit's effect (:func:`.effects.effect`)."""

    def to_json(self) -> dict:
        out = dataclasses.asdict(self) | {"mode": self.mode.label}
        out.pop("minimal_log")
        out.pop("effects")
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
    """Take one failure apart (:func:`analyze_batch` of one case)."""
    return analyze_batch(
        [Case(base, log, final)], planner, traffic, cfg, model=model, minimise=minimise
    )[0]


def analyze_batch(
    cases: Sequence[Case],
    planner,
    traffic: str = "replay",
    cfg: EditConfig = EditConfig(),
    *,
    model=None,
    minimise: bool = True,
) -> list[Analysis]:
    """Take failures apart (module docstring), all at once: the cases' bases must share one
    shape (rows of one pool); ``planner`` drives every scene in ``traffic``. Batched planner
    rollouts, whatever the number of cases: 1 of the final scenes, 1 of every leave-one-out
    sub-log, one per ddmin round (the rounds of all cases run together) and up to 3
    counterfactual ones (:mod:`.counterfactual`)."""
    S = len(cases)
    if not S:
        return []
    calls = [0] * S
    drives = [0] * S
    bases = Scenario.stack([c.base for c in cases])

    def drive(scenes: Scenario, owners: list[int], p=None):
        for i in set(owners):
            calls[i] += 1
        for i in owners:
            drives[i] += 1
        with torch.no_grad():
            d = rollout(scenes, planner if p is None else p, traffic=traffic)
        return d, classify(scenes, d)

    # the applied edits replayed, a snapshot after each: party attribution and effects
    edits = [applied(c.log) for c in cases]
    recs = [[c.log.records[i] for i in e] for c, e in zip(cases, edits, strict=True)]
    again, _, snaps = replay_rows(bases, recs, cfg, model=model, snapshots=True)
    replays = [
        all(torch.equal(getattr(again.index([i]), k), getattr(c.final, k)) for k in FIELDS)
        for i, c in enumerate(cases)
    ]

    finals = Scenario.stack([c.final for c in cases])
    d, m = drive(finals, list(range(S)))
    collided = (d.collided & ~d.invalid).tolist()
    at_fault = (d.collided & ~d.invalid & d.collided_at_fault).tolist()
    modes = m.mode.tolist()

    def same_failure(owners: list[int], subsets: list[list[int]]) -> list[bool]:
        rows = [
            [cases[i].log.records[edits[i][k]] for k in sub]
            for i, sub in zip(owners, subsets, strict=True)
        ]
        scenes, _, _ = replay_rows(bases.index(owners), rows, cfg, model=model)
        dd, mm = drive(scenes, owners)
        ok = (dd.collided & ~dd.invalid).tolist()
        fault = dd.collided_at_fault.tolist()
        got = mm.mode.tolist()
        return [
            ok[r] and fault[r] == at_fault[i] and got[r] == modes[i] for r, i in enumerate(owners)
        ]

    todo = [i for i in range(S) if collided[i] and edits[i]]
    # necessary edits: every case's leave-one-out sub-logs in one batch
    owners, subsets = [], []
    for i in todo:
        n = len(edits[i])
        for k in range(n):
            owners.append(i)
            subsets.append([j for j in range(n) if j != k])
    necessary: list[list[int]] = [[] for _ in range(S)]
    if owners:
        kept = same_failure(owners, subsets)
        for i, sub, still in zip(owners, subsets, kept, strict=True):
            if not still:
                gone = next(k for k in range(len(edits[i])) if k not in sub)
                necessary[i].append(edits[i][gone])

    # minimal sub-logs: the ddmin rounds of every case run together
    minimal = [list(range(len(e))) for e in edits]
    if minimise:
        gens = {i: ddmin_steps(len(edits[i])) for i in todo}
        asks = {i: next(g) for i, g in gens.items()}
        while asks:
            owners = [i for i, tests in asks.items() for _ in tests]
            subsets = [t for tests in asks.values() for t in tests]
            results = same_failure(owners, subsets)
            nxt, at = {}, 0
            for i, tests in asks.items():
                part, at = results[at : at + len(tests)], at + len(tests)
                try:
                    nxt[i] = gens[i].send(part)
                except StopIteration as stop:
                    minimal[i] = stop.value
            asks = nxt
    chosen = [[e[k] for k in sub] for e, sub in zip(edits, minimal, strict=True)]
    _, min_logs, _ = replay_rows(
        bases,
        [[c.log.records[i] for i in ch] for c, ch in zip(cases, chosen, strict=True)],
        cfg,
        model=model,
    )

    # counterfactual drives, each of every failing case at once
    cf = [{"without_party": None, "harder_braking": None, "lane_keeping": None} for _ in range(S)]
    party = m.party.tolist()
    region = m.region.tolist()

    def still(scenes, owners, p=None):
        dd, _ = drive(scenes, owners, p)
        ok = (dd.collided & ~dd.invalid).tolist()
        fault = dd.collided_at_fault.tolist()
        return [ok[r] and fault[r] == at_fault[i] for r, i in enumerate(owners)]

    failing = [i for i in range(S) if collided[i]]
    with_party = [i for i in failing if party[i] >= 0]
    if with_party:
        scenes = Scenario.stack(
            [without_party(cases[i].final, party[i], region[i]) for i in with_party]
        )
        for i, v in zip(with_party, still(scenes, with_party), strict=True):
            cf[i]["without_party"] = v
    if failing:
        scenes = finals.index(failing)
        if planner.action_kind is ActionKind.CONTINUOUS:
            for i, v in zip(failing, still(scenes, failing, HarderBraking(planner)), strict=True):
                cf[i]["harder_braking"] = v
        for i, v in zip(failing, still(scenes, failing, LaneKeeping(planner)), strict=True):
            cf[i]["lane_keeping"] = v

    out = []
    for i, c in enumerate(cases):
        kind = "region" if region[i] else ("agent" if party[i] >= 0 else "none")
        info = {"kind": kind, "index": party[i]}
        if kind == "agent":
            info["type"] = AgentType(int(c.final.agent_type[0, party[i]])).name.lower()
        before_after = {
            e: (snaps[k].index([i]), snaps[k + 1].index([i])) for k, e in enumerate(edits[i])
        }
        info["made_by"] = (
            [e for e, (a, b) in before_after.items() if changed_party(a, b, party[i], region[i])]
            if kind != "none"
            else []
        )
        out.append(
            Analysis(
                Mode(modes[i]),
                m.row(i),
                info,
                edits[i],
                necessary[i],
                chosen[i],
                dataclasses.replace(min_logs[i], base_id=c.log.base_id),
                cf[i],
                party_pose_now(c.final, party[i], region[i]),
                round(float(c.final.agent_speed[0, 0, c.final.t_now]), 2),
                replays[i],
                calls[i],
                drives[i],
                {e: effect(c.log.records[e], a, b) for e, (a, b) in before_after.items()},
            )
        )
    return out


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
