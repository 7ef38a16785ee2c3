"""``marl-edit stress``: stress-test a planner with a trained editor against its unedited base rate.

    marl-edit stress [--planner SPEC] [--scenarios POOL] [--episodes N] [--seed S] [--out DIR]

1. **Base rate.** The planner drives every base scenario of the editor's pool (or of
   ``--scenarios``) closed loop, unedited, in the env's traffic mode (``sim.rollout``, batched):
   collision and at-fault rates with 95 % Wilson intervals, invalid drives (the planner failed,
   :class:`~marl_edit.planners.CheckedPlanner`) counted apart.
2. **Stressed.** The editor of ``checkpoint`` (``default`` = the shipped one) runs ``episodes``
   editing episodes in a batched ``EditorVecEnv`` (as ``marl-edit generate`` does); the planner
   drives each final scene. Every *failing* episode (a collision on a valid drive) is written to
   ``DIR/suite/<NNNN>_<base id>/`` (NNNN = the episode number, as in its recording's name) in
   ``marl-edit generate``'s format, so ``marl-edit replay DIR`` re-drives and checks them.
3. **Report.** ``DIR/report.json`` and ``DIR/report.md``: at-fault and all-collision rates with
   95 % intervals, stressed and base (and the base rate over the bases the episodes drew);
   contact types; the solvable share of the collisions (some anchor still safe after the edits,
   n_safe > 0); time to collision ((first_collision + 1) * dt after t_now: the overlap is first
   seen at the end of step ``first_collision``); realism (speed / accel / jerk JSD of the final
   scenarios' other vehicles against the base scenarios', on edges fitted on the bases; rule
   violation rates, finals vs bases); edits chosen / accepted per operation; invalid episodes;
   wall time and planner rollouts used; the worst scenarios (at fault first, then the earliest
   collision, then the fewest safe anchors) with their suite folder and recording.
   ``DIR/summary.png``: the rates with their intervals, the edit histogram and the worst case's
   bird's-eye view (``DIR/worst.png``, the recording's PNG view when it was recorded).
4. Recordings (``DIR/recordings``) follow ``recording`` (default: the episodes with a collision).

Every draw is seeded by ``seed`` (the env's base draws and edit seeds, the policy's samples):
the same command gives the same report except the wall times (``seconds``). Ctrl-C writes the
report of the episodes done so far (``"interrupted": true``) and exits with code 130; the suite
holds only complete scenario folders. An ``--out`` that holds a ``report.json`` or a ``suite/``
is refused: nothing is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode, sanitise

BASE_CHUNK = 64
"""Base scenarios driven per batched rollout."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Stress-test a planner: the editor's failing scenarios and rates vs the unedited base."""

    planner: str = "idm"
    """Planner under test (idm | log | ppo | il | package.module:Class | path/to/file.py:Class)."""
    scenarios: str | None = None
    """Pool (highway | merge | intersection | commonroad:PATH); None = the editor's own."""
    episodes: int = 128
    """Stressed editing episodes."""
    seed: int = 0
    """Base draws, edit seeds and the policy's samples."""
    out: str = "stress-out"
    """Output folder (``report.json``, ``report.md``, ``summary.png``, ``suite/``,
    ``recordings/``); refused if it holds a report or a suite."""
    checkpoint: str = "default"
    """An editor checkpoint (``marl-edit train``), or ``default`` (the shipped editor)."""
    greedy: bool = False
    """The policy's mode instead of samples."""
    num_envs: int = 32
    """Episodes run at once."""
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
        if not str(self.out).strip():
            raise ConfigError("out: give a folder")


# ----------------------------------------------------------------------------- statistics
def _ci(k: int, n: int) -> list[float] | None:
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
        "collision_ci95": _ci(col, n),
        "at_fault": fault,
        "at_fault_rate": _rate(fault, n),
        "at_fault_ci95": _ci(fault, n),
    }


