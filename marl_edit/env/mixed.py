"""Several planner envs side by side as one rsl-rl ``VecEnv``: co-training's planner drives the
editor's scenes in some rows and normal traffic in the others.

    env = MixedPlannerEnv([buffer_env, normal_env])   # rows: buffer_env's first
    obs = env.reset(seed=4)                            # env i restarts with seed 4 + i
"""

from __future__ import annotations

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict


class MixedPlannerEnv(VecEnv):
    """Several :class:`~marl_edit.env.planner_vec_env.PlannerVecEnv` side by side as one rsl-rl
    ``VecEnv`` (their rows concatenated in order: ``envs[0]``'s first). All must share the
    observation and action shapes; each keeps its own buffer, traffic mode and horizon.

    ``extras["log"]``: per-step means weighted by each env's B; ``episode/...`` rates weighted
    by the drives that ended in each env (absent when none did)."""

    def __init__(self, envs):
        self.envs = list(envs)
        self.sizes = [e.num_envs for e in self.envs]
        self.num_envs = sum(self.sizes)
        self.num_actions = self.envs[0].num_actions
        self.max_episode_length = max(int(e.max_episode_length) for e in self.envs)
        self.device = self.envs[0].device
        self.cfg = self.envs[0].cfg

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.cat([e.episode_length_buf for e in self.envs])

    def get_observations(self) -> TensorDict:
        return torch.cat([e.get_observations() for e in self.envs], 0)

    def reset(self, seed: int | None = None) -> TensorDict:
        for i, e in enumerate(self.envs):
            e.reset(None if seed is None else seed + i)
        return self.get_observations()

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        parts = [e.step(a) for e, a in zip(self.envs, actions.split(self.sizes), strict=True)]
        obs = torch.cat([p[0] for p in parts], 0)
        rewards = torch.cat([p[1] for p in parts])
        dones = torch.cat([p[2] for p in parts])
        time_outs = torch.cat([p[3]["time_outs"] for p in parts])
        log = {}
        for key in dict.fromkeys(k for p in parts for k in p[3]["log"]):
            w = [
                (p[3]["log"][key], float(p[2].sum()) if key.startswith("episode/") else float(n))
                for p, n in zip(parts, self.sizes, strict=True)
                if key in p[3]["log"]
            ]
            total = sum(c for _, c in w)
            if total > 0:
                log[key] = (sum(v.double() * c for v, c in w) / total).to(torch.float32)
        return obs, rewards, dones, {"time_outs": time_outs, "log": log}
