"""A plug-in planner returning [B, 3] instead of [B, 2]."""

import torch


class WrongShape:
    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 3)
