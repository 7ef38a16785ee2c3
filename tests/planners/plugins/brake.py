"""A plug-in planner: brakes hard, a torch action, a two-argument reset."""

import torch


class HardBrake:
    action_kind = "continuous"

    def __init__(self):
        self.resets = 0

    def reset(self, scenario, geometry):
        self.resets += 1

    def act(self, obs):
        out = torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)
        out[:, 0] = -3.0
        return out
