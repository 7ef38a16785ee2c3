"""The ``ppo`` planner learns: its rsl-rl models, its highway-env training env, its drive
statistics, its trainer (``marl-edit pretrain planner-ppo``; the models, env and statistics also
serve the planner phase of co-training).

    env = highway_planner_env(("highway-v0",), pool_size=256, pool_seed=100_000, num_envs=64,
                              horizon=400, decision_period=10, seed=0)
    runner = OnPolicyRunner(env, planner_train_cfg(PPOConfig(), (128, 128), "elu"), ...)

    result = PlannerTrainer(cfg, out, fingerprint, log=print).train()
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import ConfigError
from marl_edit.env import EnvConfig
from marl_edit.env.planner_vec_env import (
    OBS_GROUPS,
    PlannerEnvConfig,
    PlannerVecEnv,
    ScenarioBuffer,
)
from marl_edit.models.categorical_distribution import CategoricalDistribution
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.traffic import TrafficMode
from marl_edit.training.hooked_env import HookedVecEnv
from marl_edit.training.ppo import PPOConfig

NAME = "planner-ppo"
"""The checkpoint's name (``checkpoint-planner-ppo.pt``)."""
HIGHWAY_POOL_SEED = 100_000
"""First highway-env seed of the planner's training pool (evaluations use 0 .. N - 1)."""


def planner_train_cfg(ppo: PPOConfig, hidden_dims, activation: str) -> dict:
    """The rsl-rl train config: MLP actor (categorical over 5 meta-actions) and critic of
    ``hidden_dims`` widths, both with empirical observation normalisation."""
    mlp = {
        "class_name": "MLPModel",
        "hidden_dims": list(hidden_dims),
        "activation": activation,
        "obs_normalization": True,
    }
    return ppo.train_cfg(
        {**mlp, "distribution_cfg": {"class_name": CategoricalDistribution}},
        dict(mlp),
        copy.deepcopy(OBS_GROUPS),
    )


def highway_planner_env(
    envs,
    *,
    pool_size: int,
    pool_seed: int,
    num_envs: int,
    horizon: int,
    decision_period: int,
    seed: int,
    device: str = "cpu",
) -> PlannerVecEnv:
    """A :class:`PlannerVecEnv` over highway-env reset states (``pool_size`` seeds from
    ``pool_seed`` on of each env id of ``envs``), reactive IDM/MOBIL traffic, ``horizon`` 0.1 s
    steps per drive, a decision every ``decision_period`` steps."""
    from marl_edit.planners.highway_env import initial_scenarios
    from marl_edit.scenario import Scenario

    if horizon < decision_period:
        raise ConfigError(
            f"horizon ({horizon}) must be at least decision_period ({decision_period})"
        )
    rows = [initial_scenarios(e, ActionKind.META, pool_size, pool_seed)[0] for e in envs]
    pool = Scenario.stack(rows) if len(rows) > 1 else rows[0]
    env_cfg = PlannerEnvConfig(
        EnvConfig(
            pool="highway", num_envs=num_envs, traffic=TrafficMode.IDM, seed=seed, device=device
        ),
        buffer_capacity=pool.batch_size,
        horizon=horizon,
        action_kind=ActionKind.META,
        decision_period=decision_period,
    )
    return PlannerVecEnv(env_cfg, buffer=ScenarioBuffer(pool, pool.batch_size))


class DriveStats:
    """Means over the drives ended since the last :meth:`take`, from each step's extras
    (:meth:`step` is a :data:`~marl_edit.training.hooked_env.StepHook`)."""

    def __init__(self):
        self.ended = self.collided = self.length = 0.0
        self.speed = self.reward = 0.0
        self.steps = 0

    def step(self, rewards, dones, extras) -> None:
        log = extras["log"]
        self.speed += float(log["drive/speed"])
        self.reward += float(rewards.mean())
        self.steps += 1
        n = float(dones.sum())
        if n and "episode/collision" in log:
            self.ended += n
            self.collided += float(log["episode/collision"]) * n
            self.length += float(log["episode/length"]) * n

    def take(self) -> dict:
        n, s = self.ended, max(self.steps, 1)
        out = {
            "episodes": int(round(n)),
            "collision": round(self.collided / n, 6) if n else None,
            "length": round(self.length / n, 2) if n else None,
            "speed": round(self.speed / s, 4),
            "reward": round(self.reward / s, 5),
        }
        self.__init__()
        return out


@dataclasses.dataclass(frozen=True)
class PlannerTraining:
    """What :meth:`PlannerTrainer.train` did."""

    actor: torch.nn.Module
    """The trained actor (rsl-rl's MLP model)."""
    history: list[dict]
    """One row per iteration (those of earlier runs too): :class:`DriveStats` and the losses."""
    start: int
    """Iterations finished before this run (0: a fresh run)."""
    seconds: float
    """Wall time of this run's iterations [s]."""


