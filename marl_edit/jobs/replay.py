"""``marl-edit replay``: re-drive a suite's scenarios and check their recorded outcomes.

    marl-edit replay DIR/suite/<id> [--planner SPEC]     # one scenario
    marl-edit replay DIR [--planner SPEC]                # every scenario of DIR/suite (or DIR)

A suite scenario (``marl-edit generate``) is a folder with ``scenario.json``, ``edit_log.json``
and ``final.scn.safetensors``. Replay:

1. rebuilds the base scenario from the recorded pool (``env_config``, ``base_index``) and applies
   the edit log to it (``edits.log.replay``): the result must equal ``final.scn.safetensors``
   bit for bit (``check_log``; off skips the pool);
2. drives the final scenario closed loop with the planner (the recorded spec unless
   ``--planner`` names another) in the recorded traffic mode (``sim.rollout``), as the editing
   env drove it;
3. compares collided, at fault, the first collision step and the agent hit with the recording.
   With the recorded planner they must all agree (``reproduced``); with another planner the
   outcome is reported, not compared.

Every scenario's files are checked before any drive (:mod:`marl_edit.suite`: ``scenario.json``
against its schema, the final scenario, the edit log against the scene); then the pool's own
checks (``env_config`` builds, ``base_index`` is in the pool and names ``base_id``) and the
recorded planner loads as each scenario replays. A scenario that fails one is *refused*: its
line names the file, the field and the value (``REFUSED`` in the report, in the summary's
``refused``), the other scenarios still replay, and the job exits 1 (:func:`exit_code`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Annotated

import tyro

from marl_edit import suite
from marl_edit.config import ConfigError
from marl_edit.errors import MarlEditError, short_repr
from marl_edit.suite import LOG_FILE, SCENARIO_FILE, SuiteError

OUTCOME = ("collided", "at_fault", "first_collision", "collided_with")
"""The outcome fields that must agree with the recorded planner."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Re-drive suite scenarios and check that the recorded outcomes reproduce."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO_OR_SUITE")] = ""
    """A suite scenario folder (with scenario.json), or a folder of them (DIR or DIR/suite)."""
    planner: str | None = None
    """Planner spec; None = the one each scenario was generated against."""
    check_log: bool = True
    """Also replay each edit log on its base scenario and require the final scenario bit for
    bit (loads the recorded pool)."""
    device: str = "cpu"


def check_files(folder: Path, cfg: Config):
    """Read and check one suite scenario's files (module docstring); returns (scenario, final
    scene, edit log or None where ``check_log`` is off). A :class:`SuiteError` (or another
    :class:`~marl_edit.errors.MarlEditError`) names the file, the field and the value."""
    scn = suite.read(folder)
    final = scn.final(cfg.device)
    log = scn.log(final.num_agents) if cfg.check_log else None
    return scn, final, log


def replay_one(folder: Path, cfg: Config, planners: dict, pools: dict) -> dict:
    """Replay one suite scenario (module docstring); returns its row. A file or field that
    does not check is a :class:`~marl_edit.errors.MarlEditError` naming it."""
    import torch

    from marl_edit.edits.log import replay as replay_log
    from marl_edit.planners import load
    from marl_edit.scenario.scenario import FIELDS
    from marl_edit.sim.rollout import rollout
    from marl_edit.sim.traffic import TrafficMode

    scn, final, log = check_files(folder, cfg)
    info = scn.entry
    where = folder / SCENARIO_FILE
    log_ok = None
    if log is not None:
        pool, env_cfg = suite.pool_for(info["env_config"], where, pools)
        n = pool.scenarios.batch_size
        if info["base_index"] >= n:
            raise SuiteError(
                f"{where}: field 'base_index' is {info['base_index']}, expected a scenario of "
                f"the pool: 0..{n - 1}"
            )
        base = pool.scenarios.index([info["base_index"]])
        if base.scenario_id and base.scenario_id[0] != info["base_id"]:
            raise SuiteError(
                f"{where}: field 'base_id' is {short_repr(info['base_id'])}, but base_index "
                f"{info['base_index']} is {short_repr(base.scenario_id[0])} in the pool"
            )
        if base.num_agents != final.num_agents:
            raise SuiteError(
                f"{where}: field 'env_config.max_agents' gives base scenes of {base.num_agents} "
                f"agent slots, but {suite.FINAL_FILE} has {final.num_agents}"
            )
        again = replay_log(base, log, env_cfg.edits, where=str(folder / LOG_FILE))
        log_ok = all(
            torch.equal(getattr(again, k), getattr(final, k).to(getattr(again, k).device))
            for k in FIELDS
        )
    spec = cfg.planner if cfg.planner is not None else info["planner"]
    if spec not in planners:
        try:
            planners[spec] = load(spec, cfg.device)
        except MarlEditError as e:  # a recorded spec: each of its scenarios is refused
            planners[spec] = SuiteError(f"{where}: field 'planner': {e}")
    planner = planners[spec]
    if isinstance(planner, SuiteError):
        raise planner
    traffic = TrafficMode(info["traffic"])  # checked by suite.read
    with torch.no_grad():
        out = rollout(final, planner, traffic=traffic)
    invalid = bool(out.invalid[0])
    got = {
        "collided": bool(out.collided[0]) and not invalid,
        "at_fault": bool(out.collided_at_fault[0]) and not invalid,
        "first_collision": int(out.first_collision[0]),
        "collided_with": int(out.collided_with[0]),
    }
    same_planner = spec == info["planner"]
    row = {
        "scenario": folder.name,
        "planner": spec,
        "recorded": {k: info[k] for k in OUTCOME},
        "replayed": got,
        "invalid": invalid,
        "log_replays": log_ok,
        "compared": same_planner,
    }
    differs = [f"{k}: {info[k]!r} -> {got[k]!r}" for k in OUTCOME if got[k] != info[k]]
    if invalid != bool(info["invalid"]):
        differs.append(f"invalid: {info['invalid']!r} -> {invalid!r}")
    row["differs"] = differs if same_planner else []
    row["reproduced"] = not differs if same_planner else None
    return row


