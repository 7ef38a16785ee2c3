"""``marl-edit pretrain planner-ppo``: train the ``ppo`` AV planner with rsl-rl PPO.

The driver (:mod:`marl_edit.planners.ppo`) learns in :class:`~marl_edit.env.PlannerVecEnv`, our
batched simulator (highway-env-parity bicycle and controllers, highway-env's ``Kinematics``
observation and DiscreteMetaAction, its reward: collision -1, high speed 0.4 over 20-30 m/s,
normalised), with reactive IDM/MOBIL traffic. The scenes are highway-env's own: the reset state of
``pool_size`` seeds of each env id in ``envs`` (``planners.highway_env.initial_scenarios``),
drawn from seed ``pool_seed`` on, far from the evaluation seeds (``marl-edit planner eval`` uses
0 .. N - 1 by default). An episode lasts ``horizon`` 0.1 s steps (400 = highway-v0's 40 s) and
ends earlier at a collision or off road; the policy decides every ``decision_period`` steps (10:
highway-env's default 1 Hz), holding IDLE in between.

Outputs in ``output`` (default ``$MARL_EDIT_CACHE/train/planner-ppo``):

- ``planner_ppo.pt``: the actor alone (``planners.ppo.save_weights``, a few hundred kB);
- ``checkpoint-planner-ppo.pt`` every ``save_interval`` iterations (``marl_edit.checkpoint``:
  actor, critic, optimizer, torch's and the env's generators, the history). Re-running with the
  same output folder continues from it (a checkpoint of another config is refused, naming the
  field); the envs then restart their episodes, so a resumed run is not bit-identical to an
  uninterrupted one;
- ``summary.json``: per-iteration history (episodes ended, collision rate, mean speed, mean
  return), and a short evaluation in our simulator on ``eval_episodes`` highway-v0 seeds;
- ``tb/``: rsl-rl's TensorBoard logs.

Reproducible: the same config gives the same weights on the CPU with the same thread count
(``threads``, default 1). ``--install`` copies ``planner_ppo.pt`` over the shipped
``marl_edit/assets/planner_ppo.pt``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int
from marl_edit.files import atomic_text, atomic_with
from marl_edit.jobs import checks, outputs
from marl_edit.training.planner import HIGHWAY_POOL_SEED, NAME, PlannerTrainer
from marl_edit.training.ppo import PPOConfig, rsl_rl_prints

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "planner_ppo.yaml"
"""The config file used when none is given (if present: a source checkout)."""
ENV_IDS = ("highway-v0", "merge-v0")
"""highway-env envs whose reset states can make the training pool."""
NOT_FINGERPRINTED = ("iterations", "output", "progress", "device", "install", "eval_episodes")
"""Config fields a resumed run may change."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Train the PPO AV planner (rsl-rl) in our simulator on highway-env scenes."""

    iterations: int = 200
    """PPO iterations (more on a resumed run)."""
    seed: int = 0
    """Seeds torch (weights, sampling, minibatches) and the env's scenario draws."""
    envs: tuple[str, ...] = ("highway-v0",)
    """highway-env env ids whose reset states form the pool: highway-v0 | merge-v0."""
    pool_size: int = 256
    """Reset states per env id."""
    pool_seed: int = HIGHWAY_POOL_SEED
    """First highway-env seed of the pool (evaluation uses 0 .. N - 1)."""
    num_envs: int = 64
    """Parallel drives (B)."""
    horizon: int = 400
    """0.1 s steps per episode before it times out (highway-v0: 40 s)."""
    decision_period: int = 10
    """0.1 s steps per decision (10 = highway-env's default 1 Hz)."""
    hidden_dims: tuple[int, ...] = (128, 128)
    """Actor and critic MLP widths."""
    activation: str = "elu"
    ppo: PPOConfig = PPOConfig(
        num_steps_per_env=16,
        num_learning_epochs=5,
        entropy_coef=0.005,
        gamma=0.95,
    )
    """rsl-rl PPO; ``num_steps_per_env`` counts decisions."""
    save_interval: int = 25
    """A checkpoint every this many iterations (and at the end)."""
    eval_episodes: int = 20
    """highway-v0 seeds 0 .. N - 1 driven in our simulator at the end (0: none)."""
    output: str | None = None
    """Output folder; None = ``$MARL_EDIT_CACHE/train/planner-ppo``."""
    device: str = "cpu"
    threads: int = 1
    """torch CPU threads (0: torch's default; the same count gives the same weights)."""
    progress: bool = True
    """One line per iteration on stderr."""
    install: bool = False
    """Copy the trained actor over the shipped ``marl_edit/assets/planner_ppo.pt``."""

    def __post_init__(self):
        for name, lo in (
            ("iterations", 1),
            ("seed", 0),
            ("pool_size", 1),
            ("pool_seed", 0),
            ("num_envs", 1),
            ("horizon", 1),
            ("decision_period", 1),
            ("save_interval", 1),
            ("eval_episodes", 0),
            ("threads", 0),
        ):
            check_int(name, getattr(self, name), lo)
        if not self.envs:
            raise ConfigError("envs: give at least one highway-env env id")
        for e in self.envs:
            if e not in ENV_IDS:
                raise ConfigError(f"envs: unknown env id {e!r}; expected one of {ENV_IDS}")
        if not self.hidden_dims or not all(
            isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in self.hidden_dims
        ):
            raise ConfigError(f"hidden_dims must be positive ints, got {self.hidden_dims!r}")
        if self.activation not in ("elu", "relu", "tanh", "selu", "lrelu"):
            raise ConfigError(f"activation: unknown {self.activation!r}")
        if self.horizon < self.decision_period:
            raise ConfigError(
                f"horizon ({self.horizon}) must be at least decision_period "
                f"({self.decision_period})"
            )
        if self.num_envs * self.ppo.num_steps_per_env < self.ppo.num_mini_batches:
            raise ConfigError(
                f"ppo.num_mini_batches ({self.ppo.num_mini_batches}) exceeds the rollout "
                f"({self.num_envs * self.ppo.num_steps_per_env} samples)"
            )

    def output_dir(self) -> Path:
        if self.output is not None:
            return Path(self.output).expanduser()
        from marl_edit.sources.highway import default_cache_dir

        return default_cache_dir() / "train" / NAME


