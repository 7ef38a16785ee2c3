"""``marl-edit generate``: run a trained editor and write a replayable scenario suite.

    marl-edit generate --checkpoint CKPT [--scenarios POOL] --n N --out DIR [--greedy]

The editor of ``checkpoint`` (``marl-edit train``; ``default`` = the shipped one) edits base
scenarios of the pool (the one it was trained on unless ``--scenarios`` names another) in a
batched ``EditorVecEnv``; the frozen planner drives each final scene closed-loop. ``n``
episodes run in chunks of ``num_envs``, one episode per row (a finished row waits:
:func:`~marl_edit.search.episodes.run_chunk`, so no episode length is favoured), chunk j
seeded by (seed, j); each is written (:mod:`marl_edit.suite`) to ``DIR/suite/<NNNN>_<base id>/``:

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
it samples (seeded by ``seed``). ``DIR`` must be new, empty or a folder of this job
(:mod:`marl_edit.jobs.outputs`), and ``DIR/suite`` must not exist yet: nothing is overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import MAX_BATCH, MAX_EPISODES, check_int
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.record.policy import RecordMode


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
        check_int("n", self.n, 1, high=MAX_EPISODES)
        check_planner("planner", self.planner)
        check_int("num_envs", self.num_envs, 1, high=MAX_BATCH)
        check_int("seed", self.seed, 0)
        if not str(self.out).strip():
            raise ConfigError("out: give a folder")


def run(cfg: Config) -> dict:
    """Generate ``cfg.n`` episodes; returns the summary."""
    checks.require_device(cfg.device)
    # a failed run leaves no half-made folder behind
    with outputs.claimed_with("out", cfg.out, "generate", record_dir=cfg.recording.dir) as claim:
        out = claim.path
        if (out / "suite").exists():
            raise ConfigError(
                f"out: {out / 'suite'} exists already; give a new folder (nothing is overwritten)"
            )
        return _generate(cfg, out)


def _generate(cfg: Config, out: Path) -> dict:
    """:func:`run` in its claimed folder ``out``."""
    import torch
    from tqdm import tqdm

    from marl_edit import suite as suite_io
    from marl_edit.edits.base import Op
    from marl_edit.files import atomic_text
    from marl_edit.search.editors import actor_editor, checkpoint_path, editor_env
    from marl_edit.search.episodes import chunk_seed, edit_ops, plan_chunks, run_chunk

    suite = out / "suite"
    rec = cfg.recording
    record_dir = rec.dir if rec.dir is not None else out / "recordings"
    chunks = plan_chunks(cfg.n, cfg.num_envs)

    def chunk_env(j: int, pool):
        return editor_env(
            cfg.checkpoint,
            scenarios=cfg.scenarios,
            num_envs=chunks[j][2],
            seed=chunk_seed(cfg.seed, j),
            device=cfg.device,
            planner=cfg.planner,
            record=rec.policy,
            record_dir=record_dir,
            pool=pool,
        )

    first = chunk_env(0, None)  # a bad checkpoint or planner fails before anything is written
    suite.mkdir(parents=True)
    written: list[dict] = []
    ops = {o.name.lower(): [0, 0] for o in Op}
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.n, desc="generate", unit="scn", file=sys.stderr, disable=cfg.quiet)
    for j, start, _ in chunks:
        seed = chunk_seed(cfg.seed, j)
        env, actor, ck, planner = first if j == 0 else chunk_env(j, first[0].core.pool)
        env.episodes_finished = start
        editor = actor_editor(actor, cfg.greedy)
        for ep in run_chunk(env, editor, torch.Generator().manual_seed(seed), start=start):
            for name, ok in edit_ops(ep.log):
                if name in ops:
                    ops[name][0] += 1
                    ops[name][1] += ok
            info = suite_io.entry(
                env,
                ep.result,
                ep.row,
                ep.k,
                planner=planner,
                checkpoint=checkpoint_path(cfg.checkpoint),
                greedy=cfg.greedy,
                ret=ep.ret,
                recording=env.last_recordings.get(ep.row),
            )
            name = suite_io.folder_name(ep.index, ep.log.base_id)
            suite_io.write(suite, name, info, ep.log.to_json(), ep.final())
            written.append(info)
            bar.update(1)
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
