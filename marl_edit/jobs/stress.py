"""``marl-edit stress``: stress-test a planner with a trained editor against its unedited base rate.

    marl-edit stress [--planner SPEC] [--scenarios POOL] [--episodes N] [--budget ROLLOUTS]
                     [--finetune ITERS] [--seed S] [--out DIR] [--workers N] [--ray local|ADDRESS]

1. **Base rate.** The planner drives every base scenario of the editor's pool (or of
   ``--scenarios``) closed loop, unedited, in the env's traffic mode (``sim.rollout``, batched):
   collision and at-fault rates with 95 % Wilson intervals, invalid drives (the planner failed,
   :class:`~marl_edit.planners.CheckedPlanner`) counted apart.
2. **Fine-tuning** (``finetune`` > 0): PPO from the editor's weights against this planner on this
   pool (``marl-edit train`` with ``init``, into ``DIR/finetune/``); its planner rollouts count.
3. **Stressed.** The editor of ``checkpoint`` (``default`` = the shipped one, ``random`` = the
   uniform-random baseline) runs ``episodes`` editing episodes (cut to what ``budget`` leaves) in
   chunks of ``num_envs``: a batched ``EditorVecEnv`` of one episode per row, seeded by
   (seed, chunk) alone (:func:`chunk_seed`), so a chunk's episodes are the same wherever it runs:
   here, in ``workers`` local processes or as Ray tasks; the merged report equals a one-process
   run's. One planner rollout per episode: a row whose episode is done idles (refused edits) and
   is never driven again. The planner drives each final scene. Every *failing* episode (a collision on a valid drive) is written to
   ``DIR/suite/<NNNN>_<base id>/`` (NNNN = the episode number, as in its recording's name) in
   ``marl-edit generate``'s format, so ``marl-edit replay DIR`` re-drives and checks them.
4. **Report.** ``DIR/report.json`` and ``DIR/report.md``: at-fault and all-collision rates with
   95 % intervals, stressed and base (and the base rate over the bases the episodes drew);
   contact types; the failures' breakdown (``"failures"``, ``all`` and ``at_fault``: what the
   AV hit first, ``region`` / ``edited_car`` (a track the accepted edits changed or added, the
   final scenario against the episode's base) / ``unedited_car``, crossed with the contact type;
   the accepted edits per operation and the failures that used each; the distinct bases and the
   most failures from one: :func:`failure_breakdown`, from the episode rows' ``hit_kind``,
   ``hit_edited``, ``hit_ops`` and ``ops_accepted``, so chunks merge exactly); the solvable
   share of the collisions (some anchor still safe after the edits, n_safe > 0); time to
   collision ((first_collision + 1) * dt after t_now: the overlap is first seen at the end of
   step ``first_collision``); realism (speed / accel / jerk JSD of the final
   scenarios' other vehicles against the base scenarios', on edges fitted on the bases; rule
   violation rates, finals vs bases); edits chosen / accepted per operation; invalid episodes;
   wall time and planner rollouts used; the worst scenarios (at fault first, then the earliest
   collision, then the fewest safe anchors) with their suite folder and recording.
   ``DIR/summary.png``: the rates with their intervals, the edit histogram and the worst case's
   bird's-eye view (``DIR/worst.png``, the recording's PNG view when it was recorded).
5. Recordings (``DIR/recordings``) follow ``recording`` (default: the episodes with a collision).

Every draw is seeded by ``seed`` (the env's base draws and edit seeds, the policy's samples):
the same command gives the same report except the wall times (``seconds``). Ctrl-C writes the
report of the episodes done so far (``"interrupted": true``) and exits with code 130; the suite
holds only complete scenario folders (a chunk's files are written by this process only, as its
episodes arrive). An ``--out`` that holds a ``report.json``, a ``suite/`` or a ``finetune/`` is
refused: nothing is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import socket
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordingPolicy, RecordMode, sanitise

BASE_CHUNK = 64
"""Base scenarios driven per batched rollout."""
RANDOM = "random"
"""``checkpoint`` value: a uniform-random editor (the baseline at the same rollout budget)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Stress-test a planner: the editor's failing scenarios and rates vs the unedited base."""

    planner: str = "idm"
    """Planner under test (idm | log | ppo | il | package.module:Class | path/to/file.py:Class)."""
    scenarios: str | None = None
    """Pool (highway | merge | intersection | commonroad:PATH); None = the editor's own."""
    pool_size: int | None = None
    """Base scenarios in the pool (the base rate's drives); None = the editor's (64)."""
    pool_seed: int | None = None
    """The pool's generation / window-draw seed; None = the editor's (its training pool:
    give another for held-out highway-env scenes)."""
    episodes: int = 128
    """Stressed editing episodes."""
    seed: int = 0
    """Base draws, edit seeds and the policy's samples."""
    out: str | None = None
    """Output folder (``report.json``, ``report.md``, ``summary.png``, ``suite/``,
    ``recordings/``); refused if it holds a report or a suite. None: a new
    ``recordings/stress/<YYYYmmdd-HHMMSS>/``."""
    checkpoint: str = "default"
    """An editor checkpoint (``marl-edit train``), ``default`` (the shipped editor) or ``random``
    (uniform-random edits in the shipped editor's env: the baseline)."""
    greedy: bool = False
    """The policy's mode instead of samples."""
    budget: int | None = None
    """Planner rollouts the whole run may use (base + fine-tuning + stressed episodes, one
    rollout each); the stressed episodes are cut to fit. None: ``episodes`` decides."""
    finetune: int = 0
    """PPO iterations fine-tuning the editor on this planner and pool first (``marl-edit
    train`` with ``init``; written to ``out/finetune``); 0: the editor as given."""
    finetune_envs: int = 32
    """Editing envs of the fine-tuning."""
    num_envs: int = 32
    """Episodes run at once: a chunk. Episode i belongs to chunk i // num_envs, whose draws are
    seeded by (seed, chunk) alone: the numbers depend on seed and num_envs, not on workers."""
    workers: int = 1
    """Local processes running the chunks (1: this process)."""
    ray: str | None = None
    """Run the chunks as Ray tasks: ``local`` starts a local cluster of ``workers`` CPUs, an
    address (``host:6379``, ``ray://host:10001``) joins a running one (``marl-edit[ray]``)."""
    threads: int = 0
    """torch CPU threads per process (0: torch's default here; its share per worker)."""
    worst: int = 5
    """Worst scenarios listed in the report."""
    device: str = "cpu"
    quiet: bool = False
    recording: RecordConfig = RecordConfig(mode=RecordMode.COLLISIONS)
    """Which episodes are recorded; dir None = ``out/recordings``."""

    def __post_init__(self):
        check_int("episodes", self.episodes, 1)
        check_planner("planner", self.planner)
        check_int("num_envs", self.num_envs, 1)
        check_int("seed", self.seed, 0)
        check_int("worst", self.worst, 0)
        if self.pool_size is not None:
            check_int("pool_size", self.pool_size, 1)
        if self.pool_seed is not None:
            check_int("pool_seed", self.pool_seed, 0)
        check_int("finetune", self.finetune, 0)
        check_int("finetune_envs", self.finetune_envs, 1)
        check_int("workers", self.workers, 1)
        check_int("threads", self.threads, 0)
        if self.budget is not None:
            check_int("budget", self.budget, 1)
        if self.ray is not None and not str(self.ray).strip():
            raise ConfigError("ray: give 'local' or a cluster address")
        if self.checkpoint == RANDOM and self.finetune:
            raise ConfigError("finetune: the random editor has no weights to fine-tune")
        if self.out is not None and not str(self.out).strip():
            raise ConfigError("out: give a folder")


