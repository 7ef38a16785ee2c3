"""``marl-edit train``: the editor learns, PPO with rsl-rl on the batched ``EditorVecEnv``.

rsl-rl's unmodified ``OnPolicyRunner`` trains the hybrid actor / critic of
:mod:`marl_edit.models.editor_policy` (VectorNet encoder, optionally initialised from
``marl-edit pretrain forecast``; masked meta-action, agent pointer, squashed Gaussian
parameters) against the frozen planner of the config, which drives every finished episode's
closed-loop rollout inside the env (the collision term). The loop is
:class:`marl_edit.training.editor.EditorTrainer`; this job checks the config, builds the env
and writes the summary.

Outputs in ``output`` (default ``$MARL_EDIT_CACHE/train/<pool>``; new, empty or a folder of this
job, :mod:`marl_edit.jobs.outputs`):

- ``tb/``: TensorBoard (rsl-rl's writer): every reward term (``reward/<term>``), the episode
  collision rate, at-fault rate, n_safe and solvable share (``episode/...``), the acceptance
  rate per operation (``accept/<op>``) and the edit-type histogram (``action/op_<op>``: the share
  of rows choosing each operation), mean episode length, steps/s (``Performance/``), the
  policy's entropy per part (``Policy/entropy_meta|pointer|params``), losses;
- ``checkpoints/editor_<it>.pt`` every ``save_interval`` iterations and at the end
  (:mod:`marl_edit.models.editor_weights`, ``torch.load(weights_only=True)``), ``editor.pt`` a copy
  of the last; ``--resume CKPT`` continues from it with the iteration count, the optimizer and the
  random state (the envs restart their episodes);
- ``recordings/`` per ``record`` (off by default).

Seeds: ``seed`` seeds torch's global generator (rsl-rl's action sampling and minibatch order) and
the env (``env.seed``): the same config gives the same weights on the CPU with the same thread
count. Several GPUs: rsl-rl's own multi-GPU training, started by ``torchrun`` (README).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_int
from marl_edit.env.config import EnvConfig, PoolSpec
from marl_edit.files import atomic_text
from marl_edit.jobs import checks, outputs
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.models.editor_weights import PolicyConfig
from marl_edit.training.editor import (
    EditorTrainer,
    EpisodeStats,
    distributed_device,
    init_checkpoint,
)
from marl_edit.training.ppo import PPOConfig, rsl_rl_prints

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "editor_highway.yaml"
"""The YAML file ``marl-edit train`` reads when ``--config`` is not given (if it exists)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Train the editor with PPO (rsl-rl) against a frozen planner."""

    iterations: int = 100
    """PPO iterations to run (more after ``--resume``)."""
    planner: str = "idm"
    """The frozen AV planner (drives each finished episode's closed-loop rollout): idm | log |
    package.module:Class | path/to/file.py:Class (:func:`marl_edit.planners.load`)."""
    seed: int = 0
    """Seeds torch (sampling, minibatches); the env has its own ``env.seed``."""
    save_interval: int = 25
    """A checkpoint every this many iterations (and at the end)."""
    output: str | None = None
    """Output folder; None = ``$MARL_EDIT_CACHE/train/<pool>``."""
    resume: str | None = None
    """An editor checkpoint to continue from (iteration count, optimizer, random state)."""
    init: str | None = None
    """An editor checkpoint whose weights start this run (fine-tuning): its actor, and its
    critic where it holds one (a shipped, slimmed editor does not: the critic starts fresh);
    iteration 0, a fresh optimizer, this config's seeds. ``default`` = the shipped editor. Its
    policy must be built like ``policy`` (a mismatch names the field); its env may differ
    (another pool, another planner: that is what fine-tuning is for)."""
    device: str = "cpu"
    """cpu | cuda | cuda:N (the env and the policy)."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    progress: bool = True
    """Print one line per iteration on stderr."""
    install: bool = False
    """Also write the final actor (no critic, no optimizer: a few hundred kB) over the package's
    shipped editor, ``marl_edit/assets/editor_highway_idm.pt``."""
    env: EnvConfig = EnvConfig(num_envs=64)
    """The editing environment (pool, operations, reward terms, L_max, num_envs)."""
    ppo: PPOConfig = PPOConfig()
    policy: PolicyConfig = PolicyConfig()
    recording: RecordConfig = RecordConfig()
    """Which training episodes are recorded (default off); dir None = ``output/recordings``."""

    def __post_init__(self):
        check_int("iterations", self.iterations, 1)
        check_planner("planner", self.planner)
        check_int("seed", self.seed, 0)
        check_int("save_interval", self.save_interval, 1)
        check_int("threads", self.threads, 0)
        if self.init is not None and self.resume is not None:
            raise ConfigError(
                "init and resume: give one (init starts at iteration 0, resume continues)"
            )
        if self.env.num_envs * self.ppo.num_steps_per_env < self.ppo.num_mini_batches:
            raise ConfigError(
                f"ppo.num_mini_batches ({self.ppo.num_mini_batches}) exceeds the rollout "
                f"(env.num_envs x ppo.num_steps_per_env = "
                f"{self.env.num_envs * self.ppo.num_steps_per_env} samples)"
            )

    def output_dir(self) -> Path:
        if self.output is not None:
            return Path(self.output).expanduser()
        from marl_edit.record.policy import sanitise
        from marl_edit.sources.highway import default_cache_dir

        return default_cache_dir() / "train" / sanitise(str(PoolSpec.parse(self.env.pool)))


def run(cfg: Config) -> dict:
    """Train; returns the summary (iterations, the last iteration's episode statistics, files)."""
    from marl_edit.planners import load

    checks.require_device(cfg.device)
    planner = load(cfg.planner, cfg.device)  # a bad spec fails before any folder is made
    rec_dir = cfg.recording.dir
    with outputs.claimed_with(
        "output", cfg.output_dir(), "train", record_dir=rec_dir, legacy=LEGACY
    ) as claim:
        return _train(cfg, planner, claim.path)


LEGACY = outputs.legacy_holding(
    "checkpoints", ("checkpoints", "editor.pt", "tb", "summary.json", "recordings")
)
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def _train(cfg: Config, planner, out: Path) -> dict:
    """:func:`run` in its claimed folder ``out``."""
    import torch

    from marl_edit.env import EditorVecEnv
    from marl_edit.models import editor_weights

    if cfg.resume is None and (out / "editor.pt").exists():
        raise ConfigError(
            f"output: {out} holds a trained editor already (editor.pt); give --resume "
            f"{out / 'editor.pt'} to continue it, or another output folder (nothing is overwritten)"
        )
    resume = None
    if cfg.resume is not None:  # "path": the file named where its weights do not fit
        resume = {**editor_weights.load(cfg.resume), "path": cfg.resume}
    init = init_checkpoint(cfg.init, cfg.policy)
    if resume is not None and resume["env"] != to_dict(cfg.env):
        from marl_edit.checkpoint import first_difference

        diff = first_difference(resume["env"], to_dict(cfg.env))
        raise ConfigError(
            f"resume {cfg.resume}: trained with another env config (field 'env.{diff}')"
        )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device, rank = distributed_device(cfg.device)
    torch.manual_seed(cfg.seed + rank)
    env_cfg = dataclasses.replace(cfg.env, device=device, seed=cfg.env.seed + rank)
    rec = cfg.recording
    record_dir = rec.dir if rec.dir is not None else out / "recordings"
    env = EditorVecEnv(env_cfg, planner, record=rec.policy, record_dir=record_dir)
    with rsl_rl_prints(cfg.progress):
        trainer = EditorTrainer(
            env,
            out,
            policy=cfg.policy,
            ppo=cfg.ppo,
            planner=cfg.planner,
            env_config=to_dict(cfg.env),
            save_interval=cfg.save_interval,
            device=cfg.device,
            resume=resume,
            init=init,
            progress=cfg.progress,
        )
        result = trainer.learn(cfg.iterations)
        installed = None
        if cfg.install:
            from marl_edit.search.editors import SHIPPED_EDITOR

            installed = str(editor_weights.slim(result.editor, SHIPPED_EDITOR))
    summary = _summary(cfg, result, resume, init, installed)
    atomic_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def _summary(cfg: Config, result, resume, init, installed) -> dict:
    history, out = result.history, cfg.output_dir()
    last = history[-1] if history else {}
    edits = cfg.iterations * cfg.env.num_envs * cfg.ppo.num_steps_per_env
    keys = ("episodes", *EpisodeStats.KEYS[1:])
    return {
        "pool": str(cfg.env.pool_spec),
        "planner": cfg.planner,
        "iterations": cfg.iterations,
        "last_iteration": result.last_iteration,
        "resumed_from": resume["iteration"] if resume is not None else None,
        "init": init["path"] if init is not None else None,
        "num_envs": cfg.env.num_envs,
        "edits": edits,
        "last": {k: last.get(k) for k in keys},
        "first": {k: history[0].get(k) for k in keys} if history else {},
        "checkpoint": str(result.checkpoint) if result.checkpoint is not None else None,
        "editor": str(result.editor),
        "tensorboard": str(out / "tb"),
        "recordings": [str(p) for p in result.recordings],
        "seconds": round(result.seconds, 2),
        "edits_per_second": round(edits / max(result.seconds, 1e-9), 1),
        "installed": installed,
        "history": history,
    }


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def report(s: dict) -> str:
    """The summary as text."""
    first, last = s["first"], s["last"]
    lines = [
        f"train: {s['pool']}, planner {s['planner']}, {s['iterations']} iterations "
        f"(last {s['last_iteration']}), {s['num_envs']} envs, {s['edits']} edits in "
        f"{s['seconds']} s ({s['edits_per_second']} edits/s)",
        f"  first iteration: return {_fmt(first.get('reward'))}, collision "
        f"{_fmt(first.get('collision'))}, at fault {_fmt(first.get('at_fault'))}, n_safe "
        f"{_fmt(first.get('n_safe'))}",
        f"  last iteration:  return {_fmt(last.get('reward'))}, collision "
        f"{_fmt(last.get('collision'))}, at fault {_fmt(last.get('at_fault'))}, n_safe "
        f"{_fmt(last.get('n_safe'))}",
        f"  editor: {s['editor']} (checkpoint {s['checkpoint']}); TensorBoard: {s['tensorboard']}",
    ]
    if s["recordings"]:
        lines.append(f"  recordings: {len(s['recordings'])} files")
    return "\n".join(lines)
