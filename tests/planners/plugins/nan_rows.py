"""A plug-in planner returning NaN on the odd rows, accel 0 on the even ones."""

import torch


class NaNRows:
    def act(self, obs):
        out = torch.zeros(obs.ego.shape[0], 2)
        out[1::2, 0] = float("nan")
        return out