# ----------------------------------------------------------------------------- statistics
def ci95(k: int, n: int) -> list[float] | None:
    """95 % Wilson interval of k / n, rounded; None for n = 0."""
    from marl_edit.metrics import wilson_interval

    return None if n == 0 else [round(x, 6) for x in wilson_interval(k, n)]


def _rate(k: int, n: int) -> float | None:
    return None if n == 0 else round(k / n, 6)


def rates(rows: list[dict]) -> dict:
    """Collision and at-fault rates of drives ``rows`` (dicts with collided, at_fault,
    invalid), invalid drives left out, with 95 % Wilson intervals."""
    valid = [r for r in rows if not r["invalid"]]
    n, col = len(valid), sum(r["collided"] for r in valid)
    fault = sum(r["at_fault"] for r in valid)
    return {
        "drives": len(rows),
        "valid": n,
        "invalid": len(rows) - n,
        "collisions": col,
        "collision_rate": _rate(col, n),
        "collision_ci95": ci95(col, n),
        "at_fault": fault,
        "at_fault_rate": _rate(fault, n),
        "at_fault_ci95": ci95(fault, n),
    }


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
            raise RuntimeError(f"stress: episode {row['episode']} hit region {r}, not in its scene")
        edited = regions[r]
        ops = ["undrivable"] if edited else []
        return {"hit_kind": "region", "hit_edited": edited, "hit_ops": ops}
    if not 1 <= code < len(agents) or not bool(final.agent_valid[0, code].any()):
        raise RuntimeError(f"stress: episode {row['episode']} hit agent {code}, not in its scene")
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
            "hit_share": {k: _rate(v, n) for k, v in hit.items()},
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