LEGACY = outputs.legacy_holding(
    f"checkpoint-{NAME}.pt", ("checkpoint-*.pt", "*.pt", "tb", "summary.json")
)
"""An ``output`` of this job from before output manifests (:mod:`marl_edit.jobs.outputs`)."""


def run(cfg: Config) -> dict:
    """Train (or resume), write the actor and the summary; returns the summary."""
    import torch

    from marl_edit.planners import ppo

    log = (lambda s: print(s, file=sys.stderr)) if cfg.progress else (lambda s: None)
    checks.require_device(cfg.device)
    claim = outputs.claim("output", cfg.output_dir(), "pretrain planner-ppo", legacy=LEGACY)
    out = claim.path
    fp = checkpoint.fingerprint(cfg, exclude=NOT_FINGERPRINTED)
    threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        with rsl_rl_prints(cfg.progress):
            trainer = PlannerTrainer(cfg, out, fp, log=log)
            result = trainer.train()
        weights = ppo.save_weights(
            out / "planner_ppo.pt",
            result.actor,
            hidden_dims=cfg.hidden_dims,
            activation=cfg.activation,
            decision_period=cfg.decision_period,
            meta={
                "job": NAME,
                "seed": cfg.seed,
                "iterations": cfg.iterations,
                "envs": list(cfg.envs),
                "pool_seed": cfg.pool_seed,
                "pool_size": cfg.pool_size,
            },
        )
        evaluation = None
        if cfg.eval_episodes:
            from marl_edit.planners.highway_env import evaluate_marl_edit

            planner = ppo.PPOPlanner.from_file(weights, cfg.device)
            e = evaluate_marl_edit(planner, "highway-v0", cfg.eval_episodes, 0)
            evaluation = {
                k: e[k] for k in ("env_id", "episodes", "seed", "collision_rate", "mean_speed")
            }
    except BaseException:  # a failed run leaves no half-made folder behind
        outputs.release(claim)
        raise
    finally:
        torch.set_num_threads(threads)
    installed = None
    if cfg.install:
        installed = str(atomic_with(ppo.SHIPPED, lambda tmp: shutil.copyfile(weights, tmp)))
    start, history = result.start, result.history
    summary = {
        "weights": str(weights),
        "installed": installed,
        "checkpoint": str(trainer.ck_path),
        "envs": list(cfg.envs),
        "iterations": cfg.iterations,
        "resumed_from": start or None,
        "decisions": (cfg.iterations - start) * cfg.num_envs * cfg.ppo.num_steps_per_env,
        "first": history[0] if history else {},
        "last": history[-1] if history else {},
        "eval_our_sim": evaluation,
        "train_seconds": round(result.seconds, 1),
        "seconds": round(time.perf_counter() - t0, 1),
        "history": history,
    }
    atomic_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def _c(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def report(s: dict) -> str:
    """The summary as text."""
    first, last = s["first"], s["last"]
    lines = [
        f"planner-ppo: {s['iterations']} iterations on {', '.join(s['envs'])} "
        f"({s['decisions']} decisions in {s['train_seconds']} s)",
        f"  first iteration: collision {_c(first.get('collision'))}, speed "
        f"{_c(first.get('speed'))} m/s",
        f"  last iteration:  collision {_c(last.get('collision'))}, speed "
        f"{_c(last.get('speed'))} m/s",
    ]
    e = s["eval_our_sim"]
    if e:
        lines.append(
            f"  our simulator, {e['env_id']} seeds {e['seed']}..{e['seed'] + e['episodes'] - 1}: "
            f"collision rate {e['collision_rate']:.3f}, mean speed {e['mean_speed']:.2f} m/s"
        )
    lines.append(
        f"  weights: {s['weights']}" + (f" (installed {s['installed']})" if s["installed"] else "")
    )
    return "\n".join(lines)
