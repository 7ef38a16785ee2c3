"""``marl-edit train``: the editor learns, PPO with rsl-rl on the batched ``EditorVecEnv``.

rsl-rl's unmodified ``OnPolicyRunner`` trains the hybrid actor / critic of
:mod:`marl_edit.models.editor_policy` (VectorNet encoder, optionally initialised from
``marl-edit pretrain forecast``; masked meta-action, agent pointer, squashed Gaussian
parameters) against the frozen planner of the config, which drives every finished episode's
closed-loop rollout inside the env (the collision term).

Outputs in ``output`` (default ``$MARL_EDIT_CACHE/train/<pool>``):

- ``tb/``: TensorBoard (rsl-rl's writer): every reward term (``reward/<term>``), the episode
  collision rate, at-fault rate, n_safe and solvable share (``episode/...``), the acceptance
  rate per operation (``accept/<op>``) and the edit-type histogram (``action/op_<op>``: the share
  of rows choosing each operation), mean episode length, steps/s (``Performance/``), the
  policy's entropy per part (``Policy/entropy_meta|pointer|params``), losses;
- ``checkpoints/editor_<it>.pt`` every ``save_interval`` iterations and at the end
  (:mod:`marl_edit.jobs.editor_weights`, ``torch.load(weights_only=True)``), ``editor.pt`` a copy
  of the last; ``--resume CKPT`` continues from it with the iteration count, the optimizer and the
  random state (the envs restart their episodes);
- ``recordings/`` per ``record`` (off by default).

Seeds: ``seed`` seeds torch's global generator (rsl-rl's action sampling and minibatch order) and
the env (``env.seed``): the same config gives the same weights on the CPU with the same thread
count. Several GPUs: rsl-rl's own multi-GPU training, started by ``torchrun`` (README).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_in_range, check_int
from marl_edit.env.config import EnvConfig, PoolSpec
from marl_edit.files import atomic_with
from marl_edit.jobs import checks
from marl_edit.jobs.choices import RecordConfig, check_planner
from marl_edit.jobs.editor_weights import PolicyConfig

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "editor_highway.yaml"
"""The YAML file ``marl-edit train`` reads when ``--config`` is not given (if it exists)."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """rsl-rl PPO (``rsl_rl.algorithms.PPO``)."""

    num_steps_per_env: int = 8
    """Edits per env per iteration (the rollout length)."""
    num_learning_epochs: int = 4
    num_mini_batches: int = 4
    learning_rate: float = 3e-4
    schedule: str = "adaptive"
    """adaptive (KL-driven learning rate) | fixed."""
    desired_kl: float = 0.01
    clip_param: float = 0.2
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    gamma: float = 1.0
    """1: the paper's undiscounted editing MDP."""
    lam: float = 0.95
    max_grad_norm: float = 1.0

    def __post_init__(self):
        check_int("ppo.num_steps_per_env", self.num_steps_per_env, 1)
        check_int("ppo.num_learning_epochs", self.num_learning_epochs, 1)
        check_int("ppo.num_mini_batches", self.num_mini_batches, 1)
        if self.schedule not in ("adaptive", "fixed"):
            raise ConfigError(f"ppo.schedule must be adaptive or fixed, got {self.schedule!r}")
        for name, lo, hi in (
            ("learning_rate", 1e-8, 1.0),
            ("desired_kl", 1e-6, 1.0),
            ("clip_param", 1e-3, 1.0),
            ("entropy_coef", 0.0, 1.0),
            ("value_loss_coef", 0.0, 100.0),
            ("gamma", 0.0, 1.0),
            ("lam", 0.0, 1.0),
            ("max_grad_norm", 1e-3, 1e3),
        ):
            check_in_range(f"ppo.{name}", getattr(self, name), lo, hi)

    def algorithm(self) -> dict:
        d = to_dict(self)
        d.pop("num_steps_per_env")
        return {"class_name": "PPO", **d}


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


