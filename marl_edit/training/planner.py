"""The ``ppo`` planner learns: its rsl-rl models, its highway-env training env, its drive
statistics (``marl-edit pretrain planner-ppo``, and the planner phase of co-training).

    env = highway_planner_env(("highway-v0",), pool_size=256, pool_seed=100_000, num_envs=64,
                              horizon=400, decision_period=10, seed=0)
    runner = OnPolicyRunner(env, planner_train_cfg(PPOConfig(), (128, 128), "elu"), ...)
"""

from __future__ import annotations

import copy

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
from marl_edit.training.ppo import PPOConfig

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
