"""An rsl-rl ``VecEnv`` that shows every step to hooks: what a training loop counts per step
(episode statistics, the editor's final scenarios) plugs in here, and the env is left as it is.

    env = HookedVecEnv(EditorVecEnv(cfg, planner), lambda r, d, ex: stats.step(inner.last_result))
    OnPolicyRunner(env, train_cfg, ...).learn(10)   # each hook sees each of the runner's steps
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

StepHook = Callable[[torch.Tensor, torch.Tensor, dict], None]
"""``hook(rewards [B], dones [B], extras)``, called after each step with what it returned."""


class HookedVecEnv(VecEnv):
    """``env`` (an rsl-rl ``VecEnv``) whose :meth:`step` steps it, then calls each of ``hooks``
    in order. Everything else is ``env``'s: ``num_envs``, ``num_actions``,
    ``max_episode_length``, ``episode_length_buf`` (read and set), ``device``, ``cfg``,
    observations and resets. ``inner`` is ``env`` itself (its own attributes, e.g.
    ``EditorVecEnv.last_result``)."""

    def __init__(self, env: VecEnv, *hooks: StepHook):
        self.inner = env
        self.hooks = list(hooks)
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.device = env.device
        self.cfg = env.cfg

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.inner.episode_length_buf

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        self.inner.episode_length_buf = value

    def get_observations(self) -> TensorDict:
        return self.inner.get_observations()

    def reset(self, seed: int | None = None) -> TensorDict:
        return self.inner.reset(seed)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        obs, rewards, dones, extras = self.inner.step(actions)
        for hook in self.hooks:
            hook(rewards, dones, extras)
        return obs, rewards, dones, extras
