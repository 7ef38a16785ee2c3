"""rsl-rl's PPO as the learners here use it: its config, a runner without pickled saves, and
its printed tables kept off stdout.

rsl-rl stays unmodified: what is ours plugs in by class object (the editor's hybrid actor, the
planner's categorical distribution) or by subclassing (:class:`QuietSaveRunner`)."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys

from rsl_rl.runners import OnPolicyRunner

from marl_edit.config import ConfigError, to_dict
from marl_edit.config.fields import check_in_range, check_int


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
        """rsl-rl's ``algorithm`` section."""
        d = to_dict(self)
        d.pop("num_steps_per_env")
        return {"class_name": "PPO", **d}

    def train_cfg(self, actor: dict, critic: dict, obs_groups: dict) -> dict:
        """rsl-rl's train config with these models. rsl-rl's own pickled saves: at iteration 0
        and after ``learn`` (``save_interval`` 10^9); the jobs' checkpoints are ours."""
        return {
            "algorithm": self.algorithm(),
            "actor": actor,
            "critic": critic,
            "obs_groups": obs_groups,
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": 10**9,
            "logger": "tensorboard",
        }


class QuietSaveRunner(OnPolicyRunner):
    """rsl-rl's ``OnPolicyRunner`` without its pickled saves (``tb/model_<it>.pt``): for a
    runner whose ``learn`` is called once per round, whose checkpoints are written by us."""

    def save(self, path: str, infos: dict | None = None) -> None:
        """Nothing: the caller writes the checkpoints."""


def rsl_rl_prints(progress: bool) -> contextlib.ExitStack:
    """rsl-rl prints (its observation sets, a table per iteration) on stdout: send them to
    stderr with ``progress``, else nowhere; stdout stays the job's summary (``--json``)."""
    sink = sys.stderr if progress else open(os.devnull, "w")  # noqa: SIM115
    stack = contextlib.ExitStack()
    stack.callback(lambda: sink is sys.stderr or sink.close())
    stack.enter_context(contextlib.redirect_stdout(sink))
    return stack
