"""The editor learns: rsl-rl's unmodified ``OnPolicyRunner`` on the batched ``EditorVecEnv``.

The hybrid actor / critic of :mod:`marl_edit.models.editor_policy` plug into rsl-rl by class
object (:meth:`~marl_edit.models.editor_weights.PolicyConfig.model_cfgs`). :class:`EditorTrainer`
runs the iterations of ``marl-edit train``: the episode statistics of every step
(:class:`EpisodeStats`, through :class:`~marl_edit.training.hooked_env.HookedVecEnv`), the
per-iteration TensorBoard scalars, a checkpoint (:mod:`marl_edit.models.editor_weights`) every
``save_interval`` iterations and at the end, ``editor.pt`` a copy of the last one.

    env = EditorVecEnv(env_cfg, planner)
    trainer = EditorTrainer(env, out, policy=PolicyConfig(), ppo=PPOConfig(), planner="idm",
                            env_config=to_dict(env_cfg), save_interval=25)
    result = trainer.learn(100)     # EditorTraining: history, checkpoint, seconds
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import shutil
import sys
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from marl_edit.checkpoint import first_difference
from marl_edit.config import ConfigError, to_dict
from marl_edit.env import EditorVecEnv, StepResult
from marl_edit.files import atomic_with, check_state_dict
from marl_edit.models import EDITOR_OBS_GROUPS, editor_weights
from marl_edit.models.editor_weights import PolicyConfig
from marl_edit.training.hooked_env import HookedVecEnv
from marl_edit.training.ppo import PPOConfig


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


def editor_train_cfg(policy: PolicyConfig, ppo: PPOConfig) -> dict:
    """The rsl-rl train config of the editor: ``policy``'s actor and critic, ``ppo``."""
    actor, critic = policy.model_cfgs()
    return ppo.train_cfg(actor, critic, copy.deepcopy(EDITOR_OBS_GROUPS))


def init_checkpoint(spec: str | None, policy: PolicyConfig) -> dict | None:
    """The checked editor checkpoint of ``spec`` (``default`` = the shipped editor, or a path;
    None: None) whose weights start a run: its actor must have been built by ``policy``'s
    architecture (a mismatch names the field). ``"path"`` is added: the file read."""
    if spec is None:
        return None
    from marl_edit.search.editors import checkpoint_path

    path = checkpoint_path(spec)
    if not path.is_file():
        raise ConfigError(f"init: no such file {path}")
    ck = editor_weights.load(path)
    mine, theirs = to_dict(policy), dict(ck["policy"])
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


def load_init(alg, init: dict) -> None:
    """``init``'s actor (and its critic where it holds one: a slimmed editor does not) into
    rsl-rl's ``alg``; weights that do not fit are one :class:`ConfigError`."""
    parts = ("actor", "critic") if init["critic"] else ("actor",)
    for part in parts:  # the first key that does not fit, named (not torch's list of them all)
        module = getattr(alg, f"_raw_{part}", getattr(alg, part))
        check_state_dict(init[part], module.state_dict(), f"init {init['path']}", part, ConfigError)
    try:
        alg.actor.load_state_dict(init["actor"], strict=True)
        if init["critic"]:
            alg.critic.load_state_dict(init["critic"], strict=True)
    except RuntimeError as e:
        raise ConfigError(f"init {init['path']}: its weights do not fit this policy: {e}") from None


class EpisodeStats:
    """Means over the episodes finished since the last :meth:`take` (from each step's
    ``StepResult``): reward, collision and at-fault rates, n_safe, solvable share, length.
    Episodes are counted from the first step seen, every row then at the start of one."""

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
        self.edits = None

    def step(self, res: StepResult) -> None:
        if self.returns is None:
            self.returns = torch.zeros_like(res.reward, dtype=torch.float64)
            self.terms = {k: torch.zeros_like(self.returns) for k in self.TERM_KEYS}
            self.edits = torch.zeros_like(res.reward, dtype=torch.long)
        self.returns += res.reward.double()
        self.edits += 1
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
            s["length"] += float(self.edits[rows].sum())
            self.returns[rows] = 0.0
            self.edits[rows] = 0

    def take(self) -> dict:
        n = self.sums["episodes"]
        out = {"episodes": int(n)}
        for k in self.KEYS[1:]:
            out[k] = round(self.sums[k] / n, 6) if n else None
        self.sums = dict.fromkeys(self.KEYS, 0.0)
        return out


@dataclasses.dataclass(frozen=True)
class EditorTraining:
    """What :meth:`EditorTrainer.learn` did."""

    history: list[dict]
    """One row per iteration: its episode statistics (:class:`EpisodeStats`) and PPO losses."""
    last_iteration: int
    """rsl-rl's iteration count at the end (0-based; it continues after a resume)."""
    checkpoint: Path | None
    """The last checkpoint written (None: none)."""
    editor: Path
    """``out/editor.pt``: a copy of it."""
    seconds: float
    """Wall time of the iterations [s]."""
    recordings: list[Path]
    """The episode recordings written."""