def contacts(rows: list[dict]) -> dict[str, int]:
    """Contact type -> count over the collisions of valid drives."""
    from marl_edit.sim.contact import Contact

    out = {c.name.lower(): 0 for c in Contact if c != Contact.NONE}
    for r in rows:
        if r["collided"] and not r["invalid"]:
            out[r["contact"]] = out.get(r["contact"], 0) + 1
    return out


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


def _tracks(sc):
    """(xy [B, N-1, T, 2], valid [B, N-1, T]) of the vehicles other than the AV."""
    from marl_edit.scenario import AgentType

    veh = sc.agent_type <= int(AgentType.MOTORCYCLE)
    return sc.agent_xy[:, 1:].double(), (sc.agent_valid & veh[..., None])[:, 1:]


def realism(base, finals) -> dict:
    """Speed / accel / jerk JSD [bits] of the finals' other vehicles against the bases' (edges
    fitted on the bases), and rule-violation rates (share of agents breaking each rule at least
    once) of both."""
    from marl_edit.metrics import fit_motion_edges, motion_jsd, rule_violation_rate

    out: dict = {"jsd": None, "rule_violations": None}
    if finals is None:
        return out
    bxy, bvalid = _tracks(base)
    fxy, fvalid = _tracks(finals)
    try:
        edges = fit_motion_edges(bxy, bvalid, base.dt, fitted_on="stress base scenarios")
        jsd = motion_jsd(bxy, bvalid, fxy, fvalid, base.dt, edges)
        out["jsd"] = {k: round(v, 6) for k, v in jsd.items()}
    except ValueError as e:  # too few valid samples (tiny pools)
        out["jsd_error"] = str(e)

    def violations(sc) -> dict:
        tot = None
        for s in range(0, sc.batch_size, BASE_CHUNK):
            r = rule_violation_rate(sc.index(list(range(s, min(s + BASE_CHUNK, sc.batch_size)))))
            tot = r if tot is None else {k: tot[k] + r[k] for k in r}
        return {
            k: (None if math.isnan(v.agent_rate) else round(v.agent_rate, 6))
            for k, v in tot.items()
        }

    out["rule_violations"] = {"base": violations(base), "stressed": violations(finals)}
    return out


# ----------------------------------------------------------------------------- the job
def run(cfg: Config) -> dict:
    """Base rate, stressed episodes, suite and report (module docstring); returns the summary.
    A KeyboardInterrupt writes the partial report, then propagates (the CLI exits 130)."""
    from marl_edit.planners import load

    checks.require_device(cfg.device)
    out = checks.writable("out", Path(cfg.out).expanduser(), folder=True)
    for name in ("report.json", "suite"):
        if (out / name).exists():
            raise ConfigError(
                f"out: {out / name} exists already; give a new folder (nothing is overwritten)"
            )
    from marl_edit.jobs import generate

    rec = cfg.recording
    t0 = time.perf_counter()
    env, actor, ck, spec = generate.build(
        cfg.checkpoint,
        cfg.scenarios,
        min(cfg.num_envs, cfg.episodes),
        cfg.seed,
        cfg.device,
        cfg.planner,
        rec.policy,
        rec.dir if rec.dir is not None else out / "recordings",
    )
    (out / "suite").mkdir(parents=True)
    state = _State(cfg, env, spec, out, t0, ck)
    try:
        state.run_base(load(spec, cfg.device))
        state.run_stressed(actor)
    except KeyboardInterrupt:
        state.interrupted = True
        state.write()
        raise
    return state.write()


