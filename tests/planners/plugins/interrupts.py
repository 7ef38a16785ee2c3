"""Plug-in planners that raise ``KeyboardInterrupt`` themselves (no Ctrl-C): in ``act``, in
``reset`` and in ``__init__``."""

import torch


class InterruptOnAct:
    def act(self, obs):
        raise KeyboardInterrupt("the planner's own")


class InterruptOnReset:
    def reset(self, scenario, geometry):
        raise KeyboardInterrupt("the planner's own")

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)


class InterruptOnInit:
    def __init__(self):
        raise KeyboardInterrupt("the planner's own")

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2)