class EditorTrainer:
    """PPO iterations of the editor in ``env`` (module docstring), into ``out``: ``tb/``
    (rsl-rl's TensorBoard, with ``Policy/entropy_<part>`` and ``Editor/<statistic>`` added),
    ``checkpoints/editor_<it>.pt`` and ``editor.pt``.

    ``resume`` (an editor checkpoint, :func:`~marl_edit.models.editor_weights.load`) continues
    its iteration count, optimizer and random state (the envs restart their episodes); ``init``
    (:func:`init_checkpoint`) starts from its weights at iteration 0. ``planner`` and
    ``env_config`` are written into each checkpoint (the env's config as given, before any
    per-rank seed or device)."""

    def __init__(
        self,
        env: EditorVecEnv,
        out: Path,
        *,
        policy: PolicyConfig,
        ppo: PPOConfig,
        planner: str,
        env_config: dict,
        save_interval: int,
        device: str = "cpu",
        resume: dict | None = None,
        init: dict | None = None,
        progress: bool = True,
    ):
        self.env, self.out = env, Path(out)
        self.policy, self.ppo, self.planner, self.env_config = policy, ppo, planner, env_config
        self.save_interval, self.resume, self.progress = save_interval, resume, progress
        self.device, self.rank = distributed_device(device)
        self.stats = EpisodeStats()
        hooked = HookedVecEnv(env, lambda r, d, ex: self.stats.step(env.last_result))
        self.runner = OnPolicyRunner(
            hooked, editor_train_cfg(policy, ppo), log_dir=str(self.out / "tb"), device=self.device
        )
        if resume is not None:  # what does not fit is one error naming the file and field
            where = resume.get("path", "resume checkpoint")
            editor_weights.restore(resume, where, self.runner, env.core.generator, env.core)
            env.reset()
        if init is not None:
            load_init(self.runner.alg, init)
        self.runner.iteration_callbacks.append(self._on_iteration)
        self.history: list[dict] = []
        self.last_checkpoint: Path | None = None

    def learn(self, iterations: int) -> EditorTraining:
        """``iterations`` PPO iterations; a checkpoint every ``save_interval`` and at the end."""
        self.iterations = iterations
        self.t0 = time.perf_counter()
        self.runner.learn(iterations)
        return EditorTraining(
            history=self.history,
            last_iteration=self.runner.current_learning_iteration,
            checkpoint=self.last_checkpoint,
            editor=self.out / "editor.pt",
            seconds=time.perf_counter() - self.t0,
            recordings=list(self.env.recorder.written) if self.env.recorder is not None else [],
        )

    def save(self, it: int, episode_stats: dict) -> None:
        """``checkpoints/editor_<it>.pt`` and its copy ``editor.pt``."""
        path = editor_weights.save(
            self.out / "checkpoints" / f"editor_{it}.pt",
            self.runner,
            iteration=it,
            policy=self.policy,
            env=self.env_config,
            planner=self.planner,
            env_generator=self.env.core.generator,
            stats=episode_stats,
            novelty=None if self.env.core.novelty is None else self.env.core.novelty.state(),
        )
        atomic_with(self.out / "editor.pt", lambda tmp: shutil.copyfile(path, tmp))
        self.last_checkpoint = path

    def _on_iteration(self, runner, it: int, loss: dict, st: dict) -> None:
        for part, value in getattr(runner.alg.actor, "output_entropy_parts", {}).items():
            st[f"Policy/entropy_{part}"] = float(value.detach().mean())
        ep = self.stats.take()
        for k in EpisodeStats.KEYS[1:]:
            if ep[k] is not None:
                st[f"Editor/{k}"] = ep[k]
        self.history.append(
            {"iteration": it, **ep, **{f"loss_{k}": float(v) for k, v in loss.items()}}
        )
        done = it + 1 - (self.resume["iteration"] + 1 if self.resume is not None else 0)
        if self.rank == 0 and (done % self.save_interval == 0 or done == self.iterations):
            self.save(it, ep)  # one writer under torchrun: rank 0
        if self.progress:
            steps = done * self.env.num_envs * self.ppo.num_steps_per_env
            fps = steps / (time.perf_counter() - self.t0)
            print(
                f"train: iteration {it} ({done}/{self.iterations}), {ep['episodes']} episodes, "
                f"return {_fmt(ep['reward'])}, collision {_fmt(ep['collision'])}, "
                f"n_safe {_fmt(ep['n_safe'])}, {fps:.0f} edits/s",
                file=sys.stderr,
            )


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"