def distributed_device(device: str) -> tuple[str, int]:
    """(device, global rank): under ``torchrun`` (WORLD_SIZE > 1) each process takes
    ``cuda:<LOCAL_RANK>`` (rsl-rl's multi-GPU training requires it) and seeds its envs and
    sampling with ``seed + rank``; else ``device`` and rank 0."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return device, 0
    if not device.startswith("cuda"):
        raise ConfigError(
            f"device: multi-GPU training (WORLD_SIZE={world}) needs device cuda, got {device!r}"
        )
    return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}", int(os.environ.get("RANK", "0"))


def train_cfg(cfg: Config) -> dict:
    """The rsl-rl train config of ``cfg``."""
    from marl_edit.models import EDITOR_OBS_GROUPS

    actor, critic = cfg.policy.model_cfgs()
    return {
        "algorithm": cfg.ppo.algorithm(),
        "actor": actor,
        "critic": critic,
        "obs_groups": copy.deepcopy(EDITOR_OBS_GROUPS),
        "num_steps_per_env": cfg.ppo.num_steps_per_env,
        "save_interval": 10**9,  # rsl-rl's own pickled saves: only its final one (ours below)
        "logger": "tensorboard",
    }


class EpisodeStats:
    """Means over the episodes finished since the last :meth:`take` (from each step's
    ``StepResult``): reward, collision and at-fault rates, n_safe, solvable share, length."""

    TERM_KEYS = tuple(
        f"term_{k}" for k in ("plausibility", "feasibility", "commonsense", "risk", "collision")
    )
    KEYS = (
        "episodes",
        "reward",
        "collision",
        "at_fault",
        "n_safe",
        "solvable",
        "length",
        *TERM_KEYS,
    )

    def __init__(self):
        self.sums = dict.fromkeys(self.KEYS, 0.0)
        self.returns = None
        self.terms = None

    def step(self, res, edit_count_before) -> None:
        import torch

        if self.returns is None:
            self.returns = torch.zeros_like(res.reward, dtype=torch.float64)
            self.terms = {k: torch.zeros_like(self.returns) for k in self.TERM_KEYS}
        self.returns += res.reward.double()
        for k in self.TERM_KEYS:
            self.terms[k] += res.terms[k[5:]].double()
        rows = res.finished
        if rows.numel():
            s = self.sums
            s["episodes"] += rows.numel()
            s["reward"] += float(self.returns[rows].sum())
            for k in self.TERM_KEYS:
                s[k] += float(self.terms[k][rows].sum())
                self.terms[k][rows] = 0.0
            s["collision"] += float(res.collided[rows].sum())
            s["at_fault"] += float(res.collided_at_fault[rows].sum())
            n_safe = res.n_safe[rows]
            s["n_safe"] += float(n_safe.clamp(min=0).sum())
            s["solvable"] += float((n_safe > 0).sum())
            s["length"] += float((edit_count_before[rows] + 1).sum())
            self.returns[rows] = 0.0

    def take(self) -> dict:
        n = self.sums["episodes"]
        out = {"episodes": int(n)}
        for k in self.KEYS[1:]:
            out[k] = round(self.sums[k] / n, 6) if n else None
        self.sums = dict.fromkeys(self.KEYS, 0.0)
        return out


def run(cfg: Config) -> dict:
    """Train; returns the summary (iterations, the last iteration's episode statistics, files)."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    from marl_edit.env import EditorVecEnv
    from marl_edit.jobs import editor_weights
    from marl_edit.planners import load

    checks.require_device(cfg.device)
    planner = load(cfg.planner, cfg.device)  # a bad spec fails before any folder is made
    out = cfg.output_dir()
    checks.writable("output", out, folder=True)
    if cfg.resume is None and (out / "editor.pt").exists():
        raise ConfigError(
            f"output: {out} holds a trained editor already (editor.pt); give --resume "
            f"{out / 'editor.pt'} to continue it, or another output folder (nothing is overwritten)"
        )
    resume = editor_weights.load(cfg.resume) if cfg.resume is not None else None
    init = init_weights(cfg)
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
    # rsl-rl prints (its observation sets, a table per iteration): progress on stderr (or
    # nowhere); stdout stays the summary's (--json prints one line)
    sink = sys.stderr if cfg.progress else open(os.devnull, "w")  # noqa: SIM115
    quiet = contextlib.ExitStack()
    quiet.callback(lambda: sink is sys.stderr or sink.close())
    quiet.enter_context(contextlib.redirect_stdout(sink))
    with quiet:
        return _train(cfg, env, resume, out, OnPolicyRunner, init)


def init_weights(cfg: Config) -> dict | None:
    """The checked checkpoint of ``cfg.init`` (None without one): its actor must have been
    built by ``cfg.policy``'s architecture."""
    if cfg.init is None:
        return None
    from marl_edit.checkpoint import first_difference
    from marl_edit.jobs import editor_weights
    from marl_edit.jobs.generate import checkpoint_path

    path = checkpoint_path(cfg.init)
    if not path.is_file():
        raise ConfigError(f"init: no such file {path}")
    ck = editor_weights.load(path)
    mine, theirs = to_dict(cfg.policy), dict(ck["policy"])
    for key in ("hidden_dims", "encoder"):  # what shapes the weights (encoder_path may differ)
        if key == "encoder" and (mine.get("encoder_path") or theirs.get("encoder_path")):
            continue  # a pretrained encoder file fixes the encoder: the state dict checks it
        if mine.get(key) != theirs.get(key):
            diff = first_difference({key: theirs.get(key)}, {key: mine.get(key)})
            raise ConfigError(
                f"init {path}: its editor was built with another policy (field 'policy.{diff}')"
            )
    ck["path"] = str(path)
    return ck


def _train(cfg, env, resume, out, OnPolicyRunner, init=None) -> dict:
    import torch

    from marl_edit.jobs import editor_weights

    device, rank = distributed_device(cfg.device)
    runner = OnPolicyRunner(env, train_cfg(cfg), log_dir=str(out / "tb"), device=device)
    if resume is not None:
        runner.alg.load(
            {
                "actor_state_dict": resume["actor"],
                "critic_state_dict": resume["critic"],
                "optimizer_state_dict": resume["optimizer"],
            },
            None,
            strict=True,
        )
        runner.current_learning_iteration = resume["iteration"]
        torch.set_rng_state(resume["rng"]["torch"])
        env.core.generator.set_state(resume["rng"]["env"])
        env.reset()
    if init is not None:
        try:
            runner.alg.actor.load_state_dict(init["actor"], strict=True)
            if init["critic"]:
                runner.alg.critic.load_state_dict(init["critic"], strict=True)
        except RuntimeError as e:
            raise ConfigError(
                f"init {init['path']}: its weights do not fit this policy: {e}"
            ) from None

    stats = EpisodeStats()
    step = env.step

    def counted_step(actions):  # the VecEnv's own step, with the episode statistics taken
        before = env.core.edit_count.clone()
        result = step(actions)
        stats.step(env.last_result, before)
        return result

    env.step = counted_step
    ckpt_dir = out / "checkpoints"
    history: list[dict] = []
    t0 = time.perf_counter()
    last_ckpt: list[Path] = []

    def save(it: int, episode_stats: dict) -> None:
        path = editor_weights.save(
            ckpt_dir / f"editor_{it}.pt",
            runner,
            iteration=it,
            policy=cfg.policy,
            env=to_dict(cfg.env),
            planner=cfg.planner,
            env_generator=env.core.generator,
            stats=episode_stats,
        )
        atomic_with(out / "editor.pt", lambda tmp: shutil.copyfile(path, tmp))  # the last one
        last_ckpt[:] = [path]

    def on_iteration(r, it, loss, st) -> None:
        actor = r.alg.actor
        for part, value in getattr(actor, "output_entropy_parts", {}).items():
            st[f"Policy/entropy_{part}"] = float(value.detach().mean())
        ep = stats.take()
        for k in EpisodeStats.KEYS[1:]:
            if ep[k] is not None:
                st[f"Editor/{k}"] = ep[k]
        history.append({"iteration": it, **ep, **{f"loss_{k}": float(v) for k, v in loss.items()}})
        done = it + 1 - (resume["iteration"] + 1 if resume is not None else 0)
        if rank == 0 and (done % cfg.save_interval == 0 or done == cfg.iterations):
            save(it, ep)  # one writer under torchrun: rank 0
        if cfg.progress:
            fps = (done * env.num_envs * cfg.ppo.num_steps_per_env) / (time.perf_counter() - t0)
            print(
                f"train: iteration {it} ({done}/{cfg.iterations}), {ep['episodes']} episodes, "
                f"return {_fmt(ep['reward'])}, collision {_fmt(ep['collision'])}, "
                f"n_safe {_fmt(ep['n_safe'])}, {fps:.0f} edits/s",
                file=sys.stderr,
            )

    runner.iteration_callbacks.append(on_iteration)
    runner.learn(cfg.iterations)
    wall = time.perf_counter() - t0
    last = history[-1] if history else {}
    installed = None
    if cfg.install:
        from marl_edit.jobs.generate import default_checkpoint

        installed = str(editor_weights.slim(out / "editor.pt", default_checkpoint()))
    summary = {
        "pool": str(cfg.env.pool_spec),
        "planner": cfg.planner,
        "iterations": cfg.iterations,
        "last_iteration": runner.current_learning_iteration,
        "resumed_from": resume["iteration"] if resume is not None else None,
        "init": init["path"] if init is not None else None,
        "num_envs": cfg.env.num_envs,
        "edits": cfg.iterations * cfg.env.num_envs * cfg.ppo.num_steps_per_env,
        "last": {k: last.get(k) for k in ("episodes", *EpisodeStats.KEYS[1:])},
        "first": {k: history[0].get(k) for k in ("episodes", *EpisodeStats.KEYS[1:])}
        if history
        else {},
        "checkpoint": str(last_ckpt[0]) if last_ckpt else None,
        "editor": str(out / "editor.pt"),
        "tensorboard": str(out / "tb"),
        "recordings": [str(p) for p in env.recorder.written] if env.recorder is not None else [],
        "seconds": round(wall, 2),
        "edits_per_second": round(
            cfg.iterations * cfg.env.num_envs * cfg.ppo.num_steps_per_env / max(wall, 1e-9), 1
        ),
        "installed": installed,
        "history": history,
    }
    from marl_edit.files import atomic_text

    atomic_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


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