def _drive_row(out, k: int, dt: float) -> dict:
    """Outcome of row ``k`` of a :class:`~marl_edit.sim.rollout.Rollout`."""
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
        rows += [_drive_row(out, k, sc.dt) for k in range(idx.numel())]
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
    from marl_edit.metrics import fit_motion_edges, motion_jsd, rule_violation_rate

    out: dict = {"jsd": None, "rule_violations": None}
    if finals is None:
        return out
    bxy, bvalid = vehicle_tracks(base)
    fxy, fvalid = vehicle_tracks(finals)
    try:
        edges = fit_motion_edges(bxy, bvalid, base.dt, fitted_on="stress base scenarios")
        jsd = motion_jsd(bxy, bvalid, fxy, fvalid, base.dt, edges)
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


# ----------------------------------------------------------------------------- the job
def run(cfg: Config) -> dict:
    """Base rate, optional fine-tuning, stressed episodes, suite and report (module docstring);
    returns the summary. A KeyboardInterrupt writes the partial report, then propagates (the
    CLI exits 130)."""
    from marl_edit.jobs import generate
    from marl_edit.planners import load

    checks.require_device(cfg.device)
    from marl_edit.env.recording import timestamp
    from marl_edit.record.policy import default_folder

    where = (
        Path(cfg.out).expanduser() if cfg.out is not None else default_folder("stress", timestamp())
    )
    out = checks.writable("out", where, folder=True)
    for name in ("report.json", "suite", "finetune"):
        if (out / name).exists():
            raise ConfigError(
                f"out: {out / name} exists already; give a new folder (nothing is overwritten)"
            )
    ray = _ray_module(cfg)  # a missing extra fails before anything runs
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    # the probe: the pool, its traffic and the planner as the chunks will see them
    env, _, ck, spec = generate.build(
        _editor_file(cfg.checkpoint),
        cfg.scenarios,
        1,
        cfg.seed,
        cfg.device,
        cfg.planner,
        RecordingPolicy(),
        None,
        pool_size=cfg.pool_size,
        pool_seed=cfg.pool_seed,
    )
    started = ray is not None and _ray_start(ray, cfg)
    try:
        (out / "suite").mkdir(parents=True)
        state = _State(cfg, env, spec, out, t0, ck)
        try:
            state.run_base(load(spec, cfg.device))
            if cfg.finetune:
                state.run_finetune()
            state.run_stressed(ray)
        except KeyboardInterrupt:
            state.interrupted = True
            state.write()
            raise
        return state.write()
    finally:
        if started:
            ray.shutdown()


def _editor_file(checkpoint: str) -> str:
    """The checkpoint whose env config (and, unless ``random``, actor) the episodes use."""
    return "default" if checkpoint == RANDOM else checkpoint


def _ray_module(cfg: Config):
    """``ray`` when the run shards over a cluster, else None; a missing extra is one line."""
    if cfg.ray is None:
        return None
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "ray: the Ray extra is not installed; pip install 'marl-edit[ray]' (or drop --ray)"
        ) from None
    return ray


