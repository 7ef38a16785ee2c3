"""``marl-edit generate``: run a trained editor and write a replayable scenario suite.

    marl-edit generate --checkpoint CKPT [--scenarios POOL] --n N --out DIR [--greedy]

The editor of ``checkpoint`` (``marl-edit train``; ``default`` = the shipped one) edits base
scenarios of the pool (the one it was trained on unless ``--scenarios`` names another) in a
batched ``EditorVecEnv``; the frozen planner drives each final scene closed-loop. The first
``n`` finished episodes are written, each to ``DIR/suite/<NNNN>_<base id>/``:

- ``scenario.json``: the base scenario id, pool, pool index and episode seed, the env config
  (``env_config``: it rebuilds the pool) and traffic mode, the outcome (collided, at fault,
  first collision step and the agent hit, invalid, n_safe before / after, the return) and its
  recording if any (``marl-edit replay`` re-drives it). An *invalid* episode is one whose drive the planner failed (a plug-in's exception, wrong
  shape or non-finite action, :class:`~marl_edit.planners.CheckedPlanner`): the summary counts
  them (``invalid_episodes``) and leaves them out of the collision rates;
- ``edit_log.json``: the edit log (``marl_edit.edits.log``): replayed on the base it gives
  ``final.scn.safetensors`` bit for bit;
- ``final.scn.safetensors``: the final scenario (``marl_edit.scenario.io``).

Recordings (``DIR/recordings``) follow ``recording`` (default: the episodes with a collision).
``--greedy`` takes the policy's mode (argmax meta-action and pointer, the Gaussian mean), else
it samples (seeded by ``seed``). ``DIR/suite`` must not exist yet: nothing is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode, sanitise


@dataclasses.dataclass(frozen=True)
class Config:
    """Generate a scenario suite with a trained editor."""

    checkpoint: str = "default"
    """An editor checkpoint (``marl-edit train``), or ``default`` (the shipped editor)."""
    scenarios: str | None = None
    """Pool to edit; None = the pool the editor was trained on."""
    n: int = 16
    """Episodes (scenarios) to write."""
    out: str = "suite-out"
    """Output folder (``suite/``, ``recordings/``, ``summary.json``)."""
    greedy: bool = False
    """The policy's mode instead of samples."""
    planner: str | None = None
    """Frozen planner (idm | log | package.module:Class | path/to/file.py:Class); None = the
    one the editor was trained against (its checkpoint's spec)."""
    num_envs: int = 32
    """Episodes run at once."""
    seed: int = 0
    """Env seed (base draws, edit seeds) and the policy's sampling."""
    device: str = "cpu"
    quiet: bool = False
    recording: RecordConfig = RecordConfig(mode=RecordMode.COLLISIONS)
    """Which episodes are recorded; dir None = ``out/recordings``."""

    def __post_init__(self):
        check_int("n", self.n, 1)
        check_planner("planner", self.planner)
        check_int("num_envs", self.num_envs, 1)
        check_int("seed", self.seed, 0)
        if not str(self.out).strip():
            raise ConfigError("out: give a folder")


def default_checkpoint() -> Path:
    """The shipped editor (``marl_edit/assets/editor_highway_idm.pt``)."""
    return Path(__file__).resolve().parents[1] / "assets" / "editor_highway_idm.pt"


def checkpoint_path(spec: str) -> Path:
    return default_checkpoint() if spec == "default" else Path(spec).expanduser()


def build(
    cfg_checkpoint: str,
    scenarios,
    num_envs,
    seed,
    device,
    planner,
    record,
    record_dir,
    *,
    pool_size: int | None = None,
    pool_seed: int | None = None,
):
    """(EditorVecEnv, actor, checkpoint, planner spec) for a checkpoint: the trained env config,
    with the pool (and its size and seed, None = the checkpoint's) / batch / seed / device
    given; ``planner`` None = the checkpoint's."""
    import torch

    from marl_edit.config import build as build_config
    from marl_edit.env import EditorVecEnv, EnvConfig
    from marl_edit.jobs import editor_weights
    from marl_edit.planners import load

    path = checkpoint_path(cfg_checkpoint)
    if not path.is_file():
        raise ConfigError(f"checkpoint: no such file {path}")
    ck = editor_weights.load(path)
    env_cfg = build_config(EnvConfig, ck["env"], f"{path}: env")
    changes = {"num_envs": num_envs, "seed": seed, "device": device, "keep_logs": True}
    if scenarios is not None:
        changes["pool"] = scenarios
    if pool_size is not None:
        changes["pool_size"] = pool_size
    if pool_seed is not None:
        changes["pool_seed"] = pool_seed
    env_cfg = dataclasses.replace(env_cfg, **changes)
    spec = planner if planner is not None else str(ck["planner"])
    frozen = load(spec, device)
    torch.manual_seed(seed)
    env = EditorVecEnv(env_cfg, frozen, record=record, record_dir=record_dir)
    actor, ck = editor_weights.load_actor(path, env.get_observations(), device)
    return env, actor, ck, spec


