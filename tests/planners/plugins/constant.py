"""A plug-in planner: keeps its speed (accel 0, steer 0), a numpy action, no reset."""

import numpy as np


class ConstantSpeed:
    def act(self, obs):
        return np.zeros((obs.ego.shape[0], 2))
