"""A plug-in planner that speeds up and never steers: it runs into what is ahead in its lane
(an at-fault front collision within seconds in dense traffic), whatever the editor did."""

import torch


class Speeding:
    ACCEL = 3.0
    """[m/s^2]"""

    def act(self, obs):
        a = torch.full((obs.ego.shape[0],), self.ACCEL, dtype=obs.ego.dtype)
        return torch.stack([a, torch.zeros_like(a)], -1)