def run(cfg: Config) -> dict:
    """Replay every scenario ``cfg.path`` names; returns the summary."""
    from marl_edit.jobs import checks

    checks.require_device(cfg.device)
    if not cfg.path.strip():
        raise ConfigError("path: give a suite scenario folder or a suite folder")
    folders = suite.folders(Path(cfg.path).expanduser())
    refused: dict[Path, str] = {}  # folder -> the error line naming its file, field and value
    for f in folders:  # every file checked before any drive
        try:
            check_files(f, cfg)
        except MarlEditError as e:
            refused[f] = " ".join(str(e).split())  # one line
    t0 = time.perf_counter()
    planners: dict = {}
    if cfg.planner is not None:
        from marl_edit.planners import load

        planners[cfg.planner] = load(cfg.planner, cfg.device)  # a bad spec fails first
    pools: dict = {}
    rows = []
    for f in folders:
        if f in refused:
            continue
        try:
            rows.append(replay_one(f, cfg, planners, pools))
        except MarlEditError as e:
            refused[f] = " ".join(str(e).split())  # one line
    compared = [r for r in rows if r["compared"]]
    bad = [{"scenario": f.name, "error": refused[f]} for f in folders if f in refused]
    checked = bool(compared or bad)
    return {
        "path": str(cfg.path),
        "scenarios": len(folders),
        "compared": len(compared),
        "reproduced": sum(bool(r["reproduced"]) for r in compared),
        "all_reproduced": all(r["reproduced"] for r in compared) and not bad if checked else None,
        "logs_checked": sum(r["log_replays"] is not None for r in rows),
        "logs_replay": sum(bool(r["log_replays"]) for r in rows),
        "collisions": sum(r["replayed"]["collided"] for r in rows),
        "at_fault": sum(r["replayed"]["at_fault"] for r in rows),
        "invalid_episodes": sum(r["invalid"] for r in rows),
        "refused": bad,
        "seconds": round(time.perf_counter() - t0, 2),
        "rows": rows,
    }


def exit_code(s: dict) -> int:
    """1 when a scenario was refused (a file or field that does not check), or replayed with
    its recorded planner differs from its recording, or its edit log does not replay (the CLI
    exits with it: a check that fails is not a success; each one's line goes to stderr), else
    0."""
    import sys

    bad = mismatches(s)
    for line in bad:
        print(f"marl-edit replay: {line}", file=sys.stderr)
    return 1 if bad else 0


def mismatches(s: dict) -> list[str]:
    """One line per scenario that differs (``DIFFERS``: its name and the fields, recorded ->
    replayed) or was refused (``REFUSED``: its name and the error, which names the file, the
    field and the value)."""
    out = []
    for r in s["rows"]:
        what = list(r.get("differs") or [])
        if r["log_replays"] is False:
            what.append("edit_log: does not replay to final.scn.safetensors")
        if what:
            out.append(f"DIFFERS {r['scenario']}: {'; '.join(what)}")
    out += [f"REFUSED {r['scenario']}: {r['error']}" for r in s.get("refused", ())]
    return out


def report(s: dict) -> str:
    """The summary as text: one line per scenario, then the totals."""
    lines = []
    for r in s["rows"]:
        g = r["replayed"]
        what = "collision" if g["collided"] else "no collision"
        if g["collided"]:
            hit = g["collided_with"]
            hit = f"agent {hit}" if hit > 0 else f"region {-hit - 1}"
            what += f" at step {g['first_collision']} with {hit}"
            what += " (at fault)" if g["at_fault"] else ""
        if r["invalid"]:
            what = "INVALID drive (the planner failed)"
        check = {True: "reproduced", False: "DIFFERS from the recording", None: "not compared"}
        if r.get("differs"):
            check[False] += f" ({', '.join(r['differs'])})"
        log = {True: "; edit log replays", False: "; edit log DIFFERS", None: ""}[r["log_replays"]]
        lines.append(f"{r['scenario']}: {r['planner']}: {what}; {check[r['reproduced']]}{log}")
    refused = s.get("refused", ())
    lines += [f"{r['scenario']}: REFUSED: {r['error']}" for r in refused]
    n = f"{s['scenarios']} scenarios" + (f" ({len(refused)} refused)" if refused else "")
    lines.append(
        f"replay: {n}, {s['collisions']} collisions ({s['at_fault']} at "
        f"fault, {s['invalid_episodes']} invalid); {s['reproduced']}/{s['compared']} reproduced "
        f"with their recorded planner; {s['logs_replay']}/{s['logs_checked']} edit logs replay; "
        f"{s['seconds']} s"
    )
    return "\n".join(lines)