def chunk_seed(seed: int, chunk: int) -> int:
    """Seed of chunk ``chunk`` of a run seeded ``seed``: its env draws and policy samples."""
    import numpy as np

    return int(np.random.SeedSequence([seed, chunk]).generate_state(1, np.uint32)[0])


def plan_chunks(episodes: int, size: int) -> list[tuple[int, int, int]]:
    """(chunk, first episode, episodes) of a run: episode i is in chunk i // size."""
    return [(j, s, min(size, episodes - s)) for j, s in enumerate(range(0, episodes, size))]


class _State:
    """What a stress run has gathered so far (a partial run writes it as it stands)."""

    def __init__(self, cfg: Config, env, spec: str, out: Path, t0: float, ck: dict):
        from marl_edit.edits.base import Op

        self.cfg, self.env, self.spec, self.out, self.t0, self.ck = cfg, env, spec, out, t0, ck
        self.editor = cfg.checkpoint
        """The editor the episodes run: ``cfg.checkpoint``, or the fine-tuned one."""
        self.base: list[dict] = []
        self.episodes: dict[int, dict] = {}
        self.finals: dict[int, object] = {}
        self.ops: dict[str, list[int]] = {o.name.lower(): [0, 0] for o in Op}
        self.interrupted = False
        self.planned = 0
        self.finetune: dict | None = None
        self.seconds = {"base": 0.0, "finetune": 0.0, "stressed": 0.0}
        self.rollouts = {"base": 0, "finetune": 0, "stressed": 0}
        rec = cfg.recording
        self.record_dir = Path(rec.dir if rec.dir is not None else out / "recordings")

    # ------------------------------------------------------------------------- phases
    def run_base(self, planner) -> None:
        t = time.perf_counter()
        self.base = base_drives(self.env.core.pool, planner, self.env.core.traffic)
        self.rollouts["base"] = len(self.base)
        self.seconds["base"] = round(time.perf_counter() - t, 2)

    def run_finetune(self) -> None:
        """PPO on this planner and pool from the editor's weights (``marl-edit train`` with
        ``init``); the episodes then use ``out/finetune/editor.pt``."""
        from marl_edit.config import build as build_config
        from marl_edit.jobs import train
        from marl_edit.jobs.editor_weights import PolicyConfig
        from marl_edit.jobs.generate import checkpoint_path

        cfg = self.cfg
        if cfg.checkpoint == RANDOM:
            raise ConfigError("finetune: the random editor has no weights to fine-tune")
        env_cfg = dataclasses.replace(
            self.env.cfg, num_envs=cfg.finetune_envs, seed=cfg.seed, keep_logs=True
        )
        t = time.perf_counter()
        s = train.run(
            train.Config(
                iterations=cfg.finetune,
                planner=self.spec,
                seed=cfg.seed,
                save_interval=cfg.finetune,
                output=str(self.out / "finetune"),
                init=str(checkpoint_path(cfg.checkpoint)),
                device=cfg.device,
                progress=not cfg.quiet,
                env=env_cfg,
                policy=build_config(PolicyConfig, self.ck["policy"], "editor checkpoint: policy"),
            )
        )
        self.seconds["finetune"] = round(time.perf_counter() - t, 2)
        self.rollouts["finetune"] = int(sum(h["episodes"] for h in s["history"]))
        self.editor = s["editor"]
        self.finetune = {
            "iterations": cfg.finetune,
            "editor": self._rel(s["editor"]),
            "tensorboard": self._rel(s["tensorboard"]),
            "first": s["first"],
            "last": s["last"],
        }

    def stressed_episodes(self) -> int:
        """The episodes to run: ``episodes``, cut to what ``budget`` leaves."""
        cfg = self.cfg
        if cfg.budget is None:
            return cfg.episodes
        left = cfg.budget - self.rollouts["base"] - self.rollouts["finetune"]
        if left < 1:
            raise ConfigError(
                f"budget: {cfg.budget} planner rollouts leave none for stressed episodes "
                f"(base {self.rollouts['base']}, finetune {self.rollouts['finetune']})"
            )
        return min(cfg.episodes, left)

    def tasks(self, ray_cluster: bool) -> list[dict]:
        from marl_edit.jobs.generate import checkpoint_path

        cfg = self.cfg
        path = str(checkpoint_path(_editor_file(self.editor)))
        blob = Path(path).read_bytes() if ray_cluster else None  # other nodes: no shared disk
        threads = cfg.threads or max(1, _threads() // max(1, cfg.workers))
        return [
            {
                "cfg": cfg,
                "chunk": j,
                "start": s,
                "n": n,
                "seed": chunk_seed(cfg.seed, j),
                "checkpoint": path,
                "checkpoint_bytes": blob,
                "random": cfg.checkpoint == RANDOM,
                "planner": self.spec,
                "record_dir": str(self.record_dir),
                "threads": threads if (cfg.workers > 1 or ray_cluster) else 0,
            }
            for j, s, n in plan_chunks(self.planned, cfg.num_envs)
        ]

    def run_stressed(self, ray) -> None:
        from tqdm import tqdm

        cfg = self.cfg
        self.planned = self.stressed_episodes()
        tasks = self.tasks(ray is not None)
        t = time.perf_counter()
        bar = tqdm(total=self.planned, desc="stress", unit="ep", file=sys.stderr, disable=cfg.quiet)
        try:
            if ray is not None:
                events = _on_ray(ray, tasks)
            elif cfg.workers > 1:
                events = _on_processes(cfg.workers, tasks)
            else:
                events = (e for task in tasks for e in iter_chunk(task))
            for kind, value in events:
                self.consume(kind, value)
                if kind == "episode":
                    bar.update(1)
                self.seconds["stressed"] = round(time.perf_counter() - t, 2)
        finally:
            bar.close()
            self.seconds["stressed"] = round(time.perf_counter() - t, 2)

    def consume(self, kind: str, value) -> None:
        """One event of a chunk: ("rollouts", k) or ("episode", its row, files and final)."""
        if kind == "rollouts":
            self.rollouts["stressed"] += int(value)
            return
        ep = value
        row = ep["row"]
        i = row["episode"]
        row["base_collided"] = self.base[row["base_index"]]["collided"] if self.base else None
        for name, accepted in ep["ops"]:
            counts = self.ops.setdefault(name, [0, 0])
            counts[0] += 1
            counts[1] += bool(accepted)
        if ep["recording"] is not None:
            name, data = ep["recording"]
            self.record_dir.mkdir(parents=True, exist_ok=True)
            from marl_edit.files import atomic_with

            atomic_with(self.record_dir / name, lambda tmp: Path(tmp).write_bytes(data))
            row["recording"] = self._rel(self.record_dir / name)
        if ep["suite"] is not None:
            name, files = ep["suite"]
            _write_scenario(self.out / "suite", name, files)
            row["suite"] = f"suite/{name}"
        self.finals[i] = ep["final"]
        self.episodes[i] = row

    def _rel(self, path) -> str | None:
        """``path`` relative to the out folder where it lies there (deterministic names)."""
        if path is None:
            return None
        p = Path(path)
        try:
            return str(p.resolve().relative_to(self.out.resolve()))
        except ValueError:
            return str(p)

    # ------------------------------------------------------------------------- report
    def summary(self) -> dict:
        from marl_edit.jobs.generate import checkpoint_path
        from marl_edit.scenario import Scenario

        cfg = self.cfg
        eps = [self.episodes[i] for i in sorted(self.episodes)]
        fails = [e for e in eps if e["collided"] and not e["invalid"]]
        ttc = sorted(e["time_to_collision_s"] for e in fails)
        worst = sorted(
            fails,
            key=lambda e: (
                not e["at_fault"],
                e["first_collision"],
                e["n_safe_after"],
                e["episode"],
            ),
        )[: cfg.worst]
        drawn = [self.base[e["base_index"]] for e in eps] if self.base else []
        finals = Scenario.stack([self.finals[i] for i in sorted(self.finals)]) if eps else None
        pool = self.env.core.pool
        random_editor = cfg.checkpoint == RANDOM
        return {
            "interrupted": self.interrupted,
            "planner": self.spec,
            "editor": RANDOM if random_editor else "trained",
            "checkpoint": str(checkpoint_path(_editor_file(cfg.checkpoint))),
            "trained_iterations": None if random_editor else self.ck["iteration"],
            "finetune": self.finetune,
            "pool": str(self.env.cfg.pool_spec),
            "pool_size": pool.size,
            "traffic": self.env.core.traffic.value,
            "greedy": cfg.greedy,
            "seed": cfg.seed,
            "episodes_requested": cfg.episodes,
            "episodes_planned": self.planned,
            "episodes": len(eps),
            "invalid_episodes": sum(e["invalid"] for e in eps),
            "stressed": rates(eps),
            "base": rates(self.base),
            "base_drawn": rates(drawn),
            "new_failures": sum(not e["base_collided"] for e in fails if self.base),
            "contacts": {"stressed": contacts(eps), "base": contacts(self.base)},
            "failures": failure_breakdown(eps),
            "solvable_share": _rate(sum(e["n_safe_after"] > 0 for e in fails), len(fails)),
            "time_to_collision_s": {
                "mean": round(sum(ttc) / len(ttc), 6) if ttc else None,
                "median": round(_median(ttc), 6) if ttc else None,
            },
            "mean_n_safe_before": _rate(sum(e["n_safe_before"] for e in eps), len(eps)),
            "mean_n_safe_after": _rate(sum(max(e["n_safe_after"], 0) for e in eps), len(eps)),
            "mean_edits": _rate(sum(e["edits"] for e in eps), len(eps)),
            "realism": realism(pool.scenarios, finals, self.env.core.cfg.edits.undrivable),
            "operations": {k: {"chosen": c, "accepted": a} for k, (c, a) in self.ops.items()},
            "planner_rollouts": {
                **self.rollouts,
                "total": sum(self.rollouts.values()),
                "budget": cfg.budget,
            },
            "worst": [_worst_row(e) for e in worst],
            "suite": "suite",
            "suite_scenarios": len(fails),
            "recordings": [e["recording"] for e in eps if e["recording"]],
            "episode_rows": eps,
            "scale_out": {
                "workers": cfg.workers,
                "ray": cfg.ray,
                "chunks": len(plan_chunks(self.planned, cfg.num_envs)) if self.planned else 0,
            },
            "out": str(self.out),
            "seconds": {
                **self.seconds,
                "total": round(time.perf_counter() - self.t0, 2),
            },
            "config": to_dict(cfg),
        }

    def write(self) -> dict:
        """Write ``report.json``, ``report.md`` and ``summary.png``; returns the summary."""
        from marl_edit.files import atomic_text

        s = self.summary()
        try:
            s["summary_png"] = summary_png(s, self.out)
        except Exception as e:  # noqa: BLE001 - a figure never costs the report
            s["summary_png"] = None
            s["summary_png_error"] = f"{type(e).__name__}: {e}"
        atomic_text(self.out / "report.json", json.dumps(s, indent=1) + "\n")
        atomic_text(self.out / "report.md", markdown(s))
        return s


# ----------------------------------------------------------------------------- chunks
def _threads() -> int:
    import torch

    return torch.get_num_threads()


def iter_chunk(task: dict):
    """Run one chunk: ``task["n"]`` editing episodes, one per env row, seeded by the chunk's
    seed alone. Yields ("rollouts", k) per env step (the planner drives of the step) and
    ("episode", {...}) per finished episode: its report row, edit operations, final scenario,
    suite files and recording bytes. Nothing is written outside a temporary folder: the caller
    (this process, a worker's parent or a Ray driver) writes what it keeps.

    A row whose episode is done makes refused edits (meta-action -1) until the chunk ends: it
    can only end again ``max_edits`` steps after its reset, later than every first episode, so
    no planner drive is spent on an episode beyond the chunk."""
    import tempfile

    import torch

    from marl_edit.edits.action import NUM_PARAMS
    from marl_edit.jobs import generate
    from marl_edit.jobs.editor_eval import actor_editor, random_editor

    cfg, n, start = task["cfg"], task["n"], task["start"]
    if task["threads"]:
        torch.set_num_threads(task["threads"])
    with tempfile.TemporaryDirectory(prefix="marl-edit-stress-") as tmp:
        tmp = Path(tmp)
        ckpt = task["checkpoint"]
        if task["checkpoint_bytes"] is not None:
            ckpt = str(tmp / "editor.pt")
            Path(ckpt).write_bytes(task["checkpoint_bytes"])
        rec = cfg.recording
        env, actor, _, spec = generate.build(
            ckpt,
            cfg.scenarios,
            n,
            task["seed"],
            cfg.device,
            task["planner"],
            rec.policy,
            tmp / "recordings",
            pool_size=cfg.pool_size,
            pool_seed=cfg.pool_seed,
        )
        env.episodes_finished = start
        editor = random_editor(NUM_PARAMS) if task["random"] else actor_editor(actor, cfg.greedy)
        g = torch.Generator().manual_seed(task["seed"])
        obs = env.get_observations()
        done = torch.zeros(n, dtype=torch.bool)
        returns = torch.zeros(n, dtype=torch.float64)
        got = 0
        while got < n:
            act = editor(obs, g).clone()  # a normal tensor (the actor answers in inference mode)
            act[done.to(act.device), 0] = -1.0
            obs, reward, _, _ = env.step(act)
            res = env.last_result
            returns += reward.double().cpu()
            rows = res.finished.tolist()
            yield ("rollouts", len(rows) if res.final_rollout is not None else 0)
            for k, b in enumerate(rows):
                if done[b]:  # cannot happen (docstring); a wrong count is worse than a stop
                    raise RuntimeError(f"stress chunk {task['chunk']}: row {b} ended twice")
                yield (
                    "episode",
                    _episode(task, env, res, k, b, start + got + k, float(returns[b]), tmp),
                )
                done[b] = True
                returns[b] = 0.0
            got += len(rows)


def _episode(task: dict, env, res, k: int, b: int, i: int, ret: float, scratch: Path) -> dict:
    """Episode ``i`` (finished row ``b``, row ``k`` of the finals) as plain data (``scratch``:
    a private folder for the scenario file's bytes)."""
    from marl_edit.edits.base import Op
    from marl_edit.jobs.generate import suite_entry
    from marl_edit.scenario import io as scenario_io

    cfg = task["cfg"]
    log = res.finished_logs[b]
    final = res.final_scenario.index([k]).to("cpu")
    drive = res.final_rollout
    row = {"episode": i, "base_id": log.base_id, "base_index": int(res.base_index[b])}
    if drive is not None:
        row.update(_drive_row(drive, k, final.dt))
    else:  # use_collision off: no drive
        row.update(collided=False, at_fault=False, invalid=False, first_collision=-1)
        row.update(collided_with=0, contact="none", time_to_collision_s=None)
    rec_file = env.last_recordings.get(b)
    final_rec = Path(task["record_dir"]) / rec_file.name if rec_file is not None else None
    row.update(
        n_safe_before=int(res.n_safe_base[b]),
        n_safe_after=int(res.n_safe[b]),
        edits=len(log.records),
        accepted_edits=sum(bool(r.accepted) for r in log.records),
        base_collided=None,
        suite=None,
        recording=None,
    )
    ops = [
        (Op(r.op).name.lower() if 0 <= r.op < len(Op) else "invalid", bool(r.accepted))
        for r in log.records
    ]
    row["ops_accepted"] = ops_accepted(ops)
    base = env.core.pool.scenarios.index([row["base_index"]]).to("cpu")
    row.update(hit_object(row, base, final, log))
    suite = None
    if row["collided"] and not row["invalid"]:
        info = suite_entry(
            env,
            res,
            b,
            k,
            planner=task["planner"],
            checkpoint=RANDOM if task["random"] else task["checkpoint"],
            greedy=cfg.greedy,
            ret=ret,
            recording=final_rec,
        )
        info.update(episode=i, contact=row["contact"])
        scn = scratch / f"{i}.scn.safetensors"
        scenario_io.save(final, scn)
        files = {
            "edit_log.json": log.to_json().encode(),
            "final.scn.safetensors": scn.read_bytes(),
            "scenario.json": json.dumps(info, indent=1).encode(),
        }
        scn.unlink()
        suite = (f"{i:04d}_{sanitise(log.base_id)}", files)
    recording = (rec_file.name, rec_file.read_bytes()) if rec_file is not None else None
    return {"row": row, "ops": ops, "final": final, "suite": suite, "recording": recording}


def _init_worker() -> None:
    """A worker process: Ctrl-C is the parent's to handle (it terminates the pool)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _chunk_events(task: dict) -> list:
    """All events of one chunk (what a worker process or a Ray task returns)."""
    return list(iter_chunk(task))


def _on_processes(workers: int, tasks: list[dict]):
    """The chunks' events from ``workers`` local processes, chunk by chunk as they finish."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no forked torch / OpenMP state
    pool = ctx.Pool(min(workers, len(tasks)) or 1, initializer=_init_worker)
    try:
        for events in pool.imap_unordered(_chunk_events, tasks):
            yield from events
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def _ray_start(ray, cfg: Config) -> bool:
    """Start a local Ray cluster of ``cfg.workers`` CPUs (``cfg.ray == "local"``) or join the
    one at ``cfg.ray``, unless Ray runs already; True if this call started it. A cluster that
    cannot be reached is one line, before anything is written."""
    if ray.is_initialized():
        return False
    kwargs = {"include_dashboard": False, "log_to_driver": False}
    try:
        if cfg.ray == "local":
            ray.init(num_cpus=cfg.workers, **kwargs)
        else:
            _probe(cfg.ray)
            ray.init(address=cfg.ray, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as e:  # no cluster there
        raise ConfigError(f"ray: cannot start or join a cluster at {cfg.ray!r}: {e}") from None
    return True


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds where nothing listens at a ``[ray://]HOST:PORT`` address (ray.init
    retries for a minute or more); other forms (``auto``) are Ray's to resolve."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ConnectionError(f"nothing answers at {host}:{port} ({e})") from None


def _on_ray(ray, tasks: list[dict]):
    """The chunks' events from Ray tasks (one CPU each), chunk by chunk as they finish."""
    remote = ray.remote(num_cpus=1)(_chunk_events)
    refs = [remote.remote(t) for t in tasks]
    try:
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            yield from ray.get(ready[0])
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def _median(xs: list[float]) -> float:
    n = len(xs)
    return xs[n // 2] if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2


def _worst_row(e: dict) -> dict:
    keys = ("episode", "base_id", "at_fault", "contact", "hit_kind", "first_collision")
    keys += ("collided_with", "time_to_collision_s", "n_safe_before", "n_safe_after", "edits")
    keys += ("suite", "recording")
    return {k: e[k] for k in keys}


def _write_scenario(suite: Path, name: str, files: dict[str, bytes]) -> None:
    """One suite folder in ``marl-edit generate``'s format (``files``: name -> bytes), written
    under a hidden name and renamed into place: an interrupted write leaves no partial
    scenario folder."""
    from marl_edit.files import atomic_with

    tmp = suite / f".{name}.partial"
    try:
        tmp.mkdir()
        for fname, data in files.items():
            atomic_with(tmp / fname, lambda t, data=data: Path(t).write_bytes(data))
        tmp.rename(suite / name)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------- outputs
def _fmt_rate(r: dict, key: str) -> str:
    rate, ci = r[f"{key}_rate"], r[f"{key}_ci95"]
    if rate is None:
        return "n/a"
    return f"{rate:.3f} ({ci[0]:.3f}-{ci[1]:.3f})"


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
        f"stressed {sec['stressed']})",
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
            f"{' (interrupted)' if s['interrupted'] else ''}, {s['seconds']['total']} s",
            f"  stressed: collision {_fmt_rate(st, 'collision')}, at fault "
            f"{_fmt_rate(st, 'at_fault')}; {s['invalid_episodes']} invalid episodes left out",
            f"  base ({b['drives']} scenarios): collision {_fmt_rate(b, 'collision')}, at fault "
            f"{_fmt_rate(b, 'at_fault')}; {b['invalid']} invalid",
            f"  suite: {s['suite_scenarios']} failing scenarios in {s['out']}/suite; report "
            f"{s['out']}/report.md",
        ]
    )
