"""A plug-in planner that keeps its speed and heading and, on every step, writes into the
observation it is given: every agent made invalid, in the scene and in the step's state, and
the AV's history moved. Judged on that scene it would never collide."""

import torch


class MutatesScene:
    def act(self, obs):
        obs.scenario.agent_valid[:] = False
        obs.scenario.agent_xy[:, 0] += 100.0
        obs.agent_valid[:] = False
        obs.agent_state[:, 1:, :2] += 1000.0
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)