def suite_entry(env, res, b: int, k: int, *, planner, checkpoint, greedy, ret, recording) -> dict:
    """``scenario.json`` of finished row ``b`` (row ``k`` of ``res.final_scenario``) of an
    ``EditorVecEnv`` step result: the base, the env config and traffic (they rebuild and
    re-drive it: ``marl-edit replay``), the outcome and the recording (module docstring)."""
    from marl_edit.env.core import EDIT_INDEX_BITS

    log, drive = res.finished_logs[b], res.final_rollout
    return {
        "base_id": log.base_id,
        "pool": str(env.cfg.pool_spec),
        "base_index": int(res.base_index[b]),
        "episode_seed": int(res.seed[b]) >> EDIT_INDEX_BITS,
        "planner": planner,
        "checkpoint": str(checkpoint),
        "greedy": greedy,
        "collided": bool(res.collided[b]),
        "at_fault": bool(res.collided_at_fault[b]),
        "invalid": bool(res.invalid[b]),
        "traffic": env.core.traffic.value,
        "first_collision": int(drive.first_collision[k]) if drive is not None else -1,
        "collided_with": int(drive.collided_with[k]) if drive is not None else 0,
        "env_config": to_dict(env.cfg),
        "n_safe_before": int(res.n_safe_base[b]),
        "n_safe_after": int(res.n_safe[b]),
        "return": round(ret, 6),
        "edits": len(log.records),
        "recording": str(recording) if recording is not None else None,
    }


def run(cfg: Config) -> dict:
    """Generate ``cfg.n`` episodes; returns the summary."""
    import torch
    from tqdm import tqdm

    from marl_edit.edits.base import Op
    from marl_edit.files import atomic_text
    from marl_edit.scenario import io as scenario_io

    checks.require_device(cfg.device)
    out = Path(cfg.out).expanduser()
    suite = out / "suite"
    if suite.exists():
        raise ConfigError(
            f"out: {suite} exists already; give a new folder (nothing is overwritten)"
        )
    checks.writable("out", out, folder=True)
    rec = cfg.recording
    env, actor, ck, planner = build(
        cfg.checkpoint,
        cfg.scenarios,
        min(cfg.num_envs, cfg.n),
        cfg.seed,
        cfg.device,
        cfg.planner,
        rec.policy,
        rec.dir if rec.dir is not None else out / "recordings",
    )
    suite.mkdir(parents=True)
    obs = env.get_observations()
    returns = torch.zeros(env.num_envs, dtype=torch.float64)
    written: list[dict] = []
    ops = {o.name.lower(): [0, 0] for o in Op}
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.n, desc="generate", unit="scn", file=sys.stderr, disable=cfg.quiet)
    with torch.inference_mode():
        while len(written) < cfg.n:
            actions = actor(obs, stochastic_output=not cfg.greedy)
            obs, reward, _, _ = env.step(actions)
            res = env.last_result
            returns += reward.double()
            metas = actions[:, 0].long().tolist()
            for meta, ok in zip(metas, res.accepted.tolist(), strict=True):
                if 0 <= meta < len(Op):
                    name = Op(meta).name.lower()
                    ops[name][0] += 1
                    ops[name][1] += bool(ok)
            for k, b in enumerate(res.finished.tolist()):
                if len(written) >= cfg.n:
                    break
                i = len(written)
                log = res.finished_logs[b]
                folder = suite / f"{i:04d}_{sanitise(log.base_id)}"
                folder.mkdir()
                rec_file = env.last_recordings.get(b)
                info = suite_entry(
                    env,
                    res,
                    b,
                    k,
                    planner=planner,
                    checkpoint=checkpoint_path(cfg.checkpoint),
                    greedy=cfg.greedy,
                    ret=float(returns[b]),
                    recording=rec_file,
                )
                atomic_text(folder / "edit_log.json", log.to_json())
                scenario_io.save(res.final_scenario.index([k]), folder / "final.scn.safetensors")
                atomic_text(folder / "scenario.json", json.dumps(info, indent=1))
                written.append(info)
                bar.update(1)
            returns[res.finished] = 0.0
    bar.close()
    n = len(written)
    valid = [w for w in written if not w["invalid"]]  # invalid drives: not in the rates
    n_valid = max(len(valid), 1)
    summary = {
        "checkpoint": str(checkpoint_path(cfg.checkpoint)),
        "trained_iterations": ck["iteration"],
        "pool": str(env.cfg.pool_spec),
        "planner": planner,
        "greedy": cfg.greedy,
        "n": n,
        "invalid_episodes": n - len(valid),
        "collision_rate": round(sum(w["collided"] for w in valid) / n_valid, 6),
        "at_fault_rate": round(sum(w["at_fault"] for w in valid) / n_valid, 6),
        "mean_n_safe_before": round(sum(w["n_safe_before"] for w in written) / n, 6),
        "mean_n_safe_after": round(sum(max(w["n_safe_after"], 0) for w in written) / n, 6),
        "mean_return": round(sum(w["return"] for w in written) / n, 6),
        "mean_edits": round(sum(w["edits"] for w in written) / n, 6),
        "operations": {k: {"chosen": c, "accepted": a} for k, (c, a) in ops.items()},
        "suite": str(suite),
        "recordings": [w["recording"] for w in written if w["recording"]],
        "seconds": round(time.perf_counter() - t0, 2),
        "config": to_dict(cfg),
    }
    atomic_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def report(s: dict) -> str:
    ops = ", ".join(f"{k} {v['accepted']}/{v['chosen']}" for k, v in s["operations"].items())
    return "\n".join(
        [
            f"generate: {s['n']} scenarios from {s['pool']} with {s['checkpoint']} "
            f"({s['trained_iterations'] + 1} iterations trained), planner {s['planner']}"
            f"{', greedy' if s['greedy'] else ''}, {s['seconds']} s",
            f"  collision rate {s['collision_rate']:.3f} (at fault {s['at_fault_rate']:.3f}, "
            f"{s.get('invalid_episodes', 0)} invalid episodes left out); "
            f"n_safe {s['mean_n_safe_before']:.2f} -> {s['mean_n_safe_after']:.2f}; "
            f"mean return {s['mean_return']:.3f}, {s['mean_edits']:.2f} edits",
            f"  accepted / chosen: {ops}",
            f"  suite: {s['suite']}; {len(s['recordings'])} recordings",
        ]
    )
