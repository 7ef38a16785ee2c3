"""A plug-in planner that floors the throttle with a huge finite acceleration (1e30 m/s^2, no
steering): not a failure for the plug-in checks, which catch NaN and inf only; the simulators
must clip it (highway-env to its ``ContinuousAction`` ranges, ours to the vehicle bounds) and
count every step."""

import torch


class Floored:
    ACCEL = 1e30
    """[m/s^2]"""

    def act(self, obs):
        a = torch.full((obs.ego.shape[0],), self.ACCEL, dtype=torch.float64)
        return torch.stack([a, torch.zeros_like(a)], -1)