class _State:
    """What a stress run has gathered so far (a partial run writes it as it stands)."""

    def __init__(self, cfg: Config, env, spec: str, out: Path, t0: float, ck: dict):
        self.cfg, self.env, self.spec, self.out, self.t0, self.ck = cfg, env, spec, out, t0, ck
        self.base: list[dict] = []
        self.episodes: list[dict] = []
        self.finals: list = []
        self.ops: dict[str, list[int]] = {}
        self.interrupted = False
        self.seconds = {"base": 0.0, "stressed": 0.0}
        self.rollouts = {"base": 0, "stressed": 0}

    # ------------------------------------------------------------------------- phases
    def run_base(self, planner) -> None:
        t = time.perf_counter()
        self.base = base_drives(self.env.core.pool, planner, self.env.core.traffic)
        self.rollouts["base"] = len(self.base)
        self.seconds["base"] = round(time.perf_counter() - t, 2)

    def run_stressed(self, actor) -> None:
        import torch
        from tqdm import tqdm

        from marl_edit.edits.base import Op
        from marl_edit.jobs.editor_eval import actor_editor

        self.ops = {o.name.lower(): [0, 0] for o in Op}
        env, cfg = self.env, self.cfg
        editor = actor_editor(actor, cfg.greedy)
        g = torch.Generator().manual_seed(cfg.seed)
        obs = env.get_observations()
        returns = torch.zeros(env.num_envs, dtype=torch.float64)
        t = time.perf_counter()
        bar = tqdm(total=cfg.episodes, desc="stress", unit="ep", file=sys.stderr, disable=cfg.quiet)
        try:
            while len(self.episodes) < cfg.episodes:
                obs, reward, _, _ = env.step(editor(obs, g))
                res = env.last_result
                returns += reward.double()
                self.rollouts["stressed"] += int(res.finished.numel())
                for k, b in enumerate(res.finished.tolist()):
                    if len(self.episodes) >= cfg.episodes:  # beyond N: not counted, not kept
                        extra = env.last_recordings.get(b)
                        if extra is not None:
                            Path(extra).unlink(missing_ok=True)
                        continue
                    self._episode(res, k, b, float(returns[b]))
                    bar.update(1)
                returns[res.finished] = 0.0
                self.seconds["stressed"] = round(time.perf_counter() - t, 2)
        finally:
            bar.close()
            self.seconds["stressed"] = round(time.perf_counter() - t, 2)

    def _episode(self, res, k: int, b: int, ret: float) -> None:
        """Count finished row ``b`` (row ``k`` of the finals); write it to the suite if it failed."""
        from marl_edit.edits.base import Op
        from marl_edit.jobs.generate import suite_entry

        env, i = self.env, len(self.episodes)
        log = res.finished_logs[b]
        final = res.final_scenario.index([k])
        drive = res.final_rollout
        row = {"episode": i, "base_id": log.base_id, "base_index": int(res.base_index[b])}
        if drive is not None:
            row.update(_drive_row(drive, k, final.dt))
        else:  # use_collision off: no drive
            row.update(collided=False, at_fault=False, invalid=False, first_collision=-1)
            row.update(collided_with=0, contact="none", time_to_collision_s=None)
        rec_file = env.last_recordings.get(b)
        row.update(
            n_safe_before=int(res.n_safe_base[b]),
            n_safe_after=int(res.n_safe[b]),
            edits=len(log.records),
            accepted_edits=sum(bool(r.accepted) for r in log.records),
            base_collided=self.base[row["base_index"]]["collided"] if self.base else None,
            suite=None,
            recording=self._rel(rec_file),
        )
        for r in log.records:
            name = Op(r.op).name.lower() if 0 <= r.op < len(Op) else "invalid"
            counts = self.ops.setdefault(name, [0, 0])
            counts[0] += 1
            counts[1] += bool(r.accepted)
        if row["collided"] and not row["invalid"]:
            info = suite_entry(
                env,
                res,
                b,
                k,
                planner=self.spec,
                checkpoint=self._checkpoint(),
                greedy=self.cfg.greedy,
                ret=ret,
                recording=rec_file,
            )
            info.update(episode=i, contact=row["contact"])
            name = f"{i:04d}_{sanitise(log.base_id)}"
            _write_scenario(self.out / "suite", name, info, log, final)
            row["suite"] = f"suite/{name}"
        self.finals.append(final)
        self.episodes.append(row)

    def _checkpoint(self) -> Path:
        from marl_edit.jobs.generate import checkpoint_path

        return checkpoint_path(self.cfg.checkpoint)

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
        from marl_edit.scenario import Scenario

        eps, cfg = self.episodes, self.cfg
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
        finals = Scenario.stack(self.finals) if self.finals else None
        pool = self.env.core.pool
        return {
            "interrupted": self.interrupted,
            "planner": self.spec,
            "checkpoint": str(self._checkpoint()),
            "trained_iterations": self.ck["iteration"],
            "pool": str(self.env.cfg.pool_spec),
            "pool_size": pool.size,
            "traffic": self.env.core.traffic.value,
            "greedy": cfg.greedy,
            "seed": cfg.seed,
            "episodes_requested": cfg.episodes,
            "episodes": len(eps),
            "invalid_episodes": sum(e["invalid"] for e in eps),
            "stressed": rates(eps),
            "base": rates(self.base),
            "base_drawn": rates(drawn),
            "new_failures": sum(not e["base_collided"] for e in fails if self.base),
            "contacts": {"stressed": contacts(eps), "base": contacts(self.base)},
            "solvable_share": _rate(sum(e["n_safe_after"] > 0 for e in fails), len(fails)),
            "time_to_collision_s": {
                "mean": round(sum(ttc) / len(ttc), 6) if ttc else None,
                "median": round(_median(ttc), 6) if ttc else None,
            },
            "mean_n_safe_before": _rate(sum(e["n_safe_before"] for e in eps), len(eps)),
            "mean_n_safe_after": _rate(sum(max(e["n_safe_after"], 0) for e in eps), len(eps)),
            "mean_edits": _rate(sum(e["edits"] for e in eps), len(eps)),
            "realism": realism(pool.scenarios, finals),
            "operations": {k: {"chosen": c, "accepted": a} for k, (c, a) in self.ops.items()},
            "planner_rollouts": {**self.rollouts, "total": sum(self.rollouts.values())},
            "worst": [_worst_row(e) for e in worst],
            "suite": "suite",
            "suite_scenarios": len(fails),
            "recordings": [e["recording"] for e in eps if e["recording"]],
            "episode_rows": eps,
            "out": str(self.out),
            "seconds": {**self.seconds, "total": round(time.perf_counter() - self.t0, 2)},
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


def _median(xs: list[float]) -> float:
    n = len(xs)
    return xs[n // 2] if n % 2 else (xs[n // 2 - 1] + xs[n // 2]) / 2


def _worst_row(e: dict) -> dict:
    keys = ("episode", "base_id", "at_fault", "contact", "first_collision", "collided_with")
    keys += ("time_to_collision_s", "n_safe_before", "n_safe_after", "edits", "suite", "recording")
    return {k: e[k] for k in keys}


def _write_scenario(suite: Path, name: str, info: dict, log, final) -> None:
    """One suite folder in ``marl-edit generate``'s format, written under a hidden name and
    renamed into place: an interrupted write leaves no partial scenario folder."""
    from marl_edit.files import atomic_text
    from marl_edit.scenario import io as scenario_io

    tmp = suite / f".{name}.partial"
    try:
        tmp.mkdir()
        atomic_text(tmp / "edit_log.json", log.to_json())
        scenario_io.save(final, tmp / "final.scn.safetensors")
        atomic_text(tmp / "scenario.json", json.dumps(info, indent=1))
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


def markdown(s: dict) -> str:
    """``report.md``: the summary as Markdown tables."""
    lines = [
        f"# marl-edit stress: {s['planner']} on {s['pool']}",
        "",
        f"Editor `{s['checkpoint']}` ({s['trained_iterations'] + 1} iterations trained"
        f"{', greedy' if s['greedy'] else ''}), traffic `{s['traffic']}`, seed {s['seed']}: "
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
            "| episode | base | at fault | contact | t [s] | n_safe after | suite | recording |",
            "|---:|---|---|---|---:|---:|---|---|",
        ]
        for w in s["worst"]:
            lines.append(
                f"| {w['episode']} | {w['base_id']} | {'yes' if w['at_fault'] else 'no'} | "
                f"{w['contact']} | {w['time_to_collision_s']} | {w['n_safe_after']} | "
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
        f"{pr['base']} base)",
        f"- wall time [s]: {sec['total']} (base {sec['base']}, stressed {sec['stressed']})",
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