class PlannerTrainer:
    """rsl-rl PPO of the ``ppo`` planner for ``cfg`` (the ``marl-edit pretrain planner-ppo``
    config, read by field) in :func:`highway_planner_env`: rsl-rl's TensorBoard logs in
    ``out/tb``, the checkpoint ``out/checkpoint-planner-ppo.pt`` (actor, critic, optimizer,
    torch's and the env's generators, the history) every ``save_interval`` iterations and at
    the end.

    A checkpoint already there is resumed after its last iteration (the envs then restart their
    episodes); one written with another ``fingerprint`` is refused, naming the field
    (:func:`marl_edit.checkpoint.load`). ``log`` gets a line at the start and, with
    ``cfg.progress``, one per iteration."""

    def __init__(self, cfg, out: Path, fingerprint: dict, *, log: Callable[[str], None] = print):
        from rsl_rl.runners import OnPolicyRunner

        self.cfg, self.fingerprint, self.log = cfg, fingerprint, log
        self.ck_path = ck_path = Path(out) / f"checkpoint-{NAME}.pt"
        ck = None
        if ck_path.is_file():
            ck = checkpoint.load(ck_path, name=NAME, fingerprint=fingerprint)
        torch.manual_seed(cfg.seed)
        log(f"{NAME}: pool of {cfg.pool_size} reset states of {', '.join(cfg.envs)}")
        self.env = highway_planner_env(
            cfg.envs,
            pool_size=cfg.pool_size,
            pool_seed=cfg.pool_seed,
            num_envs=cfg.num_envs,
            horizon=cfg.horizon,
            decision_period=cfg.decision_period,
            seed=cfg.seed,
            device=cfg.device,
        )
        self.stats = DriveStats()
        self.runner = OnPolicyRunner(
            HookedVecEnv(self.env, self.stats.step),
            planner_train_cfg(cfg.ppo, cfg.hidden_dims, cfg.activation),
            log_dir=str(Path(out) / "tb"),
            device=cfg.device,
        )
        alg = self.runner.alg
        self.models = torch.nn.ModuleDict({"actor": alg.actor, "critic": alg.critic})
        self.gens = {"torch": torch.default_generator, "env": self.env.generator}
        self.start, self.history = 0, []
        if ck is not None:
            ck.restore(self.models, alg.optimizer, self.gens)
            self.start, self.history = ck.epoch, list(ck.extra.get("history", []))
            self.runner.current_learning_iteration = self.start - 1
            self.env.reset()
            log(f"{NAME}: resumed from {ck_path} at iteration {self.start}")
        self.runner.iteration_callbacks.append(self._on_iteration)
        self.t0 = time.perf_counter()

    def save(self, done: int) -> None:
        """The checkpoint after ``done`` iterations."""
        checkpoint.save(
            self.ck_path,
            name=NAME,
            epoch=done,
            fingerprint=self.fingerprint,
            model=self.models,
            optimizer=self.runner.alg.optimizer,
            generators=self.gens,
            extra={"history": self.history},
        )

    def _on_iteration(self, runner, it: int, loss: dict, st: dict) -> None:
        cfg = self.cfg
        row = {"iteration": it + 1, **self.stats.take()}
        row.update({f"loss_{k}": round(float(v), 6) for k, v in loss.items()})
        self.history.append(row)
        st["Drive/collision"] = row["collision"] if row["collision"] is not None else 0.0
        st["Drive/speed"] = row["speed"]
        if (it + 1) % cfg.save_interval == 0 or it + 1 == cfg.iterations:
            self.save(it + 1)
        if cfg.progress:
            c = "-" if row["collision"] is None else f"{row['collision']:.3f}"
            rate = (it + 1 - self.start) * cfg.num_envs * cfg.ppo.num_steps_per_env
            rate *= cfg.decision_period / max(time.perf_counter() - self.t0, 1e-9)
            self.log(
                f"{NAME}: iteration {it + 1}/{cfg.iterations}, {row['episodes']} drives "
                f"ended, collision {c}, speed {row['speed']:.2f} m/s, {rate:.0f} sim steps/s"
            )

    def train(self) -> PlannerTraining:
        """PPO iterations up to ``cfg.iterations`` (none when a resumed run is there already)."""
        self.t0 = time.perf_counter()
        todo = self.cfg.iterations - self.start
        if todo > 0:
            self.runner.learn(todo)
        return PlannerTraining(
            self.runner.alg.actor, self.history, self.start, time.perf_counter() - self.t0
        )
